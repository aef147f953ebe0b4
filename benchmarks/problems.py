"""The benchmark problems: the presets, built through :func:`difftune_torch.compose` and the package's builders.

A :class:`Problem` is a preset plus overrides (a horizon, a plant); every method
builds its parts from it with :meth:`Problem.build` or :meth:`Problem.tuner`, so
the benchmark times exactly what ``python -m difftune_torch experiment=<preset>``
runs. The one thing the benchmark adds is a per-trial start: the trials of a
batch start at the preset's ``x0`` moved by seeded noise of :data:`X0_SPREAD`
(trial 0 at ``x0`` itself), so that they are different problems.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass, replace

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from difftune_torch import Experiment, Tuner, build_tuner, compose
from difftune_torch.builder import build_experiment
from difftune_torch.trajectories.base import Reference

#: The preset each benchmark problem is.
PRESETS = {"dubins": "dubins_circle", "quadrotor": "quad_circle"}
#: Standard deviation per state of each trial's start around the preset's x0 (position and, for the car, heading).
X0_SPREAD = {"dubins": (0.05, 0.05, 0.05, 0.0, 0.0), "quadrotor": (0.02,) * 3 + (0.0,) * 15}


@dataclass(frozen=True)
class Problem:
    """A preset with overrides; ``build``/``tuner`` give fresh parts on a device, batched."""

    name: str
    overrides: tuple[str, ...]

    def config(self, *overrides: str) -> DictConfig:
        """The composed run configuration of the preset with this problem's and these ``overrides``."""
        return copy.deepcopy(
            _composed((f"experiment={PRESETS[self.name]}", "logging=minimal", *self.overrides, *overrides))
        )

    @property
    def num_samples(self) -> int:
        exp = self.config().experiment
        return round(exp.duration / exp.dt) + 1

    def truncated(self, num_samples: int) -> Problem:
        """The same problem over its first ``num_samples`` samples."""
        if num_samples >= self.num_samples:
            return self
        dt = self.config().experiment.dt
        return replace(self, overrides=(*self.overrides, f"experiment.duration={(num_samples - 1) * dt!r}"))

    def reference_fn(self) -> Reference:
        """The preset's reference as a function of time (the peers that sample it at any t need it)."""
        return instantiate(self.config().experiment.reference)

    def build(self, batch: int, device, per_trial: bool = True, *overrides: str) -> Experiment:
        """The problem on ``device`` with ``batch`` trials (per-trial gains unless ``per_trial=False``)."""
        cfg = self.config(f"device={device}", f"trials={batch if per_trial else 1}", *overrides)
        experiment = build_experiment(cfg)
        experiment.x0 = self.batch_x0(experiment.x0.reshape(-1, experiment.x0.shape[-1])[0], batch)
        return experiment

    def tuner(self, batch: int, device, *overrides: str) -> tuple[Experiment, Tuner]:
        """The runner's problem and Tuner (``optimizer=ls`` unless overridden), with the per-trial starts."""
        experiment, tuner = build_tuner(self.config(f"device={device}", f"trials={batch}", "optimizer=ls", *overrides))
        experiment.x0 = tuner.x0 = self.batch_x0(experiment.x0.reshape(-1, experiment.x0.shape[-1])[0], batch)
        return experiment, tuner

    def batch_x0(self, x0: torch.Tensor, batch: int) -> torch.Tensor:
        """``(batch, n)``: ``x0`` plus seeded noise scaled by :data:`X0_SPREAD` (none for trial 0)."""
        gen = torch.Generator().manual_seed(0)
        noise = torch.randn(batch, x0.shape[-1], generator=gen, dtype=x0.dtype)
        noise[0] = 0.0
        return (x0.cpu() + noise * torch.tensor(X0_SPREAD[self.name], dtype=x0.dtype)).to(x0.device)


@functools.lru_cache(maxsize=256)
def _composed(overrides: tuple[str, ...]) -> DictConfig:
    """:func:`compose`, once per distinct override list (composing takes a good part of a second)."""
    return compose(*overrides)


#: The model steps a benchmark problem may take: ``plant``, the presets' default (the sensitivities
#: from the plant's own RK4 step, ``IntegratedSystem``), and ``system``, the paper's discrete step
#: (what peer (3) differentiates, and the hand-derived quadrotor step Jacobians).
MODEL_STEPS = ("plant", "system")


def problem(name: str, duration: float | None = None, model_step: str = "plant") -> Problem:
    """The benchmark problem ``name`` (a key of :data:`PRESETS`), over ``duration`` seconds or the preset's,
    with the sensitivities from ``model_step`` (one of :data:`MODEL_STEPS`)."""
    if model_step not in MODEL_STEPS:
        raise ValueError(f"problem: model_step must be one of {MODEL_STEPS}, got {model_step!r}")
    horizon = () if duration is None else (f"experiment.duration={duration!r}",)
    return Problem(name, (f"experiment.model_step={model_step}", *horizon))


def dubins(duration: float | None = None, model_step: str = "plant") -> Problem:
    """The Dubins car on the unit circle (``experiment=dubins_circle``: N = 629, ODE plant rk4)."""
    return problem("dubins", duration, model_step)


def quadrotor(duration: float | None = None, model_step: str = "plant") -> Problem:
    """The quadrotor on the 3D circle (``experiment=quad_circle``: dt = 0.0025, N = 4001, ODE plant rk4)."""
    return problem("quadrotor", duration, model_step)


PROBLEMS = {"dubins": dubins, "quadrotor": quadrotor}
