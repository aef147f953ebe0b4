"""Stability margins of a gain set, measured by simulating the plant, and the delay margin a run keeps.

A loop *holds* when it does not diverge and its tracking RMSE stays within
``max(2 · RMSE₀, 0.1 · RMSE_init)``: ``RMSE₀`` the undelayed loop's at the unscaled gains,
``RMSE_init`` the initial gains' (``RMSE₀`` itself when not given). Then

- the **delay margin** is the largest whole number of samples ``d`` of actuation delay (the
  control applied ``d`` samples late, the first control held until then; :mod:`.delayed_plant`)
  such that the loop holds under every delay ``0 … d``;
- the **gain margin** is the smallest and the largest uniform scale ``s`` of all the gains
  (``θ → sθ``, bounds ignored) such that the loop holds at every scale between it and 1;
- ``spectral_radius_max`` is the largest spectral radius of the model's closed-loop step
  Jacobians ``A_k = ∇x f + ∇u f ∇x h`` along the undelayed run (the Tuner's
  ``diagnostics/spectral_radius_max``); at 1 the loop sits at its sampled-data stability limit.

:func:`stability_margins` measures all three; :class:`DelayMarginGuard` is the run option
``delay_margin``: a step whose gains would leave less than the required delay margin is halved
toward the previous gains; the direction no halving admits becomes a bound the Tuner keeps (the
stop test of a problem it holds is ``"delay_margin"``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ._safeguards import Guard, GuardTrial
from .controllers.base import Controller
from .delayed_plant import DelayedPlant, delayed_rollout
from .loss import TrackingLoss
from .rollout import ClosedLoopTrajectory, Plant
from .run_options import RunOptions
from .systems.base import System
from .trajectories.base import ReferenceSamples

__all__ = ["DelayMarginGuard", "Margins", "holding_threshold", "shared_copy", "stability_margins", "tracking_rmse"]

#: How far the gain-margin search looks: scales ``2^±1 … 2^±SCALE_OCTAVES``.
SCALE_OCTAVES = 10
#: Refinement rounds of the gain margin after the octave grid, each splitting the bracket into 8.
SCALE_ROUNDS = 2
#: The delays :func:`stability_margins` tries by default: 0 … this many samples.
MAX_DELAY = 10


@dataclass(frozen=True)
class Margins:
    """What :func:`stability_margins` measured; ``None`` where the undelayed, unscaled loop does not hold."""

    #: The largest delay (samples) under which the loop holds, with every shorter one; at most ``max_delay``.
    delay_margin_samples: int | None
    #: The smallest and the largest uniform gain scale under which the loop holds (to the search's resolution).
    gain_margin_lower: float | None
    gain_margin_upper: float | None
    #: The largest spectral radius of the model's closed-loop step Jacobians along the run (``None`` without a model).
    spectral_radius_max: float | None
    #: The undelayed, unscaled RMSE and the RMSE up to which a loop holds.
    rmse: float
    threshold: float
    #: The longest delay tried: a margin equal to it means "at least".
    max_delay: int

    def as_dict(self) -> dict[str, Any]:
        """The ``results.json`` form: ``delay_margin_samples``, ``gain_margin`` (``lower``, ``upper``),
        ``spectral_radius_max``, ``rmse``, ``threshold``, ``max_delay``; infinities as ``None``."""

        def finite(value):
            return value if value is None or math.isfinite(value) else None

        return {
            "delay_margin_samples": self.delay_margin_samples,
            "gain_margin": {"lower": finite(self.gain_margin_lower), "upper": finite(self.gain_margin_upper)},
            "spectral_radius_max": finite(self.spectral_radius_max),
            "rmse": finite(self.rmse),
            "threshold": finite(self.threshold),
            "max_delay": self.max_delay,
        }


def tracking_rmse(loss: TrackingLoss, trajectory: ClosedLoopTrajectory) -> Tensor:
    """``(B,)``: the tracking RMSE of each trial (the loss's weighted state error, as the Tuner reports it;
    ``inf`` where the trial diverged)."""
    states = trajectory.states
    errors = loss.state_errors(states, trajectory.reference["state"].to(states))
    rmse = torch.sqrt((errors * errors).sum(dim=(1, 2)) / states.shape[1])
    bad = trajectory.diverged | ~torch.isfinite(rmse)
    return torch.where(bad, torch.full_like(rmse, math.inf), rmse)


def shared_copy(controller: Controller, gains: Tensor) -> Controller:
    """A copy of ``controller`` with shared gains ``gains (p,)``, whatever its own batching."""
    copied = copy.deepcopy(controller)
    if copied.num_trials is not None:
        for name, value in copied.unflatten_gains(gains).items():
            setattr(copied, name, torch.nn.Parameter(value.clone()))
        copied.num_trials = None
    copied.set_gains_vector(gains)
    return copied


def holding_threshold(rmse: Tensor, initial_rmse: Tensor | float | None = None) -> Tensor:
    """``max(2 · rmse, 0.1 · initial_rmse)``: the RMSE up to which a delayed or scaled loop holds."""
    initial = rmse if initial_rmse is None else torch.as_tensor(initial_rmse, dtype=rmse.dtype, device=rmse.device)
    return torch.maximum(2.0 * rmse, 0.1 * initial)


class _Loop:
    """One loop (a plant, its controller and reference) simulated at many gains and delays at once.

    Every rollout has the same batch (padded with copies of its last trial), so that with
    ``compile=True`` one compiled loop serves them all.
    """

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        reference: ReferenceSamples,
        x0: Tensor,
        times: Tensor,
        loss: TrackingLoss,
        max_delay: int,
        compile: bool = False,
        batch: int | None = None,
    ) -> None:
        self.reference = reference
        self.x0 = x0.reshape(-1, x0.shape[-1])[0]
        self.times = times
        self.loss = loss
        #: Loops per rollout (default: enough for the margins' searches).
        self.batch = batch if batch is not None else max(max_delay + 1, SCALE_OCTAVES, 7)
        self.plant = DelayedPlant(plant, max_delay, compile=compile)
        self.controller = shared_copy(controller, controller.gains_vector().reshape(-1, controller.num_gains)[0])
        self._batched = shared_copy(controller, self.controller.gains_vector())
        self._batched.batch_gains(self.batch)

    def trajectory(self, gains: Tensor, delays: list[int]) -> ClosedLoopTrajectory:
        """The loop at each of the gains ``(G, p)`` under each delay (trial ``g · D + d``), padded to the batch."""
        count, width = gains.shape[0], len(delays)
        trials = count * width
        if trials > self.batch:
            raise ValueError(f"stability margins: {trials} loops at once, the batch holds {self.batch}")
        theta = gains.repeat_interleave(width, dim=0).to(self.x0)
        delay = torch.tensor(delays * count)
        pad = self.batch - trials
        theta = torch.cat([theta, theta[-1:].expand(pad, -1)])
        delay = torch.cat([delay, delay[-1:].expand(pad)])
        self._batched.set_gains_vector(theta)
        return delayed_rollout(
            self.plant,
            self._batched,
            self.reference,
            self.x0.expand(self.batch, -1),
            self.times,
            delay,
            options=RunOptions(trials=self.batch, per_trial=True),
        )

    def rmse(self, gains: Tensor, delays: list[int]) -> Tensor:
        """``(G, D)``: the RMSE at each of the gains ``(G, p)`` under each delay (one rollout)."""
        count, width = gains.shape[0], len(delays)
        return tracking_rmse(self.loss, self.trajectory(gains, delays))[: count * width].reshape(count, width)


def _first_failure(holds: Tensor) -> int:
    """The index of the first ``False`` in ``holds (K,)``, ``K`` when all hold."""
    failing = torch.nonzero(~holds).flatten()
    return int(failing[0]) if failing.numel() else holds.shape[0]


def _scale_margin(loop: _Loop, gains: Tensor, threshold: float, direction: int) -> float:
    """The last scale ``2^{direction·t}`` (``t ≥ 0``) at which the loop holds, searched on octaves, then bisected."""
    low, high = 0.0, None
    exponents = torch.arange(1, SCALE_OCTAVES + 1, dtype=torch.float64)
    for _ in range(SCALE_ROUNDS + 1):
        scales = torch.pow(2.0, direction * exponents)
        rmse = loop.rmse(gains * scales[:, None].to(gains), [0])[:, 0]
        holds = rmse <= threshold
        first = _first_failure(holds)
        if first == exponents.numel():
            if high is None:  # holds on the whole grid: the margin is at least its end
                return float(2.0 ** (direction * float(exponents[-1])))
            low = float(exponents[-1])
            break
        low = low if first == 0 else float(exponents[first - 1])
        high = float(exponents[first])
        exponents = torch.linspace(low, high, 9, dtype=torch.float64)[1:-1]
    return float(2.0 ** (direction * low))


def stability_margins(
    plant: Plant,
    controller: Controller,
    reference: ReferenceSamples,
    x0: Tensor,
    times: Tensor,
    loss: TrackingLoss,
    *,
    gains: Tensor | None = None,
    model: System | None = None,
    initial_rmse: float | None = None,
    max_delay: int = MAX_DELAY,
    compile: bool = False,
) -> Margins:
    """The delay margin, gain margin and largest closed-loop spectral radius of ``gains`` (module docstring).

    The loop is ``plant`` under ``controller`` (shared gains; ``gains (p,)``, default its own)
    tracking ``reference`` from ``x0`` over ``times``, judged by ``loss``'s weighted state RMSE.
    ``initial_rmse`` is the initial gains' RMSE of the threshold (default: this loop's own).
    ``model`` (the Tuner's) gives the spectral radius; without it that is ``None``. Every
    rollout has one batch shape: ``compile=True`` compiles that loop once (worth it on long horizons);
    the controller is left as it was.
    """
    if isinstance(max_delay, bool) or not isinstance(max_delay, int) or max_delay < 1:
        raise ValueError(f"stability_margins: max_delay must be an integer >= 1, got {max_delay!r}")
    loop = _Loop(plant, controller, reference, x0, times, loss, max_delay, compile)
    theta = (
        controller.gains_vector().reshape(-1, controller.num_gains)[0] if gains is None else gains.detach().reshape(-1)
    )
    if theta.shape != (controller.num_gains,):
        raise ValueError(f"stability_margins: gains must have {controller.num_gains} entries, got {tuple(theta.shape)}")
    rmse = loop.rmse(theta[None], list(range(max_delay + 1)))[0]
    rmse0 = rmse[0]
    threshold = holding_threshold(rmse0, initial_rmse)
    radius = _spectral_radius(loop, theta, model) if model is not None else None
    if not bool(torch.isfinite(rmse0)) or not bool(rmse0 <= threshold):
        return Margins(None, None, None, radius, float(rmse0), float(threshold), max_delay)
    delay_margin = _first_failure(rmse <= threshold) - 1
    lower = _scale_margin(loop, theta[None], float(threshold), -1)
    upper = _scale_margin(loop, theta[None], float(threshold), +1)
    return Margins(delay_margin, lower, upper, radius, float(rmse0), float(threshold), max_delay)


def _spectral_radius(loop: _Loop, theta: Tensor, model: System) -> float | None:
    """The largest spectral radius of the model's closed-loop step Jacobians along the undelayed run."""
    from .sensitivity import propagate_sensitivities

    trajectory = loop.trajectory(theta[None], [0])
    if bool(trajectory.diverged[0]):
        return None
    controller = shared_copy(loop.controller, theta.to(loop.x0))
    reference = {key: value[:1] for key, value in trajectory.reference.items()}
    sens = propagate_sensitivities(
        model, controller, trajectory.states[:1], reference, trajectory.times, loop.loss, square_root=False
    )
    value = float(sens.spectral_radius_max.max())
    return value if math.isfinite(value) else None


class DelayMarginGuard(Guard):
    """The run option ``delay_margin``: the tuned gains keep a delay margin of ``required`` samples.

    :meth:`keeps` says which candidate gains keep it: the loop (``plant``, the nominal one of an
    ensemble) holds under each delay ``1 … required`` against the threshold of its own undelayed
    RMSE and the initial gains' (:func:`holding_threshold`; :meth:`start` records the latter).
    As a Tuner safeguard (:class:`~difftune_torch._safeguards.Guard`) it refuses a step that loses
    a margin the previous gains kept (a problem whose gains lack it already is not held to it);
    the Tuner halves that step, and the limit is kept: the gains the refused step moved stay on
    the side where the margin holds, as bounds the optimizer sees, so a run that reaches the
    margin ends ``converged (gtol)`` there. ``compile=True`` compiles the guard's loop (one
    batch shape per run).
    """

    cause = "delay_margin"
    keeps_limit = True

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        reference: ReferenceSamples,
        x0: Tensor,
        times: Tensor,
        loss: TrackingLoss,
        required: int,
        compile: bool = False,
    ) -> None:
        if isinstance(required, bool) or not isinstance(required, int) or required < 1:
            raise ValueError(f"DelayMarginGuard: required must be a whole number of samples >= 1, got {required!r}")
        self.required = required
        self.limit = f"the delay margin of {required} sample{'' if required == 1 else 's'}"
        self.crossed = (
            f"would leave a delay margin below {required} sample{'' if required == 1 else 's'} (the loop with "
            "the control applied that late no longer holds its tracking)"
        )
        self._loop_parts = (plant, controller, reference, x0, times, loss, required, compile)
        self._loop: _Loop | None = None
        self.initial_rmse: Tensor | None = None
        self._last: tuple[Tensor, Tensor] | None = None
        #: Closed-loop runs of the delayed loop made so far (each one batch of ``required + 1`` delays).
        self.rollouts = 0

    def _rmse(self, theta: Tensor) -> Tensor:
        """``(P, required + 1)``: the RMSE of each problem's gains ``theta (P, p)`` under delays ``0 … required``."""
        self.rollouts += 1
        trials = theta.shape[0] * (self.required + 1)
        if self._loop is None or self._loop.batch != trials:
            self._loop = _Loop(*self._loop_parts, batch=trials)
        return self._loop.rmse(theta, list(range(self.required + 1)))

    def start(self, initial_gains: Tensor) -> Tensor:
        """Record the initial gains' undelayed RMSE (per problem); returns which of them keep the margin."""
        theta = initial_gains.reshape(-1, initial_gains.shape[-1])
        rmse = self._rmse(theta)
        self.initial_rmse = rmse[:, 0]
        return self._holds(rmse)

    def _holds(self, rmse: Tensor) -> Tensor:
        threshold = holding_threshold(rmse[:, 0], self.initial_rmse)
        return torch.isfinite(rmse[:, 0]) & (rmse[:, 1:] <= threshold[:, None]).all(-1)

    def keeps(self, gains: Tensor) -> Tensor:
        """``(P,)``: which problems' gains ``(p,)`` or ``(P, p)`` keep the required delay margin."""
        theta = gains.reshape(-1, gains.shape[-1])
        if self.initial_rmse is None:
            raise RuntimeError("DelayMarginGuard.keeps: call start(initial_gains) first")
        known = self._last
        if known is not None and known[0].shape == theta.shape and torch.equal(known[0], theta):
            return known[1]  # the step accepted last is the next one's start: no second rollout
        holds = self._holds(self._rmse(theta))
        self._last = (theta.clone(), holds)
        return holds

    def refuses(self, trial: GuardTrial) -> Tensor:
        """``(P,)``: the problems whose step loses a delay margin their previous gains kept.  The delayed
        rollout of each step's new gains counts in the tuner's ``num_rollouts`` (the initial gains' and a
        resumed run's first re-check of its start do not, so a resumed run counts as the uninterrupted one)."""
        if self.initial_rmse is None:
            self.start(trial.tuner.history[0].gains)
        device = trial.active.device
        before = self.keeps(trial.before.gains).to(device)
        made = self.rollouts
        refused = before & ~self.keeps(trial.after.gains).to(device)
        trial.tuner.num_rollouts += self.rollouts - made
        return refused
