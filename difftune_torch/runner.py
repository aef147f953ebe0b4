"""The run loop of one configured job: build, tune, checkpoint, log, and write the outputs."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from tqdm import tqdm

from . import distributed
from .builder import Experiment, build_tuner
from .checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint, saved_budget
from .checks import check_model
from .config import validate
from .figures import write_figures
from .job import default_threads, job_state
from .results import deployability_summary, results_summary, rmse_unit, write_results
from .tensorboard_log import Recorder
from .tuner import Tuner

__all__ = ["RunOutputError", "run_experiment"]

logger = logging.getLogger(__name__)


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


class RunOutputError(OSError):
    """A run's output could not be written: the message names the file and says what is complete."""


def _shows_bar(cfg: DictConfig) -> bool:
    """A progress bar only on a terminal; elsewhere (a log file, nohup, CI) one log line per iteration."""
    return bool(cfg.logging.progress) and sys.stderr.isatty() and sys.stdout.isatty()


def _progress_bar(cfg: DictConfig, name: str, total: int, initial: int) -> tqdm:
    return tqdm(
        total=total, initial=initial, desc=name, unit="it", disable=not _shows_bar(cfg), leave=False, dynamic_ncols=True
    )


def _iteration_line(tuner: Tuner, iteration: int, total: int, unit: str | None, elapsed: float) -> str:
    """``iteration 3/20: loss 0.1234, RMSE 0.0123 m, step 0.0456, elapsed 12.3 s`` (means over trials;
    ``elapsed`` is the wall time since this process started the job, building and checks included)."""
    last = tuner.history[-1]
    step = "-"
    if iteration > 0 and len(tuner.history) > 1:
        step = f"{float((last.gains - tuner.history[-2].gains).double().norm(dim=-1).mean()):.4g}"
    rmse = f"{float(last.rmse.double().mean()):.4g}" + (f" {unit}" if unit else "")
    return (
        f"iteration {iteration}/{total}: loss {float(last.loss.double().mean()):.6g}, RMSE {rmse}, "
        f"step {step}, elapsed {elapsed:.1f} s"
    )


def _check_writable(output_dir: Path) -> None:
    """The run directory exists (or is made) and a file can be created in it, before anything is computed."""
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
        probe = output_dir / f".write_test_{os.getpid()}"
        probe.open("x").close()
        probe.unlink()
    except OSError as error:
        raise RunOutputError(
            f"cannot write to the run directory {output_dir}: {error.strerror or error}; "
            "nothing was computed (choose another with hydra.run.dir=<folder>)"
        ) from None


@contextmanager
def _writing(path: Path, state: str) -> Iterator[None]:
    """Turn a failure to write ``path`` into a :class:`RunOutputError` that says ``state`` (what is complete)."""
    try:
        yield
    except OSError as error:
        if isinstance(error, RunOutputError):
            raise
        raise RunOutputError(f"could not write {path}: {error.strerror or error}; {state}") from error


def _resume(cfg: DictConfig, tuner: Tuner, checkpoint: Path | None, extras: dict[str, Any]) -> int | None:
    """Load ``checkpoint`` into ``tuner`` when ``cfg.resume``; the iteration resumed at, or None.

    A run that ended (converged, stalled, out of iterations) stays ended unless ``iterations``
    is larger than its own budget; then it continues from its last iterate.
    """
    if not cfg.resume:
        return None
    if checkpoint is None:
        raise ValueError("config error at 'resume': resuming needs the run directory that holds checkpoint.pt")
    if not checkpoint.exists():
        logger.info("resume=true but no %s yet: starting afresh", checkpoint)
        return None
    tuner.load_state_dict(load_checkpoint(checkpoint, cfg, extras))
    budget = saved_budget(checkpoint)
    if tuner.status != "running" and int(cfg.iterations) > max(tuner.iteration, budget or 0):
        tuner.status = "running"  # a larger budget extends an ended run
    logger.info("resumed %s at iteration %d (status %s)", checkpoint, tuner.iteration, tuner.status)
    return tuner.iteration


def _ended(cfg: DictConfig, tuner: Tuner, output_dir: Path) -> dict[str, Any] | None:
    """The results of a resumed run that had ended, left as they are (nothing is run or written);
    None when the run goes on or has no results.json yet."""
    results = output_dir / "results.json"
    if tuner.status == "running" or not results.exists():
        return None
    logger.info(
        "the run in %s had ended at iteration %d (status %s): nothing was run and no output changed. "
        "To extend it, resume with a larger iteration budget: resume=true iterations=%d hydra.run.dir=%s",
        output_dir,
        tuner.iteration,
        tuner.status,
        max(tuner.iteration, int(cfg.iterations)) + 50,
        output_dir,
    )
    return json.loads(results.read_text())


def _first_evaluation(cfg: DictConfig, tuner: Tuner, unit: str | None, started: float) -> None:
    """The model check and the first rollout (with its sensitivities), each announced and timed.

    ``Tuner.run`` would do both silently; done here first, its evaluation is memoised on the gains
    and the run reuses it, so the results are the same.
    """
    if getattr(tuner, "check", False):
        logger.info("checking the model under torch.func (shapes, bounds, traceability) ...")
        t0 = time.perf_counter()
        check_model(tuner.model, tuner.controller, tuner.reference, tuner.x0, tuner.times[1] - tuner.times[0])
        tuner.check = False  # passed: Tuner.run need not repeat it
        logger.info("model check passed in %.1f s", time.perf_counter() - t0)
    samples = tuner.times.shape[0]
    compiling = " (compile=true: this includes the one-time compilation)" if cfg.compile else ""
    logger.info("first rollout and sensitivities, %d samples%s ...", samples, compiling)
    t0 = time.perf_counter()
    first = tuner.evaluate()
    rmse = getattr(first.sensitivities, "rmse", None)
    shown = "" if rmse is None else f", RMSE {float(rmse.double().mean()):.4g}" + (f" {unit}" if unit else "")
    logger.info(
        "first rollout done in %.1f s%s (elapsed %.1f s)",
        time.perf_counter() - t0,
        shown,
        time.perf_counter() - started,
    )


def _run(cfg: DictConfig, output_dir: Path | None, callback) -> dict[str, Any]:
    started = time.perf_counter()
    log = cfg.logging
    logger.info("building %s with optimizer %s ...", cfg.experiment.name, cfg.optimizer.name)
    experiment, tuner = build_tuner(cfg)
    initial_gains = experiment.controller.gains_vector()
    iterations = int(cfg.iterations)
    extras, true_rmse = _stateful_parts(experiment)
    checkpoint = None
    writes = distributed.is_main_process()  # under torchrun only process 0 writes; every process resumes
    if output_dir is not None:
        if writes:
            _check_writable(output_dir)
        checkpoint = output_dir / CHECKPOINT_NAME
    resumed_at = _resume(cfg, tuner, checkpoint, extras)
    if resumed_at is not None and output_dir is not None and (ended := _ended(cfg, tuner, output_dir)) is not None:
        return ended
    unit = rmse_unit(experiment)
    if resumed_at is None:
        _first_evaluation(cfg, tuner, unit, started)
    save = checkpoint is not None and bool(log.checkpoint) and writes
    recorder = Recorder(
        output_dir,
        enabled=bool(log.tensorboard) and output_dir is not None and writes,
        purge_step=None if resumed_at is None else resumed_at + 1,
        flush_secs=int(log.flush_secs),
    )
    bar = _progress_bar(cfg, f"{experiment.name}/{cfg.optimizer.name}", iterations, tuner.iteration)
    try:
        recorder.restore_totals(tuner)

        def after_iteration(t: Tuner, iteration: int) -> None:
            if true_rmse is not None:
                true_rmse(t, iteration)
            recorder.log_iteration(t, iteration)
            if save:
                recorder.flush()
                with _writing(checkpoint, f"the run stopped at iteration {iteration}; results.json was not written"):
                    save_checkpoint(checkpoint, t, cfg, extras)
            if iteration > 0:
                bar.update(1)
            bar.set_postfix(rmse=f"{float(t.history[-1].rmse.double().mean()):.4g}", refresh=False)
            if not _shows_bar(cfg):
                logger.info(_iteration_line(t, iteration, iterations, unit, time.perf_counter() - started))
            if callback is not None:
                callback(t, iteration)

        stall = cfg.stall_iterations
        result = tuner.run(
            iterations,
            rtol=float(cfg.rtol),
            callback=after_iteration,
            stop_on_rise=bool(cfg.stop_on_rise),
            max_backtracks=int(cfg.max_backtracks),
            stall_iterations=iterations + 1 if stall is None else int(stall),
        )
        if save:
            with _writing(checkpoint, "the run finished; results.json was not written"):
                save_checkpoint(checkpoint, tuner, cfg, extras)
        deployability = deployability_summary(cfg, experiment, initial_gains, result.final_gains)
        recorder.log_margins(deployability.get("margins"), result.iterations)
    finally:
        bar.close()
        recorder.close()
    summary = results_summary(cfg, experiment, result)
    summary.update(deployability)
    summary["processes"] = distributed.world_size()
    if true_rmse is not None:
        summary.update(true_rmse.summary())
        summary.update(_estimation_summary(experiment, tuner))
    if output_dir is not None and writes:
        results = output_dir / "results.json"
        with _writing(results, "results.json was not written (it is written whole or not at all)"):
            write_results(summary, results)
        if log.figures:
            with _writing(output_dir / "loss.png, tracking.png", f"{results} is complete"):
                write_figures(cfg, experiment, result, initial_gains, output_dir)
    return summary


def _estimation_summary(experiment: Experiment, tuner: Tuner) -> dict[str, Any]:
    """``estimation_rmse_final``: the estimator's RMSE against the truth at the last iterate, per error
    coordinate of its filter's manifold (the mean over trials), when the loop has a filter."""
    manifold = getattr(getattr(experiment.simulate, "filter", None), "manifold", None)
    trajectory = tuner.evaluate().trajectory  # memoised: the last iterate's experiment, no new rollout
    if manifold is None or trajectory.true_states is None:
        return {}
    from .estimation import estimation_rmse

    return {"estimation_rmse_final": estimation_rmse(trajectory, manifold).double().mean(0).tolist()}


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
        from .estimation import TrueRMSERecorder

        true_rmse = TrueRMSERecorder(experiment.loss)
        extras["true_rmse"] = true_rmse
    return extras, true_rmse
