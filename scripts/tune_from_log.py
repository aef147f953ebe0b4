"""Tune a controller's gains from logged experiments: one step per recorded experiment.

    python scripts/tune_from_log.py LOG.{csv,npz} --experiment quad_circle --method gd --out gains.json

The model (whose Jacobians the sensitivities use), the controller and the loss
come from an experiment preset in configs/experiment/ (Hydra overrides after
``--``, e.g. ``-- experiment.controller.lower=0.5``). The log's format is in
docs/noise_and_logged_data.md. A malformed log is rejected with the column and
the row, before anything is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from difftune_torch.config import register_configs
from difftune_torch.experiment import build_experiment, default_threads
from difftune_torch.logged_data import METHODS, RecordingError, read_recordings, tune_from_recordings, write_gains

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", type=Path, help="recorded experiments (.csv or .npz)")
    parser.add_argument("--experiment", default="quad_circle", help="preset giving model, controller and loss")
    parser.add_argument("--method", choices=METHODS, default="gd")
    parser.add_argument("--lr", type=float, default=None, help="gd/gdm step size (default: the preset's gd_lr)")
    parser.add_argument("--momentum", type=float, default=None, help="gdm momentum (default: the preset's)")
    parser.add_argument("--damping", type=float, default=None, help="lm damping (default: the preset's)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the new gains (JSON)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides for the preset")
    args = parser.parse_intermixed_args(argv)

    register_configs()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={args.experiment}", "trials=1", *args.overrides])
    torch.set_num_threads(default_threads(1) if cfg.threads is None else int(cfg.threads))
    experiment = build_experiment(cfg)
    hparams = cfg.experiment.hparams
    lr = args.lr if args.lr is not None else float(hparams.get("gd_lr", 1e-3))
    momentum = args.momentum if args.momentum is not None else float(hparams.get("gdm_momentum", 0.0))
    damping = args.damping if args.damping is not None else float(hparams.get("lm_damping", 1.0))
    controller = experiment.controller
    try:
        recordings = read_recordings(args.log, experiment.model.state_dim, experiment.model.control_dim,
                                     controller.gain_names())
        result = tune_from_recordings(recordings, experiment.model, controller, experiment.loss, args.method,
                                      lr=lr, momentum=momentum, damping=damping, path_name=args.log.name)
    except RecordingError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    write_gains(args.out, result, controller, extra={
        "source": str(args.log), "experiment": args.experiment, "method": args.method,
        "lr": lr, "momentum": momentum, "damping": damping,
    })
    for step in result.steps:
        print(f"experiment {step['experiment']}: loss {step['loss']:.6g}, RMSE {step['rmse']:.6g}, "
              f"|g| {step['grad_norm']:.3g}")
    print(f"new gains written to {args.out}: {controller.gains_dict()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
