"""Tune a controller's gains from logged experiments: one optimizer step per recorded experiment.

    python scripts/tune_from_log.py LOG.{csv,npz} --experiment quad_circle --optimizer gd --out gains.json

The model (whose Jacobians the sensitivities use), the controller and the loss
come from an experiment preset in configs/experiment/, the optimizer from
configs/optimizer/ (one that needs no trial simulation: gd, gdm, gn, lm,
ls_paper, bfgs and the other *_paper presets); Hydra overrides go after ``--``, e.g.
``-- experiment.controller.lower=0.5 optimizer.damping=5``. The log's format is
in docs/tutorials/tuning-from-logs.md.

Nothing is written unless every step is finite: a malformed log is rejected
with the column and the row, a non-finite option, step or gain stops the
script; every error is one line on stderr and exit status 2. ``--out`` is
checked before anything is computed; the gains file is created with the
permissions of any other output (0644 under the usual umask 022).
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from difftune_torch import compose
from difftune_torch.builder import build_experiment, build_optimizer
from difftune_torch.config import validate
from difftune_torch.job import default_threads
from difftune_torch.logged_data import (
    check_log_optimizer,
    check_output_path,
    read_recordings,
    tune_from_recordings,
    write_gains,
)

#: command-line option -> the optimizer key it sets
OPTIONS = {"lr": "lr", "momentum": "momentum", "damping": "damping"}


class UsageError(ValueError):
    """A bad command-line value."""


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _configure(args: argparse.Namespace) -> DictConfig:
    """The preset, the optimizer and the overrides, composed and validated (errors name the key)."""
    cfg = compose(f"experiment={args.experiment}", f"optimizer={args.optimizer}", "trials=1", *args.overrides)
    for option, key in OPTIONS.items():
        value = getattr(args, option)
        if value is None:
            continue
        if key not in cfg.optimizer:
            raise UsageError(f"--{option}: optimizer {args.optimizer!r} has no option '{key}'")
        OmegaConf.update(cfg, f"optimizer.{key}", value)
    validate(cfg)
    return cfg


def _run(args: argparse.Namespace) -> int:
    for option in OPTIONS:
        value = getattr(args, option)
        if value is not None and not math.isfinite(value):
            raise UsageError(f"--{option}: {value} is not a finite number")
    check_output_path(args.out)  # before any computing
    cfg = _configure(args)
    torch.set_num_threads(default_threads(1) if cfg.threads is None else int(cfg.threads))
    experiment = build_experiment(cfg)
    controller = experiment.controller
    optimizer = build_optimizer(cfg, controller)
    check_log_optimizer(optimizer, controller)
    recordings = read_recordings(
        args.log, experiment.model.state_dim, experiment.model.control_dim, controller.gain_names()
    )
    result = tune_from_recordings(
        recordings, experiment.model, controller, experiment.loss, optimizer, path_name=args.log.name
    )
    options = {k: v for k, v in OmegaConf.to_container(cfg.optimizer, resolve=True).items() if k != "_target_"}
    write_gains(
        args.out,
        result,
        controller,
        extra={
            "source": str(args.log),
            "experiment": args.experiment,
            "optimizer": options,
        },
    )
    for step in result.steps:
        print(
            f"experiment {step['experiment']}: loss {step['loss']:.6g}, RMSE {step['rmse']:.6g}, "
            f"|g| {step['grad_norm']:.3g}, |step| {step['step_norm']:.3g}"
        )
    print(f"new gains written to {args.out}: {controller.gains_dict()}")
    return 0


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", type=Path, help="recorded experiments (.csv or .npz)")
    parser.add_argument("--experiment", default="quad_circle", help="preset giving model, controller and loss")
    parser.add_argument(
        "--optimizer",
        "--method",
        dest="optimizer",
        default="gd",
        help="optimizer config from configs/optimizer/ (gd, gdm, gn, lm, bfgs, *_paper)",
    )
    parser.add_argument("--lr", type=_number, default=None, help="sets optimizer.lr (gd/gdm; default: the preset's)")
    parser.add_argument("--momentum", type=_number, default=None, help="sets optimizer.momentum (gdm)")
    parser.add_argument("--damping", type=_number, default=None, help="sets optimizer.damping (lm)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the new gains (JSON)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides for the preset and the optimizer")
    args = parser.parse_intermixed_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            return _run(args)
        except (ValueError, OSError) as error:  # RecordingError, LogTuningError, config errors, an unwritable --out
            print(f"error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
