"""The Hydra entry point: ``python -m difftune_torch`` and the ``difftune`` console script."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from . import distributed
from .builder import config_dir
from .config import register_configs
from .runner import run_experiment

_CONFIG_DIR = config_dir()

register_configs()


@hydra.main(version_base="1.3", config_path=_CONFIG_DIR, config_name="config")
def run_job(cfg: DictConfig) -> None:
    output_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        if distributed.initialise(cfg.device):  # under torchrun: process 0's run directory is the run's
            output_dir = Path(distributed.shared_run_dir(output_dir))
        summary = run_experiment(cfg, output_dir)
    except (ValueError, OSError) as error:  # a config error naming the key; an output that could not be written
        print(f"difftune: {error}", file=sys.stderr)
        raise SystemExit(2) from error
    except KeyboardInterrupt:
        if cfg.logging.checkpoint and (output_dir / "checkpoint.pt").exists():
            print(f"difftune: interrupted; continue with: resume=true hydra.run.dir={output_dir}", file=sys.stderr)
        raise SystemExit(130) from None
    if not distributed.is_main_process():
        return
    unit = f" {summary['rmse_unit']}" if summary.get("rmse_unit") else ""
    print(
        f"{summary['experiment']} / {summary['optimizer']}: {summary['iterations']} iterations, "
        f"status {summary['status']}, RMSE {summary['initial_rmse']:.4g} -> {summary['final_rmse']:.4g}{unit} "
        f"in {summary['wall_time_s']:.1f} s\n"
        f"{_gains_line(summary)}\n"
        f"results: {output_dir / 'results.json'}"
    )


def _gains_line(summary: dict) -> str:
    """The tuned gains; with several trials their mean and std (results.json has every trial's)."""
    if "gains_mean" not in summary:
        return f"gains: {summary['gains']}"
    return f"gains (mean over {summary['trials']} trials): {summary['gains_mean']}, std: {summary['gains_std']}"


def main() -> None:
    """``python -m difftune_torch`` and ``difftune``: :func:`run_job`; under ``torchrun`` the processes other
    than 0 get a scratch Hydra directory (process 0's is the run's)."""
    sys.argv += distributed.hydra_overrides()
    run_job()


if __name__ == "__main__":
    main()
