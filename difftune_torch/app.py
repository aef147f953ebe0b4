"""The Hydra entry point: ``python -m difftune_torch`` and the ``difftune`` console script."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from .builder import config_dir
from .config import register_configs
from .runner import run_experiment

_CONFIG_DIR = config_dir()

register_configs()


@hydra.main(version_base="1.3", config_path=_CONFIG_DIR, config_name="config")
def main(cfg: DictConfig) -> None:
    output_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        summary = run_experiment(cfg, output_dir)
    except (ValueError, OSError) as error:  # a config error naming the key; an output that could not be written
        print(f"difftune: {error}", file=sys.stderr)
        raise SystemExit(2) from error
    except KeyboardInterrupt:
        if cfg.logging.checkpoint and (output_dir / "checkpoint.pt").exists():
            print(f"difftune: interrupted; continue with: resume=true hydra.run.dir={output_dir}", file=sys.stderr)
        raise SystemExit(130) from None
    unit = f" {summary['rmse_unit']}" if summary.get("rmse_unit") else ""
    print(
        f"{summary['experiment']} / {summary['optimizer']}: {summary['iterations']} iterations, "
        f"status {summary['status']}, RMSE {summary['initial_rmse']:.4g} -> {summary['final_rmse']:.4g}{unit} "
        f"in {summary['wall_time_s']:.1f} s\n"
        f"{_gains_line(summary)}\n"
        f"{_margins_line(summary)}"
        f"results: {output_dir / 'results.json'}"
    )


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
