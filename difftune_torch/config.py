"""Typed configuration schema for the experiment runner (Hydra structured configs).

OmegaConf checks the types when the YAML presets and command-line overrides
merge into these dataclasses; :func:`validate` checks the values. Both run
before any computation, and both name the offending key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

#: Optimizer names resolved from the ``optimizer`` config group (the YAML files).
PLANT_KINDS = ("ode", "discrete")
DTYPES = ("float32", "float64")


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


@dataclass
class LossConfig:
    state_weights: list[float] = MISSING
    control_weight: float = 0.0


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
    loss: LossConfig = field(default_factory=LossConfig)
    iterations: int = 100
    rtol: float = 0.0
    # The paper's hyperparameters for this case, read by the optimizer presets.
    hparams: dict[str, float] = field(default_factory=dict)
    # What the controller sees instead of the true state (sensors + estimator):
    # a _target_ node building a factory ``(Experiment) -> simulate``, or null
    # for full state feedback. ``simulate(controller) -> ClosedLoopTrajectory``.
    estimator: Any = None


@dataclass
class RunConfig:
    experiment: ExperimentConfig = MISSING
    optimizer: Any = MISSING
    iterations: int = 100
    trials: int = 1
    seed: int = 0
    rtol: float = 0.0
    threads: int = 1
    device: str = "cpu"
    dtype: str = "float64"
    chunk_size: int | None = None


def register_configs() -> None:
    store = ConfigStore.instance()
    store.store(name="run_schema", node=RunConfig)
    store.store(group="experiment", name="experiment_schema", node=ExperimentConfig)


def _fail(key: str, problem: str) -> None:
    raise ValueError(f"config error at '{key}': {problem}")


def validate(cfg: DictConfig) -> None:
    """Reject values that type checks cannot catch, naming the key."""
    if cfg.iterations < 0:
        _fail("iterations", f"must be >= 0, got {cfg.iterations}")
    if cfg.trials < 1:
        _fail("trials", f"must be >= 1, got {cfg.trials}")
    if cfg.rtol < 0:
        _fail("rtol", f"must be >= 0, got {cfg.rtol}")
    if cfg.threads < 1:
        _fail("threads", f"must be >= 1, got {cfg.threads}")
    if cfg.dtype not in DTYPES:
        _fail("dtype", f"must be one of {DTYPES}, got {cfg.dtype!r}")
    if cfg.chunk_size is not None and cfg.chunk_size < 1:
        _fail("chunk_size", f"must be >= 1, got {cfg.chunk_size}")
    exp = cfg.experiment
    if exp.dt <= 0:
        _fail("experiment.dt", f"must be positive, got {exp.dt}")
    if exp.duration <= exp.dt:
        _fail("experiment.duration", f"must exceed dt={exp.dt}, got {exp.duration}")
    if exp.plant.kind not in PLANT_KINDS:
        _fail("experiment.plant.kind", f"must be one of {PLANT_KINDS}, got {exp.plant.kind!r}")
    if exp.plant.substeps < 1:
        _fail("experiment.plant.substeps", f"must be >= 1, got {exp.plant.substeps}")
    if any(w < 0 for w in exp.loss.state_weights):
        _fail("experiment.loss.state_weights", f"must be >= 0, got {list(exp.loss.state_weights)}")
    if exp.loss.control_weight < 0:
        _fail("experiment.loss.control_weight", f"must be >= 0, got {exp.loss.control_weight}")
    for key in ("system", "controller", "reference"):
        node = exp[key]
        if not isinstance(node, DictConfig) or "_target_" not in node:
            _fail(f"experiment.{key}", "must be a mapping with a _target_ naming the class to build")
    opt = cfg.optimizer
    if not isinstance(opt, DictConfig) or "_target_" not in opt or "name" not in opt:
        _fail("optimizer", "must be a mapping with 'name' and '_target_' (pick one of configs/optimizer/)")
