"""Build a tuning problem from a configuration, run it, and summarise it for results.json."""

from __future__ import annotations

import json
import logging
import math
import os
import random
import sys
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from tqdm import tqdm

from .checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from .config import validate
from .controllers.base import Controller
from .loss import TrackingLoss
from .recording import Recorder
from .rollout import ClosedLoopTrajectory, DiscretePlant, ODEPlant, Plant, rollout
from .systems.base import IntegratedSystem, System
from .trajectories.base import ReferenceSamples, sample_times
from .tuner import Tuner, TuningResult, _rng_state, _set_rng_state

logger = logging.getLogger(__name__)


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


_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def seed_everything(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def _build(node: DictConfig, key: str, **kwargs: Any):
    try:
        return instantiate(node, **kwargs)
    except Exception as error:  # instantiate wraps the cause; keep the key in the message
        raise ValueError(f"config error at '{key}': could not build {node.get('_target_')!r}: {error}") from error


def _plant_compile(cfg: DictConfig) -> dict[str, bool]:
    method = cfg.experiment.plant.method
    if cfg.compile and method not in ODEPlant.COMPILABLE_METHODS:
        raise ValueError(
            f"config error at 'compile': compile=true needs plant method one of {ODEPlant.COMPILABLE_METHODS}, "
            f"got experiment.plant.method={method!r}"
        )
    return {"compile": bool(cfg.compile)}


def build_experiment(cfg: DictConfig) -> Experiment:
    exp = cfg.experiment
    dtype = _DTYPES[cfg.dtype]
    device = torch.device(cfg.device)
    model = _build(exp.system, "experiment.system").to(device=device, dtype=dtype)
    controller = _build(exp.controller, "experiment.controller").to(device=device, dtype=dtype)
    if not isinstance(model, System):
        raise ValueError(f"config error at 'experiment.system': {type(model).__name__} is not a difftune_torch System")
    if not isinstance(controller, Controller):
        raise ValueError(
            f"config error at 'experiment.controller': {type(controller).__name__} is not a difftune_torch Controller"
        )
    reference = _build(exp.reference, "experiment.reference")
    times = sample_times(exp.duration, exp.dt, dtype=dtype, device=device)
    samples = reference(times)
    x0 = torch.tensor(list(exp.x0), dtype=dtype, device=device)
    if x0.shape != (model.state_dim,):
        raise ValueError(
            f"config error at 'experiment.x0': {x0.numel()} entries, {type(model).__name__} has {model.state_dim} states"
        )
    plant_system = model
    if exp.plant.system is not None:
        plant_system = _build(exp.plant.system, "experiment.plant.system").to(device=device, dtype=dtype)
        if not isinstance(plant_system, System) or plant_system.state_dim != model.state_dim:
            raise ValueError(
                "config error at 'experiment.plant.system': must be a System with the model's "
                f"{model.state_dim} states"
            )
    if exp.plant.kind == "ode":
        plant: Plant = ODEPlant(
            plant_system,
            method=exp.plant.method,
            substeps=exp.plant.substeps,
            rtol=exp.plant.rtol,
            atol=exp.plant.atol,
            **_plant_compile(cfg),
        )
    else:
        plant = DiscretePlant(plant_system, compile=cfg.compile)
    if exp.plant.wrapper is not None:
        wrap = _build(exp.plant.wrapper, "experiment.plant.wrapper")
        try:
            plant = wrap(plant)
        except Exception as error:
            raise ValueError(f"config error at 'experiment.plant.wrapper': wrapping the plant failed: {error}") from error
        if not isinstance(plant, Plant):
            raise ValueError("config error at 'experiment.plant.wrapper': must build a Plant around the plant")
    if exp.model_step == "plant":  # the sensitivities' model: the model's rhs, integrated as the plant does
        model = IntegratedSystem(model, exp.plant.method, exp.plant.substeps)
    loss = TrackingLoss(list(exp.loss.state_weights), float(exp.loss.control_weight))
    loss.weighted_indices(model.state_dim)  # checks the weight count now, not mid-run
    if cfg.trials > 1:
        controller.batch_gains(cfg.trials)
        x0 = x0.expand(cfg.trials, -1).clone()
    experiment = Experiment(exp.name, model, plant, controller, samples, times, x0, loss)
    if exp.estimator is not None:
        factory = _build(exp.estimator, "experiment.estimator")
        experiment.simulate = factory(experiment)
    return experiment


def build_optimizer(cfg: DictConfig, controller: Controller) -> torch.optim.Optimizer:
    options = OmegaConf.to_container(cfg.optimizer, resolve=True)
    name = options.pop("name")
    try:
        return instantiate(options, params=controller.gain_param_groups(), _convert_="all")
    except Exception as error:
        raise ValueError(f"config error at 'optimizer' ({name}): {error}") from error


def summarise(cfg: DictConfig, experiment: Experiment, result: TuningResult) -> dict[str, Any]:
    """The results.json payload (keys from SPEC.md Conventions)."""
    controller = experiment.controller
    per_trial = controller.num_trials is not None
    loss = result.loss_history if per_trial else result.total_loss_history.unsqueeze(-1)
    rmse = result.rmse_history
    named_initial = _named(controller, result.initial_gains)
    named_final = _named(controller, result.final_gains)
    out: dict[str, Any] = {
        "experiment": experiment.name,
        "optimizer": cfg.optimizer.name,
        "iterations": result.iterations,
        "status": result.status,
        "message": result.message,
        "gain_names": result.gain_names,
        "initial_rmse": _mean(rmse[0]),
        "final_rmse": _mean(rmse[-1]),
        "rmse_history": [_mean(r) for r in rmse],
        "loss_history": [_mean(v) for v in loss],
        "initial_gains": named_initial,
        "gains": named_final,
        "wall_time_s": result.wall_time_s,
        "trials": cfg.trials,
        "seed": cfg.seed,
        "steps": _step_counts(result.step_info),
    }
    if per_trial and loss.shape[-1] > 1:
        out["loss_history_mean"] = [_mean(v) for v in loss]
        out["loss_history_std"] = [float(v.std()) for v in loss]
        final = result.final_gains
        out["gains_mean"] = _named(controller, final.mean(0))
        out["gains_std"] = _named(controller, final.std(0))
        out["final_rmse_std"] = float(rmse[-1].std())
    return out


def _step_counts(step_info: list[dict]) -> dict[str, int]:
    """How many steps were accepted, rejected, or found converged (per trial, summed)."""
    counts = {"accepted": 0, "rejected": 0, "converged": 0}
    for record in step_info:
        decision = record.get("decision", "accepted")
        for d in (decision,) if isinstance(decision, str) else decision:
            counts[d] = counts.get(d, 0) + 1
    return counts


def _mean(value: torch.Tensor) -> float:
    return float(value.double().mean())


def _named(controller: Controller, theta: torch.Tensor) -> dict[str, Any]:
    """``{gain name: value}``; vector gains become lists, per-trial gains lists per trial."""
    out = {}
    for name, value in controller.unflatten_gains(theta).items():
        value = value.detach().cpu()
        out[name] = value.item() if value.ndim == 0 else value.tolist()
    return out


def default_threads(trials: int) -> int:
    """Intra-op threads when the config leaves them open.

    One trial runs thousands of tiny kernels, where extra threads only add overhead;
    a batch of trials makes the per-sample Jacobians big enough to split
    (benchmarks/RESULTS.md, thread study: 2 threads took 0.63× the time at batch
    100, 1.11× at batch 1).
    """
    return 1 if trials == 1 else (os.cpu_count() or 1)


@contextmanager
def job_state(seed: int, threads: int):
    """One job's global state: seeds python/numpy/torch and sets the thread count, then restores both.

    Several jobs of a sweep may run one after another in one process (the basic
    launcher); each starts from the same seeded state and leaves the process as
    it found it.
    """
    saved_threads = torch.get_num_threads()
    saved_rng = _rng_state()
    torch.set_num_threads(threads)
    seed_everything(seed)
    try:
        yield
    finally:
        torch.set_num_threads(saved_threads)
        _set_rng_state(saved_rng)


def _progress_bar(cfg: DictConfig, name: str, total: int, initial: int):
    enabled = bool(cfg.logging.progress) and sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=name, unit="it", disable=not enabled, leave=False,
                dynamic_ncols=True)


def run_experiment(
    cfg: DictConfig,
    output_dir: Path | None = None,
    callback: Callable[[Tuner, int], None] | None = None,
) -> dict[str, Any]:
    """Validate, build, tune, and write the run's outputs into ``output_dir``.

    Writes ``results.json``, TensorBoard events, ``loss.png`` and
    ``tracking.png``, and ``checkpoint.pt`` after every iteration (each as
    ``cfg.logging`` allows). With ``cfg.resume`` a checkpoint in ``output_dir``
    is continued; the result is the same as that of an uninterrupted run.
    ``callback(tuner, iteration)`` runs after each iteration's checkpoint.
    With ``output_dir=None`` nothing is written. Returns the results.json payload.
    """
    validate(cfg)
    with job_state(int(cfg.seed), default_threads(cfg.trials) if cfg.threads is None else int(cfg.threads)):
        return _run(cfg, None if output_dir is None else Path(output_dir), callback)


def _run(cfg: DictConfig, output_dir: Path | None, callback) -> dict[str, Any]:
    log = cfg.logging
    experiment = build_experiment(cfg)
    optimizer = build_optimizer(cfg, experiment.controller)
    tuner = Tuner(
        experiment.model,
        experiment.controller,
        experiment.reference,
        experiment.times,
        experiment.x0,
        experiment.loss,
        optimizer,
        plant=None if experiment.simulate is not None else experiment.plant,
        simulate=experiment.simulate,
        chunk_size=cfg.chunk_size,
        compile=cfg.compile,
    )
    initial_gains = experiment.controller.gains_vector()
    iterations = int(cfg.iterations)
    extras, true_rmse = _stateful_parts(experiment)
    checkpoint = None
    resumed_at = None
    if output_dir is not None:
        output_dir.mkdir(parents=True, exist_ok=True)
        checkpoint = output_dir / CHECKPOINT_NAME
    if cfg.resume:
        if checkpoint is None:
            raise ValueError("config error at 'resume': resuming needs the run directory that holds checkpoint.pt")
        if checkpoint.exists():
            tuner.load_state_dict(load_checkpoint(checkpoint, cfg, extras))
            resumed_at = tuner.iteration
            if tuner.status == "max_iterations" and iterations > tuner.iteration:
                tuner.status = "running"  # a larger budget extends a finished run
            logger.info("resumed %s at iteration %d (status %s)", checkpoint, resumed_at, tuner.status)
        else:
            logger.info("resume=true but no %s yet: starting afresh", checkpoint)
    save = checkpoint is not None and bool(log.checkpoint)
    recorder = Recorder(output_dir, enabled=bool(log.tensorboard) and output_dir is not None,
                        purge_step=None if resumed_at is None else resumed_at + 1, flush_secs=int(log.flush_secs))
    bar = _progress_bar(cfg, f"{experiment.name}/{cfg.optimizer.name}", iterations, tuner.iteration)
    try:
        recorder.restore_totals(tuner)

        def after_iteration(t: Tuner, iteration: int) -> None:
            if true_rmse is not None:
                true_rmse(t, iteration)
            recorder.log_iteration(t, iteration)
            if save:
                recorder.flush()
                save_checkpoint(checkpoint, t, cfg, extras)
            if iteration > 0:
                bar.update(1)
            bar.set_postfix(rmse=f"{float(t.history[-1].rmse.double().mean()):.4g}", refresh=False)
            if callback is not None:
                callback(t, iteration)

        result = tuner.run(iterations, rtol=float(cfg.rtol), callback=after_iteration,
                            stop_on_rise=bool(cfg.stop_on_rise))
        if save:
            save_checkpoint(checkpoint, tuner, cfg, extras)
    finally:
        bar.close()
        recorder.close()
    summary = summarise(cfg, experiment, result)
    if true_rmse is not None:
        summary.update(true_rmse.summary())
    if output_dir is not None:
        (output_dir / "results.json").write_text(json.dumps(_jsonable(summary), indent=2))
        if log.figures:
            write_figures(cfg, experiment, result, initial_gains, output_dir)
    return summary


def _stateful_parts(experiment: Experiment) -> tuple[dict[str, Any], Any]:
    """What besides the tuner a checkpoint must hold, and the true-RMSE recorder of an estimator loop.

    A ``simulate`` with ``state_dict()``/``load_state_dict()`` is saved whole;
    otherwise its ``noise`` stream, when it has one (the EKF hook's
    :class:`~difftune_torch.estimation.NoiseStream`, which does not use torch's
    global RNG). With an estimator in the loop the true (not seen) RMSE is
    recorded per iteration and added to results.json.
    """
    simulate = experiment.simulate
    extras: dict[str, Any] = {}
    if simulate is None:
        return extras, None
    if callable(getattr(simulate, "state_dict", None)) and callable(getattr(simulate, "load_state_dict", None)):
        extras["simulate"] = simulate
    elif callable(getattr(getattr(simulate, "noise", None), "state_dict", None)):
        extras["noise"] = simulate.noise
    true_rmse = None
    if hasattr(simulate, "noise"):
        try:
            from .estimation import TrueRMSERecorder
        except ImportError:  # pragma: no cover - estimation package absent
            TrueRMSERecorder = None
        if TrueRMSERecorder is not None:
            true_rmse = TrueRMSERecorder(experiment.loss)
            extras["true_rmse"] = true_rmse
    return extras, true_rmse


def write_figures(cfg: DictConfig, experiment: Experiment, result: TuningResult, initial_gains: torch.Tensor,
                  output_dir: Path) -> list[Path]:
    """``loss.png`` and ``tracking.png``. The tracking plot is the noise-free loop (the plant,
    full state feedback) at the initial and the tuned gains; with several trials, trial 0."""
    from . import figures

    title = f"{experiment.name} / {cfg.optimizer.name}"
    per_trial = experiment.controller.num_trials is not None
    loss = result.loss_history if per_trial else result.total_loss_history
    paths = [figures.loss_curve(loss.detach().cpu().numpy(), output_dir / "loss.png", title=title)]
    controller = experiment.controller
    final = controller.gains_vector()
    runs = {}
    try:
        for label, gains in (("initial gains", initial_gains), ("tuned gains", result.final_gains)):
            controller.set_gains_vector(gains.to(final))
            trajectory = rollout(experiment.plant, controller, experiment.reference, experiment.x0, experiment.times)
            runs[label] = trajectory.states[0].detach().cpu().numpy()
    finally:
        controller.set_gains_vector(final)
    reference = trajectory.reference["state"][0].detach().cpu().numpy()
    index, _ = experiment.loss.weighted_indices(experiment.model.state_dim)
    names = list(experiment.model.state_names) or [f"x{i}" for i in range(experiment.model.state_dim)]
    paths.append(
        figures.tracking_plot(experiment.times.cpu().numpy(), reference, runs, index.tolist()[:3], names,
                              output_dir / "tracking.png", title=title)
    )
    return paths


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
