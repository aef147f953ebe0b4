"""Typed configuration schema for the experiment runner (Hydra structured configs).

OmegaConf checks the types when the YAML presets and command-line overrides
merge into these dataclasses; :func:`validate` checks the values that no
constructor checks (the run's own keys, and how keys combine). Both run before
any computation, and both name the offending key; the builder names the key of
any error a constructor raises.

The optimizer schemas take their defaults from the optimizers' constructors
(:func:`constructor_default`), so a default lives in one place.

Config groups (``configs/``):

- ``experiment``: the tuning problem (``dubins_circle``, ``quad_circle``, ``quad_figure8``
  and the noisy variants), typed by :class:`ExperimentConfig`;
- ``optimizer``: ``gd``, ``gdm``, ``ls``, ``gn``, ``lm``, ``bfgs`` (the paper's methods; ``ls`` is
  safeguarded, ``ls_paper`` takes every step unchecked), ``alm``, ``dbfgs`` (the robust
  second-order ones) and ``custom`` (any ``_target_``),
  each typed by its schema below;
- ``plant`` (packaged at ``experiment.plant``): how the loop is simulated;
- ``estimator`` (packaged at ``experiment.estimator``): sensors and state estimator;
- ``logging``: TensorBoard, figures, checkpoints, the progress bar.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
from dataclasses import dataclass, field
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from . import optim

PLANT_KINDS = ("ode", "discrete")
#: Where the model's discrete step comes from: its own ``step``, or the plant's integrator
#: applied to its ``rhs`` (:class:`~difftune_torch.systems.IntegratedSystem`).
MODEL_STEPS = ("system", "plant")
#: The ``dtype`` names the runner accepts and the torch dtypes they build in.
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def constructor_default(cls: type, name: str) -> Any:
    """The default of keyword ``name`` in ``cls``'s constructor (or the first base constructor that takes it).

    The schema fields below are typed for the command line but restate no default.
    """
    for klass in cls.__mro__:
        parameter = inspect.signature(klass.__init__).parameters.get(name) if "__init__" in vars(klass) else None
        if parameter is not None and parameter.default is not inspect.Parameter.empty:
            return parameter.default
    raise TypeError(f"{cls.__name__}() has no keyword {name!r} with a default")


@dataclass
class PlantConfig:
    kind: str = "ode"
    method: str = "rk4"
    substeps: int = 1
    rtol: float = 1e-9
    atol: float = 1e-11
    # A different system for the plant than the model the sensitivities use
    # (model mismatch): a _target_ node, or null for the model itself.
    system: Any = None
    # Wraps the built plant: a _target_ node with _partial_: true called with the plant,
    # e.g. difftune_torch.systems.quadrotor.SO3ProjectedPlant (plant=ode_rk4_so3).
    wrapper: Any = None
    # Actuation delay in whole samples: the control computed at sample k acts from sample k + delay
    # (the first control held until then); the sensitivities' model carries the pending controls.
    delay: int = 0


@dataclass
class LossConfig:
    state_weights: list[float] = MISSING
    control_weight: float = 0.0
    # The metric of the Gram matrix G apart from the loss (null: the loss's own weights,
    # the exact Gauss-Newton matrix); L and g always use the loss weights.
    gram_state_weights: list[float] | None = None
    gram_control_weight: float | None = None
    # A robust loss on each sample's weighted state error (null: quadratic; "huber", "soft_l1", "cauchy")
    # and its scale, in the units of the weighted error.
    robust: str | None = None
    robust_scale: float = 1.0


@dataclass
class MuJoCoConfig:
    """``experiment.mujoco``: the problem is a MuJoCo model (``difftune_torch.mujoco``, the ``mujoco`` extra).

    The builder then builds the system from ``xml`` (passing it and the substeps to
    ``experiment.system``'s target), the controller and the reference from the system, the
    MuJoCo plant, and the loss from ``weights``; ``experiment.x0: []`` starts at the model's
    ``qpos0`` at rest, ``experiment.loss.state_weights: []`` takes ``weights``.
    """

    # An MJCF file: a packaged model's name (arm.xml, quadrotor.xml) or a path.
    xml: str = MISSING
    # mj_steps per sample: experiment.dt / timestep (null: derived from them; an error if dt is not a multiple).
    substeps: int | None = None
    # Loss weights by state or joint name ("elbow", "root.x"; a joint names all its positions);
    # empty: the positions of the actuated joints, weight 1.
    weights: dict[str, float] = field(default_factory=dict)
    # With trials > 1: every trial's body masses and inertias scaled by its own factor, uniform in
    # [1 - mass_spread, 1 + mass_spread] (drawn from the seed); 0: every trial has the nominal model.
    mass_spread: float = 0.0


@dataclass
class EnsembleConfig:
    """Tuning one gain set for several plants at once (``members``), and judging it on fresh ones (``heldout``)."""

    #: Plants tuned together, sharing the gains; member 0 is the nominal plant, the others are drawn from the
    #: ranges below. 1: the nominal plant alone.
    members: int = 1
    #: Uniform ranges [low, high] of the scale of the system's mass and inertia (null: nominal).
    mass_scale: list[float] | None = None
    inertia_scale: list[float] | None = None
    #: Uniform ranges [low, high] of any other numeric parameter of the system, by attribute name.
    parameters: dict[str, list[float]] = field(default_factory=dict)
    #: Range [low, high] of whole samples of actuation delay (null: experiment.plant.delay for all).
    delay_samples: list[int] | None = None
    #: The loss is the mean over the members; worst: the mean over the k members with the largest loss.
    worst: int | None = None
    #: Fresh members (drawn from the same ranges) the initial and the final gains are measured on.
    heldout: int = 0
    seed: int = 0


@dataclass
class ExperimentConfig:
    name: str = MISSING
    system: Any = MISSING
    controller: Any = MISSING
    reference: Any = MISSING
    dt: float = MISSING
    duration: float = MISSING
    x0: list[float] = MISSING
    plant: PlantConfig = field(default_factory=PlantConfig)
    # The discrete model whose Jacobians drive the sensitivities: "system" (the system's own
    # step) or "plant" (its rhs integrated as the ODE plant does: exact gradients of the
    # simulated loss; needs plant.kind=ode with method euler or rk4).
    model_step: str = "system"
    loss: LossConfig = field(default_factory=LossConfig)
    iterations: int = 100
    rtol: float = 0.0
    # The paper's hyperparameters for this case, read by the optimizer presets.
    hparams: dict[str, Any] = field(default_factory=dict)
    # What the controller sees instead of the true state (sensors + estimator):
    # a _target_ node building a factory ``(Experiment) -> simulate``, or null
    # for full state feedback. ``simulate(controller) -> ClosedLoopTrajectory``.
    estimator: Any = None
    # A MuJoCo model as the plant and the source of the step Jacobians (MuJoCoConfig); null: not MuJoCo.
    mujoco: MuJoCoConfig | None = None
    # Tuning over an ensemble of plants and evaluating on held-out ones (EnsembleConfig).
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)


# -- optimizers ------------------------------------------------------------------------------


@dataclass
class OptimizerConfig:
    """Every optimizer preset: a ``name`` (for logs and output paths) and the class to build."""

    name: str = MISSING
    _target_: str = MISSING
    #: The run's ``delay_margin`` this preset chooses (configs/config.yaml reads it; not an optimizer argument).
    delay_margin: int = 0


_D = constructor_default
_LS, _GN, _LM, _ALM = optim.LineSearch, optim.GaussNewton, optim.LevenbergMarquardt, optim.AdaptiveLevenbergMarquardt
_BFGS, _DBFGS = optim.BFGS, optim.DampedBFGS


@dataclass
class SGDConfig(OptimizerConfig):
    """``torch.optim.SGD``: GD (``momentum: 0``) and GDM (Polyak momentum); ``lr`` has no default here."""

    _target_: str = "torch.optim.SGD"
    lr: float = MISSING
    momentum: float = _D(torch.optim.SGD, "momentum")
    dampening: float = _D(torch.optim.SGD, "dampening")
    weight_decay: float = _D(torch.optim.SGD, "weight_decay")
    nesterov: bool = _D(torch.optim.SGD, "nesterov")


@dataclass
class LineSearchConfig(OptimizerConfig):
    _target_: str = "difftune_torch.optim.LineSearch"
    safeguard: bool = _D(_LS, "safeguard")
    max_backtracks: int = _D(_LS, "max_backtracks")
    warm_start: bool = _D(_LS, "warm_start")
    projection: str = _D(_LS, "projection")


@dataclass
class GaussNewtonConfig(OptimizerConfig):
    _target_: str = "difftune_torch.optim.GaussNewton"
    rcond: float | None = _D(_GN, "rcond")
    safeguard: bool = _D(_GN, "safeguard")
    max_backtracks: int = _D(_GN, "max_backtracks")
    max_step: float | None = _D(_GN, "max_step")
    subspace: bool = _D(_GN, "subspace")
    projection: str = _D(_GN, "projection")


@dataclass
class LevenbergMarquardtConfig(OptimizerConfig):
    """``damping`` has no default here: the presets take the paper's per experiment."""

    _target_: str = "difftune_torch.optim.LevenbergMarquardt"
    damping: float = MISSING
    projection: str = _D(_LM, "projection")


@dataclass
class AdaptiveLevenbergMarquardtConfig(OptimizerConfig):
    _target_: str = "difftune_torch.optim.AdaptiveLevenbergMarquardt"
    tau: float = _D(_ALM, "tau")
    eta: float = _D(_ALM, "eta")
    max_trials: int = _D(_ALM, "max_trials")
    scaling: Any = _D(_ALM, "scaling")  # "auto", true or false
    dogleg: bool = _D(_ALM, "dogleg")
    trust_region: Any = _D(_ALM, "trust_region")  # "auto", "trf", "minpack", true (= "minpack") or false


@dataclass
class BFGSConfig(OptimizerConfig):
    _target_: str = "difftune_torch.optim.BFGS"
    safeguard: bool = _D(_BFGS, "safeguard")
    max_backtracks: int = _D(_BFGS, "max_backtracks")
    warm_start: bool = _D(_BFGS, "warm_start")
    projection: str = _D(_BFGS, "projection")


@dataclass
class DampedBFGSConfig(OptimizerConfig):
    _target_: str = "difftune_torch.optim.DampedBFGS"
    max_backtracks: int = _D(_DBFGS, "max_backtracks")
    warm_start: bool = _D(_DBFGS, "warm_start")


OPTIMIZER_SCHEMAS = {
    "sgd_schema": SGDConfig,
    "ls_schema": LineSearchConfig,
    "gn_schema": GaussNewtonConfig,
    "lm_schema": LevenbergMarquardtConfig,
    "alm_schema": AdaptiveLevenbergMarquardtConfig,
    "bfgs_schema": BFGSConfig,
    "dbfgs_schema": DampedBFGSConfig,
}


# -- logging and the run ---------------------------------------------------------------------


@dataclass
class LoggingConfig:
    #: TensorBoard event files in the run directory (``tensorboard --logdir <dir>``).
    tensorboard: bool = True
    #: PNG figures: the loss curve and the tracking plot.
    figures: bool = True
    #: ``checkpoint.pt`` after every iteration (needed for ``resume=true``).
    checkpoint: bool = True
    #: A tqdm progress bar on the terminal (never when stderr is not a TTY).
    progress: bool = True
    #: Seconds between TensorBoard flushes.
    flush_secs: int = 10
    #: The stability margins of the initial and the tuned gains in results.json, the summary and
    #: TensorBoard (difftune_torch.margins; a few dozen rollouts of the nominal plant).
    margins: bool = True


@dataclass
class RunConfig:
    experiment: ExperimentConfig = MISSING
    optimizer: Any = MISSING
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    iterations: int = 100
    trials: int = 1
    #: Every trial its own gains (true) or one set shared by all, their losses added (false);
    #: null: per trial whenever trials > 1.
    per_trial: bool | None = None
    seed: int = 0
    rtol: float = 0.0
    #: also stop when the loss rises (relative reduction below rtol, the paper's literal rule)
    stop_on_rise: bool = False
    #: Tuner.run's stall tests (step collapse, model mismatch) after this many steps; null: never
    stall_iterations: int | None = 5
    #: Tuner.run's halvings of a step into instability; 0 ends the run at such a step (DiffTune)
    max_backtracks: int = 10
    threads: int | None = None
    device: str = "cpu"
    dtype: str = "float64"
    chunk_size: int | None = None
    #: torch.compile the closed loop, the EKF step and the sensitivities (a one-time
    #: compilation; pays off for long runs, see docs/reference/runner.md).
    compile: bool = False
    #: Continue from ``checkpoint.pt`` in the run directory (start afresh when there is none).
    resume: bool = False
    #: Delay margin (whole samples) the tuned gains keep: a step whose gains would leave less is
    #: shortened or refused (stop cause "delay_margin"); 0 turns it off. Margins: difftune_torch.margins.
    delay_margin: int = 0


def register_configs() -> None:
    store = ConfigStore.instance()
    store.store(name="run_schema", node=RunConfig)
    store.store(group="experiment", name="experiment_schema", node=ExperimentConfig)
    store.store(group="logging", name="logging_schema", node=LoggingConfig)
    for name, node in OPTIMIZER_SCHEMAS.items():
        store.store(group="optimizer/schema", name=name.removesuffix("_schema"), node=node)


def _fail(key: str, problem: str) -> None:
    raise ValueError(f"config error at '{key}': {problem}")


def _validate_device(name: str) -> None:
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as error:
        _fail("device", f"{name!r} is not a torch device ({error})")
    available = {"cuda": torch.cuda.is_available, "mps": lambda: torch.backends.mps.is_available()}
    if device.type in available and not available[device.type]():
        _fail("device", f"{name!r} requested, but this torch ({torch.__version__}) sees no {device.type} device")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        _fail("device", f"{name!r} requested, but there are {torch.cuda.device_count()} cuda devices")


def _check_finite(cfg: DictConfig) -> None:
    """Every float the run computes with is a finite number (``nan``/``inf`` pass the type check)."""
    exp = cfg.experiment
    scalars = {
        "rtol": cfg.rtol,
        "experiment.dt": exp.dt,
        "experiment.duration": exp.duration,
        "experiment.rtol": exp.rtol,
        "experiment.plant.rtol": exp.plant.rtol,
        "experiment.plant.atol": exp.plant.atol,
        "experiment.loss.control_weight": exp.loss.control_weight,
    }
    if exp.loss.get("gram_control_weight") is not None:
        scalars["experiment.loss.gram_control_weight"] = exp.loss.gram_control_weight
    for key, value in scalars.items():
        if not math.isfinite(float(value)):
            _fail(key, f"must be a finite number, got {value}")
    lists = {"experiment.x0": exp.x0, "experiment.loss.state_weights": exp.loss.state_weights}
    if exp.loss.get("gram_state_weights") is not None:
        lists["experiment.loss.gram_state_weights"] = exp.loss.gram_state_weights
    for key, values in lists.items():
        bad = [i for i, v in enumerate(values) if not math.isfinite(float(v))]
        if bad:
            _fail(f"{key}[{bad[0]}]", f"must be a finite number, got {values[bad[0]]}")


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (MemAvailable on Linux, else the physical memory)."""
    with contextlib.suppress(OSError):  # no /proc/meminfo (not Linux): the physical memory below
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def required_memory(cfg: DictConfig) -> tuple[int, int]:
    """``(samples, bytes)``: the samples of one run and a lower bound on the memory it holds.

    The bound counts only the arrays every run keeps whole: the sample times ``(N,)``,
    the reference state ``(N, n)``, and the seen and simulated states ``(B, N, n)``
    and controls ``(B, N, n)`` (``n`` the length of ``x0``, at least the control count in
    every preset), in ``cfg.dtype``. The real peak is higher (the other reference
    entries, the sensitivities' chunks).
    """
    exp = cfg.experiment
    samples = round(float(exp.duration) / float(exp.dt)) + 1
    n = max(len(exp.x0), 1)
    itemsize = torch.empty((), dtype=DTYPES.get(cfg.dtype, torch.float64)).element_size()
    per_sample = 1 + n + 3 * int(cfg.trials) * n
    return samples, samples * per_sample * itemsize


def _check_memory(cfg: DictConfig) -> None:
    samples, needed = required_memory(cfg)
    available = _available_memory()
    if available is not None and needed > available:
        exp = cfg.experiment
        _fail(
            "experiment.duration",
            f"{exp.duration} s at dt={exp.dt} s is {samples} samples: the run would need at "
            f"least {needed / 2**30:.3g} GiB, and {available / 2**30:.3g} GiB of memory is available",
        )


def _check_complete(cfg: DictConfig) -> None:
    """A config node left at its schema's ``???`` (``experiment=experiment_schema``, a preset of one's own
    that forgets a key) is named before anything reads it."""
    for group in ("experiment", "logging"):
        node = cfg[group]
        if not isinstance(node, DictConfig):
            continue
        missing = sorted(k if k.startswith(f"{group}.") else f"{group}.{k}" for k in OmegaConf.missing_keys(node))
        if missing:
            _fail(
                missing[0],
                f"has no value ({', '.join(missing)} unset): "
                f"'{group}_schema' and other schemas are the types the presets fill in, not presets; choose one "
                f"of configs/{group}/, e.g. {group}={_EXAMPLES[group]}",
            )


_EXAMPLES = {"experiment": "dubins_circle", "logging": "default"}


def validate(cfg: DictConfig) -> None:
    """Reject values that type checks cannot catch and no constructor checks, naming the key.

    The run's own keys (iterations, trials, rtol, threads, device, dtype, chunk_size), the choices
    the builder switches on (plant kind, model step), how keys combine (duration and dt; a model
    step integrated as the plant does needs an ODE plant), and that the nodes to build name a
    ``_target_``. What a constructor checks (loss weights, substeps, the integration method, the
    optimizer's options) is checked there, when the builder builds it, and named by the builder.
    """
    _check_complete(cfg)
    _check_finite(cfg)
    if cfg.iterations < 0:
        _fail("iterations", f"must be >= 0, got {cfg.iterations}")
    if cfg.trials < 1:
        _fail("trials", f"must be >= 1, got {cfg.trials}")
    if cfg.rtol < 0:
        _fail("rtol", f"must be >= 0, got {cfg.rtol}")
    if cfg.threads is not None and cfg.threads < 1:
        _fail("threads", f"must be >= 1, got {cfg.threads}")
    _validate_device(cfg.device)
    if cfg.dtype not in DTYPES:
        _fail("dtype", f"must be one of {tuple(DTYPES)}, got {cfg.dtype!r}")
    if cfg.chunk_size is not None and cfg.chunk_size < 1:
        _fail("chunk_size", f"must be >= 1, got {cfg.chunk_size}")
    exp = cfg.experiment
    if exp.dt > 0 and exp.duration <= exp.dt:
        _fail("experiment.duration", f"must exceed dt={exp.dt}, got {exp.duration}")
    _check_memory(cfg)
    if exp.plant.kind not in PLANT_KINDS:
        _fail("experiment.plant.kind", f"must be one of {PLANT_KINDS}, got {exp.plant.kind!r}")
    if exp.model_step not in MODEL_STEPS:
        _fail("experiment.model_step", f"must be one of {MODEL_STEPS}, got {exp.model_step!r}")
    if exp.model_step == "plant" and exp.plant.kind != "ode":
        _fail(
            "experiment.model_step",
            "'plant' integrates the model as the ODE plant does, which needs "
            f"experiment.plant.kind=ode; got kind={exp.plant.kind!r}",
        )
    for key in ("system", "controller", "reference"):
        node = exp[key]
        if not isinstance(node, DictConfig) or "_target_" not in node:
            _fail(f"experiment.{key}", "must be a mapping with a _target_ naming the class to build")
    if exp.estimator is not None and (not isinstance(exp.estimator, DictConfig) or "_target_" not in exp.estimator):
        _fail("experiment.estimator", "must be null or a mapping with a _target_ naming the factory to build")
    _validate_ensemble(cfg)
    opt = cfg.optimizer
    if isinstance(opt, DictConfig) and "_target_" in opt.keys() and OmegaConf.is_missing(opt, "_target_"):
        _fail("optimizer._target_", "is missing: name the optimizer class, e.g. optimizer._target_=torch.optim.Adam")
    if not isinstance(opt, DictConfig) or "_target_" not in opt or "name" not in opt:
        _fail("optimizer", "must be a mapping with 'name' and '_target_' (pick one of configs/optimizer/)")
    try:  # the presets interpolate experiment.hparams: fail now, not after the first rollout
        OmegaConf.to_container(opt, resolve=True, throw_on_missing=True)
    except Exception as error:
        key = getattr(error, "full_key", None) or "optimizer"
        _fail(str(key), f"{type(error).__name__}: {error}".splitlines()[0])


def _check_range(key: str, value, whole: bool = False, positive: bool = False) -> None:
    if value is None:
        return
    values = list(value)
    if len(values) != 2 or not all(math.isfinite(float(v)) for v in values) or not values[0] <= values[1]:
        _fail(key, f"must be a range [low, high] of finite numbers with low <= high, got {values}")
    if whole and any(float(v) != int(v) or v < 0 for v in values):
        _fail(key, f"must be whole numbers of samples >= 0, got {values}")
    if positive and values[0] <= 0:
        _fail(key, f"must be positive scales, got {values}")


def _validate_ensemble(cfg: DictConfig) -> None:
    """The delay margin, the plant's delay and ``experiment.ensemble``: values and how they combine."""
    if cfg.get("delay_margin", 0) < 0:
        _fail("delay_margin", f"must be a whole number of samples >= 0 (0: off), got {cfg.delay_margin}")
    exp = cfg.experiment
    if exp.plant.get("delay", 0) < 0:
        _fail("experiment.plant.delay", f"must be a whole number of samples >= 0, got {exp.plant.delay}")
    ens = exp.get("ensemble")
    if ens is None:
        return
    for key in ("members", "heldout"):
        least = 1 if key == "members" else 0
        if ens[key] < least:
            _fail(f"experiment.ensemble.{key}", f"must be >= {least}, got {ens[key]}")
    _check_range("experiment.ensemble.mass_scale", ens.mass_scale, positive=True)
    _check_range("experiment.ensemble.inertia_scale", ens.inertia_scale, positive=True)
    _check_range("experiment.ensemble.delay_samples", ens.delay_samples, whole=True)
    for name, value in ens.parameters.items():
        _check_range(f"experiment.ensemble.parameters.{name}", value)
    if ens.worst is not None and not 1 <= ens.worst <= ens.members:
        _fail("experiment.ensemble.worst", f"must be null or in [1, members={ens.members}], got {ens.worst}")
    augmented = ens.members > 1 or exp.plant.get("delay", 0) > 0
    if augmented and cfg.trials > 1:
        _fail("trials", f"must be 1 with an ensemble or a plant delay (the members are the batch), got {cfg.trials}")
    if (augmented or ens.heldout > 0) and exp.estimator is not None:
        _fail("experiment.estimator", "an ensemble, held-out members or a plant delay need full state feedback")
    if augmented and exp.loss.control_weight > 0:
        _fail(
            "experiment.loss.control_weight",
            "must be 0 with an ensemble or a plant delay (the members' losses weight the tracking error only)",
        )
