"""One way to build a tuning problem: compose the packaged configs, then build the parts.

:func:`compose` gives the same configuration as the command line
(``python -m difftune_torch experiment=quad_circle optimizer=lm``), validated;
:func:`build_tuner` turns it into the :class:`Experiment` (model, plant,
controller, reference, loss) and the :class:`~difftune_torch.tuner.Tuner` that
tunes it. The runner, the scripts and the benchmarks all build through these::

    experiment, tuner = build_tuner(compose("experiment=quad_circle_noisy", "optimizer=lm", "trials=100"))
    result = tuner.run(20)

Every error names the configuration key (or the override) that caused it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torchdiffeq import odeint

from . import distributed
from .config import DTYPES, register_configs, validate
from .controllers.base import Controller
from .ensemble import Member, NominalLoop, draw_members, heldout_summary, member_problem
from .loss import TrackingLoss
from .margins import DelayMarginGuard
from .rollout import ClosedLoopTrajectory, DiscretePlant, ODEPlant, Plant
from .run_options import RunOptions
from .systems.base import IntegratedSystem, System
from .trajectories.base import ReferenceSamples, sample_times
from .tuner import Tuner

__all__ = ["Experiment", "RunOptions", "build_experiment", "build_optimizer", "build_tuner", "compose", "config_dir"]


@dataclass
class Experiment:
    """Everything a tuning run needs, built from ``cfg.experiment``."""

    name: str
    model: System
    plant: Plant
    controller: Controller
    reference: ReferenceSamples
    times: torch.Tensor
    x0: torch.Tensor
    loss: TrackingLoss
    #: Produces the seen states when they are not the plant's own (an estimator in the loop).
    simulate: Callable[[Controller], ClosedLoopTrajectory] | None = None
    #: Trials, per-trial gains and compilation, as the config set them.
    options: RunOptions = field(default_factory=RunOptions)
    #: The nominal plant's loop on the physical state (margins and the nominal RMSE are measured on it).
    nominal: NominalLoop | None = None
    #: ``heldout(gains) -> dict``: the gains on ``experiment.ensemble.heldout`` fresh members, or ``None``.
    heldout: Callable[[torch.Tensor], dict] | None = None
    #: The members tuned together (``experiment.ensemble``), or ``None`` for the nominal plant alone.
    members: list[Member] | None = None


def config_dir() -> str:
    """``configs/`` of a source checkout (editable install), else the copy inside the wheel."""
    checkout = Path(__file__).resolve().parent.parent / "configs"
    if (checkout / "config.yaml").is_file():
        return str(checkout)
    return str(Path(__file__).resolve().parent / "configs")


def compose(*overrides: str) -> DictConfig:
    """The run configuration of ``python -m difftune_torch <overrides>``, validated.

    Hydra's compose API on the packaged configs (``version_base="1.3"``); the
    ``hydra`` node is not included. A wrong override or value raises
    ``ValueError("config error at '<key>': ...")``. Works inside a running Hydra
    application too (its global state is restored afterwards).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    from .config_errors import config_error

    for override in overrides:
        if not isinstance(override, str):
            raise TypeError(f"compose: overrides are strings like 'optimizer=lm', got {override!r}")
    register_configs()
    saved = GlobalHydra.instance().hydra
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            cfg = hydra_compose("config", overrides=list(overrides))
    except HydraException as error:
        raise config_error(error, overrides) or ValueError(f"config error: {_first_line(error)}") from error
    finally:  # initialize_config_dir replaces the singleton on exit: look it up again
        GlobalHydra.instance().clear()
        if saved is not None:
            GlobalHydra.instance().initialize(saved)
    validate(cfg)
    return cfg


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _build(node: DictConfig, key: str, **kwargs: Any):
    try:
        return instantiate(node, **kwargs)
    except Exception as error:  # instantiate wraps the cause; keep the key in the message
        raise ValueError(f"config error at '{key}': could not build {node.get('_target_')!r}: {error}") from error


@contextmanager
def _keyed(key: str) -> Iterator[None]:
    """A constructor's ``ValueError`` (its own check of its arguments) re-raised naming the config key."""
    try:
        yield
    except ValueError as error:
        if str(error).startswith("config error"):
            raise
        raise ValueError(f"config error at '{key}': {error}") from error


def _check_ode_method(method: str, device: torch.device, dtype: torch.dtype) -> None:
    """Try-and-report: torchdiffeq is the one list of its methods, so ask it (``ẋ = -x`` over one step).

    Its ``Invalid method`` error lists the methods it knows; any error is reported naming the key.
    """
    try:
        odeint(
            lambda t, y: -y,
            torch.ones(1, dtype=dtype, device=device),
            torch.tensor([0.0, 1e-3], dtype=dtype, device=device),
            method=method,
        )
    except Exception as error:
        raise ValueError(
            f"config error at 'experiment.plant.method': torchdiffeq cannot integrate with {method!r}: {error}"
        ) from error


def _plant_system(cfg: DictConfig, model: System, device: torch.device, dtype: torch.dtype) -> System:
    """The system the plant simulates: ``experiment.plant.system`` (model mismatch), else the model."""
    exp = cfg.experiment
    plant_system = model
    if exp.plant.system is not None:
        plant_system = _build(exp.plant.system, "experiment.plant.system").to(device=device, dtype=dtype)
        if not isinstance(plant_system, System) or plant_system.state_dim != model.state_dim:
            raise ValueError(
                f"config error at 'experiment.plant.system': must be a System with the model's {model.state_dim} states"
            )
    return plant_system


def _build_plant(
    cfg: DictConfig,
    model: System,
    options: RunOptions,
    device: torch.device,
    dtype: torch.dtype,
    plant_system: System | None = None,
    compile: bool | None = None,
) -> Plant:
    exp = cfg.experiment
    if plant_system is None:
        plant_system = _plant_system(cfg, model, device, dtype)
    compile = options.compile if compile is None else compile
    if exp.plant.kind == "ode":
        _check_ode_method(exp.plant.method, device, dtype)
        if compile and exp.plant.method not in ODEPlant.COMPILABLE_METHODS:
            raise ValueError(
                f"config error at 'compile': compile=true needs plant method one of {ODEPlant.COMPILABLE_METHODS}, "
                f"got experiment.plant.method={exp.plant.method!r}"
            )
        with _keyed("experiment.plant"):
            plant: Plant = ODEPlant(
                plant_system,
                method=exp.plant.method,
                substeps=exp.plant.substeps,
                rtol=exp.plant.rtol,
                atol=exp.plant.atol,
                compile=compile,
            )
    else:
        plant = DiscretePlant(plant_system, compile=compile)
    if exp.plant.wrapper is not None:
        wrap = _build(exp.plant.wrapper, "experiment.plant.wrapper")
        try:
            plant = wrap(plant)
        except Exception as error:
            raise ValueError(
                f"config error at 'experiment.plant.wrapper': wrapping the plant failed: {error}"
            ) from error
        if not isinstance(plant, Plant):
            raise ValueError("config error at 'experiment.plant.wrapper': must build a Plant around the plant")
    return plant


@contextmanager
def _default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """Build in ``dtype``: parameters made from config numbers (5.6) are exact in it, not rounded to float32 first."""
    saved = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(saved)


def build_experiment(cfg: DictConfig) -> Experiment:
    """The tuning problem of ``cfg.experiment`` on ``cfg.device`` in ``cfg.dtype``, batched to ``cfg.trials``.

    Every part is constructed with ``cfg.dtype`` as torch's default dtype (restored afterwards), so a
    gain or a model parameter of the config is the nearest ``cfg.dtype`` number to it.
    """
    with _default_dtype(DTYPES[cfg.dtype]):
        return _build_experiment(cfg)


def _build_experiment(cfg: DictConfig) -> Experiment:
    exp = cfg.experiment
    if exp.get("mujoco") is not None:  # the model, plant, controller, reference and loss come from an MJCF file
        from .mujoco.build import build_mujoco_experiment

        return build_mujoco_experiment(cfg)
    dtype = DTYPES[cfg.dtype]
    device = torch.device(cfg.device)
    options = RunOptions.from_config(cfg)
    model = _build(exp.system, "experiment.system").to(device=device, dtype=dtype)
    controller = _build(exp.controller, "experiment.controller").to(device=device, dtype=dtype)
    if not isinstance(model, System):
        raise ValueError(f"config error at 'experiment.system': {type(model).__name__} is not a difftune_torch System")
    if not isinstance(controller, Controller):
        raise ValueError(
            f"config error at 'experiment.controller': {type(controller).__name__} is not a difftune_torch Controller"
        )
    reference = _build(exp.reference, "experiment.reference")
    with _keyed("experiment.dt"):
        times = sample_times(exp.duration, exp.dt, dtype=dtype, device=device)
    samples = reference(times)
    x0 = torch.tensor(list(exp.x0), dtype=dtype, device=device)
    if x0.shape != (model.state_dim,):
        raise ValueError(
            f"config error at 'experiment.x0': {x0.numel()} entries, "
            f"{type(model).__name__} has {model.state_dim} states"
        )
    plant = _build_plant(cfg, model, options, device, dtype)
    if exp.model_step == "plant":  # the sensitivities' model: the model's rhs, integrated as the plant does
        with _keyed("experiment.model_step"):
            model = IntegratedSystem(model, exp.plant.method, exp.plant.substeps)
        model.is_plant_step = exp.plant.system is None and exp.plant.wrapper is None
    elif exp.plant.kind != "ode" and exp.plant.system is None and exp.plant.wrapper is None:
        model.is_plant_step = True  # the discrete plant steps this very system
    gram_weights = exp.loss.get("gram_state_weights")
    gram_control = exp.loss.get("gram_control_weight")
    with _keyed("experiment.loss"):
        loss = TrackingLoss(
            list(exp.loss.state_weights),
            float(exp.loss.control_weight),
            gram_state_weights=None if gram_weights is None else list(gram_weights),
            gram_control_weight=None if gram_control is None else float(gram_control),
            robust=exp.loss.get("robust"),
            robust_scale=float(exp.loss.get("robust_scale", 1.0)),
        )
        loss.weighted_indices(model.state_dim)  # checks the weight count now, not mid-run
    if options.per_trial:
        controller.batch_gains(options.trials)
    if options.trials > 1:
        x0 = x0.expand(options.trials, -1).clone()
    experiment = Experiment(exp.name, model, plant, controller, samples, times, x0, loss, options=options)
    experiment.nominal = NominalLoop(plant, model, controller, samples, x0.reshape(-1, x0.shape[-1])[0], times, loss)
    _build_ensemble(cfg, experiment, device, dtype)
    if exp.estimator is not None:
        factory = _build(exp.estimator, "experiment.estimator")
        experiment.simulate = factory(experiment)
    return experiment


def _build_ensemble(
    cfg: DictConfig,
    experiment: Experiment,
    device: torch.device,
    dtype: torch.dtype,
    make_plant: Callable[[System, bool], Plant] | None = None,
) -> None:
    """``experiment.ensemble`` and ``experiment.plant.delay``: the members ride on the trial batch
    (:func:`~difftune_torch.ensemble.member_problem`), and ``heldout`` measures gains on fresh ones.
    ``make_plant(system, compile)`` builds a member's plant (default: ``experiment.plant``'s kind)."""
    exp = cfg.experiment
    ens = exp.ensemble
    delay = int(exp.plant.delay)
    if ens.members == 1 and delay == 0 and ens.heldout == 0:
        return
    nominal = experiment.nominal
    if make_plant is not None:  # a simulator of its own (MuJoCo): the plant steps the model's system
        plant_system = experiment.model
    else:
        plant_system = _plant_system(cfg, experiment.model, device, dtype)
    if plant_system is experiment.model and isinstance(plant_system, IntegratedSystem):
        plant_system = plant_system.system  # the plant integrates the system itself

    def default_plant(system: System, compile: bool) -> Plant:
        return _build_plant(cfg, experiment.model, experiment.options, device, dtype, system, compile)

    make_plant = make_plant or default_plant

    dt = float(exp.dt)
    if ens.heldout > 0:
        fresh = draw_members(ens, int(ens.heldout), 2 * int(ens.seed) + 1, delay, nominal_first=False)
        args = (fresh, plant_system, make_plant, nominal.controller, nominal.reference, nominal.x0)

        def heldout(gains: torch.Tensor) -> dict:
            with _default_dtype(dtype), torch.no_grad():
                return heldout_summary(*args, nominal.times, nominal.loss, gains)

        experiment.heldout = heldout
    if ens.members == 1 and delay == 0:
        return
    members = draw_members(ens, int(ens.members), 2 * int(ens.seed), delay)
    nominal.delay = delay
    with _keyed("experiment.ensemble"):
        problem = member_problem(
            members,
            plant_system,
            make_plant,
            experiment.controller,
            experiment.reference,
            nominal.x0,
            dt,
            model=experiment.model,
            loss=experiment.loss,
            worst=ens.worst,
            compile=experiment.options.compile,
        )
    experiment.model, experiment.plant, experiment.controller = problem.model, problem.plant, problem.controller
    experiment.reference, experiment.x0, experiment.loss = problem.reference, problem.x0, problem.loss
    experiment.options = problem.options
    experiment.members = members


def build_optimizer(cfg: DictConfig, controller: Controller) -> torch.optim.Optimizer:
    """``cfg.optimizer`` over the controller's gain parameter groups (``name`` is for logs only)."""
    options = OmegaConf.to_container(cfg.optimizer, resolve=True)
    name = options.pop("name")
    options.pop("delay_margin", None)  # the run's option (cfg.delay_margin), chosen by the preset
    try:
        return instantiate(options, params=controller.gain_param_groups(), _convert_="all")
    except Exception as error:
        raise ValueError(f"config error at 'optimizer' ({name}): {error}") from error


def build_tuner(cfg: DictConfig) -> tuple[Experiment, Tuner]:
    """The problem of ``cfg`` (validated first) and the :class:`Tuner` that tunes it with ``cfg.optimizer``.

    The Tuner simulates the loop through the experiment's ``simulate`` when an
    estimator is in the loop, else through its plant. Seeding and threads are
    the caller's (:func:`~difftune_torch.job.job_state` does both as the runner does).
    """
    validate(cfg)
    experiment = build_experiment(cfg)
    optimizer = build_optimizer(cfg, experiment.controller)
    simulate, propagate = experiment.simulate, None
    if distributed.initialise(cfg.device):  # under torchrun: this process's shard of the trials
        shards = distributed.shard_trials(cfg, experiment, build_experiment)
        simulate, propagate = shards.simulate, shards.propagate
    tuner = Tuner(
        experiment.model,
        experiment.controller,
        experiment.reference,
        experiment.times,
        experiment.x0,
        experiment.loss,
        optimizer,
        plant=None if simulate is not None else experiment.plant,
        simulate=simulate,
        chunk_size=cfg.chunk_size,
        options=experiment.options,
        propagate=propagate,
    )
    tuner.exact_step_advice = (  # a configuration's terms
        "try experiment.model_step=plant"
        if cfg.experiment.plant.kind == "ode"
        else "a semi-implicit model step, or a smaller experiment.dt"
    )
    if cfg.get("delay_margin", 0) > 0:
        nominal = experiment.nominal
        tuner.guards.append(
            DelayMarginGuard(
                nominal.plant,
                nominal.controller,
                nominal.reference,
                nominal.x0,
                nominal.times,
                nominal.loss,
                int(cfg.delay_margin),
                compile=experiment.options.compile,
            )
        )
    return experiment, tuner
