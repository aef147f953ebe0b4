"""The Hydra entry point: ``python -m difftune_torch`` and the ``difftune`` console script."""

from __future__ import annotations

import logging
import os
import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from . import distributed
from .builder import config_dir
from .config import register_configs
from .config_errors import config_error
from .runner import run_experiment

_CONFIG_DIR = config_dir()

register_configs()


def main() -> None:
    """``python -m difftune_torch [KEY=VALUE ...]``: Hydra's app, every config error in one style.

    Hydra reports its own composition errors (an unknown preset or key, a value of the wrong
    type) in several lines and exits 1; here they are raised instead (``HYDRA_FULL_ERROR``)
    and printed as the runner's own: ``difftune: config error at '<key>': ...``, at most three
    lines, exit 2. A run directory that cannot be made is one line too. With
    ``HYDRA_FULL_ERROR=1`` set by the caller, Hydra's full report is kept.
    """
    sys.argv += distributed.hydra_overrides()  # under torchrun: a scratch Hydra directory for processes other than 0
    if "resume=true" in sys.argv[1:] and not any(a.startswith("hydra.output_subdir=") for a in sys.argv):
        # the resumed run's .hydra/ keeps the config it was started with, and an ended run stays as it is
        sys.argv.append("hydra.output_subdir=null")
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        _hydra_app()
        return
    previous = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        _hydra_app()
    except Exception as error:
        report = config_error(error, sys.argv[1:])
        if report is None and isinstance(error, ValueError):  # Hydra's own checks of the overrides
            report = f"config error: {str(error).strip().splitlines()[0] if str(error).strip() else error!r}"
        if report is None and isinstance(error, OSError):
            where = f" {error.filename}" if error.filename else ""
            report = f"cannot make the run directory{where}: {error.strerror or error}; nothing was computed "
            report += "(choose another with hydra.run.dir=<folder>)"
        if report is None:
            raise
        print(f"difftune: {report}", file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        if previous is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = previous


@hydra.main(version_base="1.3", config_path=_CONFIG_DIR, config_name="config")
def _hydra_app(cfg: DictConfig) -> None:
    output_dir = _latest_run(cfg, Path(HydraConfig.get().runtime.output_dir))
    if distributed.initialise(cfg.device):  # under torchrun: process 0's run directory is the run's
        output_dir = Path(distributed.shared_run_dir(output_dir))
    fresh = _only_hydras_files(output_dir) and distributed.is_main_process()
    recorded: list[int] = []
    try:
        summary = run_experiment(cfg, output_dir, callback=lambda tuner, iteration: recorded.append(iteration))
    except BaseException as error:
        if fresh and not recorded:  # nothing was computed: leave no run folder behind
            _remove_run_folder(output_dir)
        if isinstance(error, ValueError | OSError):  # a config error naming the key; an output not written
            print(f"difftune: {error}", file=sys.stderr)
            raise SystemExit(2) from error
        if isinstance(error, KeyboardInterrupt):
            if cfg.logging.checkpoint and (output_dir / "checkpoint.pt").exists():
                print(f"difftune: interrupted; continue with: resume=true hydra.run.dir={output_dir}", file=sys.stderr)
            raise SystemExit(130) from None
        raise
    if not distributed.is_main_process():
        return
    unit = f" {summary['rmse_unit']}" if summary.get("rmse_unit") else ""
    count = summary["iterations"]
    status = summary["status"] + (f" ({summary['stop_test']})" if summary.get("stop_test") else "")
    print(
        f"{summary['experiment']} / {summary['optimizer']}: {count} iteration{'' if count == 1 else 's'}, "
        f"status {status}, RMSE {summary['initial_rmse']:.4g} -> {summary['final_rmse']:.4g}{unit} "
        f"in {summary['wall_time_s']:.1f} s\n"
        f"{_gains_line(summary)}\n"
        f"{_margins_line(summary)}"
        f"results: {output_dir / 'results.json'}"
    )


def _latest_run(cfg: DictConfig, output_dir: Path) -> Path:
    """With ``resume=true`` and no ``hydra.run.dir``: the latest earlier run of the same experiment and
    optimizer (the newest sibling of Hydra's new folder with a checkpoint), which the new folder gives
    way to; else ``output_dir``."""
    hydra_cfg = HydraConfig.get()
    given = any(o.startswith("hydra.run.dir=") for o in hydra_cfg.overrides.hydra)
    if not cfg.resume or given or str(hydra_cfg.mode) != "RunMode.RUN" or not _only_hydras_files(output_dir):
        return output_dir
    earlier = sorted(p for p in output_dir.parent.iterdir() if p != output_dir and (p / "checkpoint.pt").is_file())
    if not earlier:
        logging.getLogger(__name__).info(
            "resume=true: no earlier run in %s to continue; starting a new one", output_dir.parent
        )
        return output_dir
    latest = earlier[-1]
    log_files = _close_file_logs(output_dir)
    _remove_run_folder(output_dir)
    formatter = logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s")
    for name in log_files:  # the job's log goes on in the resumed run's folder
        handler = logging.FileHandler(latest / name, mode="a")
        handler.setFormatter(formatter)
        logging.getLogger().addHandler(handler)
    logging.getLogger(__name__).info(
        "resume=true without hydra.run.dir: continuing the latest run of %s / %s, %s",
        cfg.experiment.name,
        cfg.optimizer.name,
        latest,
    )
    return latest


def _close_file_logs(folder: Path) -> list[str]:
    """Close and detach the root logger's file handlers writing into ``folder``; their file names."""
    names = []
    for handler in list(logging.getLogger().handlers):
        filename = getattr(handler, "baseFilename", None)
        if filename is not None and Path(filename).resolve().is_relative_to(folder.resolve()):
            names.append(Path(filename).name)
            handler.close()
            logging.getLogger().removeHandler(handler)
    return names


def _only_hydras_files(output_dir: Path) -> bool:
    """The run folder holds only what Hydra wrote for this job (``.hydra/``, the job's log): a new run."""
    return all(p.name == ".hydra" or p.suffix == ".log" for p in output_dir.iterdir())


def _remove_run_folder(output_dir: Path) -> None:
    """Remove a new run's folder (its log handlers closed first) and the parents left empty, up to
    the working directory."""
    _close_file_logs(output_dir)
    shutil.rmtree(output_dir, ignore_errors=True)
    cwd, parent = Path.cwd().resolve(), output_dir.resolve().parent
    while parent != cwd and parent.is_relative_to(cwd) and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent


def _margins_line(summary: dict) -> str:
    """``margins (initial -> tuned): delay 10 -> 1 samples, gain scale [0.57, 40.2] -> [0.24, 1], ...``;
    the held-out members' worst RMSE; empty without margins."""
    lines = ""
    margins = summary.get("margins")
    if margins:

        def text(values: dict) -> tuple[str, str, str]:
            gain = values.get("gain_margin") or {}
            scale = f"[{_g(gain.get('lower'))}, {_g(gain.get('upper'))}]"
            return str(values.get("delay_margin_samples")), scale, _g(values.get("spectral_radius_max"))

        (d0, g0, r0), (d1, g1, r1) = text(margins["initial"]), text(margins["final"])
        lines += (
            f"margins (initial -> tuned): delay {d0} -> {d1} samples, gain scale {g0} -> {g1}, "
            f"spectral radius {r0} -> {r1}\n"
        )
    heldout = summary.get("heldout")
    if heldout:
        first, last = heldout["initial"], heldout["final"]
        worst = f"{_g(first['worst_rmse'], 'inf')} -> {_g(last['worst_rmse'], 'inf')}"
        lines += (
            f"held-out ({last['members']} members): worst RMSE {worst}, "
            f"diverged {first['diverged']} -> {last['diverged']}\n"
        )
    return lines


def _g(value, none: str = "n/a") -> str:
    return none if value is None else f"{value:.4g}"


def _gains_line(summary: dict) -> str:
    """The tuned gains; with several trials their mean and std (results.json has every trial's)."""
    if "gains_mean" not in summary:
        return f"gains: {summary['gains']}"
    return f"gains (mean over {summary['trials']} trials): {summary['gains_mean']}, std: {summary['gains_std']}"


if __name__ == "__main__":
    main()
