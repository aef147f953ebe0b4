"""The builder's MuJoCo branch: ``experiment.mujoco`` set, the whole problem comes from an MJCF file."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import torch
from omegaconf import DictConfig

from ..builder import Experiment, _build, _build_ensemble, _keyed
from ..config import DTYPES
from ..ensemble import NominalLoop
from ..loss import TrackingLoss
from ..run_options import RunOptions
from ..trajectories.base import sample_times
from ._engine import joint_name
from .controllers import actuator_name, joint_actuators
from .plant import MuJoCoPlant
from .system import MuJoCoSystem, load_model


def _fail(key: str, problem: str) -> None:
    raise ValueError(f"config error at '{key}': {problem}")


def _refuse_options(cfg: DictConfig) -> None:
    """Run options that cannot apply to a MuJoCo plant, named before anything is built."""
    if cfg.compile:
        _fail("compile", "compile=true cannot apply to a MuJoCo plant: MuJoCo's step runs outside torch; drop it")
    if torch.device(cfg.device).type != "cpu":
        _fail("device", f"device={cfg.device} cannot apply to a MuJoCo plant: MuJoCo runs on the CPU; use device=cpu")
    if cfg.experiment.estimator is not None:
        _fail("experiment.estimator", "an estimator in the loop is not supported with experiment.mujoco")
    ens = cfg.experiment.ensemble
    for key in ("mass_scale", "inertia_scale"):
        if ens[key] is not None:
            _fail(
                f"experiment.ensemble.{key}",
                "cannot apply to a MuJoCo plant (a member's masses would be a model of its own, which the "
                "members' shared batch does not hold); drop it (experiment.mujoco.mass_spread with trials > 1 "
                "gives every trial a randomised model), or draw members by experiment.ensemble.delay_samples only",
            )
    if len(ens.parameters):
        name = next(iter(ens.parameters))
        _fail(
            f"experiment.ensemble.parameters.{name}",
            "cannot apply to a MuJoCo plant (its parameters live in the MJCF model, not on the system); drop it",
        )


def substeps_for(model: mujoco.MjModel, dt: float, substeps: int | None) -> int:
    """``substeps`` checked against ``dt = substeps × timestep``, or derived from ``dt`` when ``None``.

    ``experiment.dt`` rules: it is the sample interval; a ``dt`` that is not a multiple of the model's
    timestep is an error at ``experiment.dt``, and a ``substeps`` that disagrees with ``dt / timestep``
    one at ``experiment.mujoco.substeps``.
    """
    timestep = float(model.opt.timestep)
    ratio = dt / timestep
    count = round(ratio)
    if count < 1 or abs(ratio - count) > 1e-9 * max(1.0, ratio):
        _fail(
            "experiment.dt",
            f"{dt:g} s is not a multiple of the model's timestep {timestep:g} s (experiment.dt is the sample "
            f"interval and must be substeps × timestep); e.g. experiment.dt={max(count, 1) * timestep:g}",
        )
    if substeps is not None and substeps != count:
        _fail(
            "experiment.mujoco.substeps",
            f"{substeps} × timestep {timestep:g} s = {substeps * timestep:g} s, but experiment.dt={dt:g} s rules "
            f"the sample interval: substeps must be {count} (or null, derived from experiment.dt)",
        )
    return count


def randomised_models(model: mujoco.MjModel, trials: int, spread: float, seed: int) -> list[mujoco.MjModel]:
    """``trials`` copies of ``model``, each with every body's mass and inertia scaled by one factor drawn
    uniformly from ``[1 − spread, 1 + spread]``."""
    if not 0 <= spread < 1:
        _fail("experiment.mujoco.mass_spread", f"must be in [0, 1), got {spread}")
    factors = np.random.default_rng(seed).uniform(1 - spread, 1 + spread, size=trials)
    out = []
    for factor in factors:
        other = copy.deepcopy(model)
        other.body_mass[1:] *= factor
        other.body_inertia[1:] *= factor
        mujoco.mj_setConst(other, mujoco.MjData(other))
        out.append(other)
    return out


def default_weights(model: mujoco.MjModel) -> dict[str, float]:
    """Weight 1 on the position of every actuated joint."""
    try:
        actuators = joint_actuators(model)
    except ValueError as error:
        _fail(
            "experiment.mujoco.weights",
            f"is empty, and the default (the actuated joints' positions) does not apply ({error}); "
            "name the states to weight, e.g. experiment.mujoco.weights={root.x:1,root.y:1,root.z:1}",
        )
    return {joint_name(model, a.joint): 1.0 for a in sorted(actuators, key=lambda a: a.joint)}


def build_mujoco_experiment(cfg: DictConfig) -> Experiment:
    """The :class:`~difftune_torch.builder.Experiment` of ``cfg.experiment`` with ``experiment.mujoco`` set."""
    exp, options = cfg.experiment, RunOptions.from_config(cfg)
    dtype = DTYPES[cfg.dtype]
    _refuse_options(cfg)
    with _keyed("experiment.mujoco.xml"):
        model = load_model(exp.mujoco.xml)
    substeps = substeps_for(model, float(exp.dt), exp.mujoco.substeps)
    spread = float(exp.mujoco.mass_spread)
    trial_models = None
    if spread and options.trials > 1:
        trial_models = randomised_models(model, options.trials, spread, int(cfg.seed))
    system = _build(exp.system, "experiment.system", model=model, substeps=substeps, trial_models=trial_models)
    if not isinstance(system, MuJoCoSystem):
        _fail("experiment.system", f"must build a difftune_torch.mujoco.MuJoCoSystem, got {type(system).__name__}")
    controller = _build(exp.controller, "experiment.controller", system=system).to(dtype=dtype)
    reference = _build(exp.reference, "experiment.reference", system=system)
    with _keyed("experiment.dt"):
        times = sample_times(exp.duration, exp.dt, dtype=dtype)
    samples = reference(times)
    if len(exp.x0) == 0:
        x0 = system.initial_state().to(dtype)
    else:
        x0 = torch.tensor(list(exp.x0), dtype=dtype)
        if x0.shape != (system.state_dim,):
            _fail(
                "experiment.x0",
                f"{x0.numel()} entries, the model's state (qpos, qvel, act) has {system.state_dim}: "
                f"{', '.join(system.state_names)} (or [] for qpos0 at rest)",
            )
    try:
        with torch.no_grad():
            u0 = controller(x0, {key: value[0] for key, value in samples.items()})
    except Exception as error:
        _fail("experiment.controller", f"fails on the model's initial state: {error}")
    if u0.shape != (model.nu,):
        names = [actuator_name(model, a) for a in range(model.nu)]
        _fail(
            "experiment.controller",
            f"gives {tuple(u0.shape)} controls, the model has {model.nu} actuators ({', '.join(names)})",
        )
    if not torch.isfinite(u0).all():
        _fail("experiment.controller", f"gives non-finite controls {u0.tolist()} at the initial state")
    if len(exp.loss.state_weights):
        weights = [float(w) for w in exp.loss.state_weights]
    else:
        by_name = exp.mujoco.weights if len(exp.mujoco.weights) else default_weights(model)
        with _keyed("experiment.mujoco.weights"):
            weights = TrackingLoss.weights_by_name(system.state_names, dict(by_name))
    gram_weights = exp.loss.get("gram_state_weights")
    gram_control = exp.loss.get("gram_control_weight")
    with _keyed("experiment.loss"):
        loss = TrackingLoss(
            weights,
            float(exp.loss.control_weight),
            gram_state_weights=None if gram_weights is None else list(gram_weights),
            gram_control_weight=None if gram_control is None else float(gram_control),
            robust=exp.loss.get("robust"),
            robust_scale=float(exp.loss.get("robust_scale", 1.0)),
            difference=system.state_difference if system.quaternions else None,
        )
        loss.weighted_indices(system.state_dim)
    if options.per_trial:
        controller.batch_gains(options.trials)
    if options.trials > 1:
        x0 = x0.expand(options.trials, -1).clone()
    plant = MuJoCoPlant(system)
    experiment = Experiment(exp.name, system, plant, controller, samples, times, x0, loss, options=options)
    nominal_system = system
    if trial_models is not None:  # the margins are the nominal model's, not the randomised trials'
        nominal_system = _build(exp.system, "experiment.system", model=model, substeps=substeps, trial_models=None)
    nominal_plant = plant if nominal_system is system else MuJoCoPlant(nominal_system)
    physical_x0 = x0.reshape(-1, x0.shape[-1])[0]
    experiment.nominal = NominalLoop(nominal_plant, nominal_system, controller, samples, physical_x0, times, loss)
    _build_ensemble(cfg, experiment, torch.device("cpu"), dtype, make_plant=lambda member, _: MuJoCoPlant(member))
    return experiment
