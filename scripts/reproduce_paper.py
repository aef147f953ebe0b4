#!/usr/bin/env python
"""Reproduce every number of the DiffTune+ paper: one results JSON per case × method, then the tables.

Each case × method is composed with :func:`difftune_torch.compose` (the packaged configs,
as ``python -m difftune_torch`` composes them) and run by the runner
(:func:`difftune_torch.runner.run_experiment`, which builds the problem with
``build_tuner``) in its own run directory ``<runs>/<case>/<method>/`` with
``resume=true``: re-running after an interruption continues where it stopped and a
finished run is only read back. The run's summary, the settings that matter for the paper
(model step, projection, Gram metric, stop rule), every step's record (decision, stop
reason) and the command go to ``<results>/<case>/<method>.json``. Afterwards the summary
and the other generated tables of ``docs/explanation/paper-reproduction.md``
are rendered from those files (``scripts/render_paper_tables.py``).

Methods: the paper presets ``gd``, ``gdm`` (with the paper's discrete model step),
``ls_paper``, ``lm_paper``, ``gn_paper``, ``bfgs_paper``, and the safeguarded ``alm``
and ``dbfgs``; any other preset name works too (``--methods ls``).

Examples::

    python scripts/reproduce_paper.py                                   # all 3 cases x 8 methods
    python scripts/reproduce_paper.py --cases dubins_circle             # the Dubins car (minutes)
    python scripts/reproduce_paper.py --cases quad_circle --methods gn_paper ls_paper
    python scripts/reproduce_paper.py --render                          # only re-render the tables
    python scripts/reproduce_paper.py --cases dubins_circle --methods ls_paper --override stop_on_rise=false \
        --results results/paper_ablations/no_stop_on_rise --no-render  # an ablation, beside the tables' data
    python scripts/reproduce_paper.py --noisy --trials 100 --iterations 20 --methods ls_paper gn_paper
        # the noisy Monte Carlo through the runner (<case>_noisy presets), into <results>_noisy/,
        # then the appendix-format tables of docs/explanation/monte-carlo.md (scripts/monte_carlo_tables.py)

The quadrotor runs use ``compile=true`` (the closed loop, the Jacobians and the
recursion compiled once per run); ``--no-compile`` runs them eagerly.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

CASES = ("dubins_circle", "quad_circle", "quad_figure8")
#: preset -> extra overrides that make it the paper's setup
METHODS: dict[str, list[str]] = {
    "gd": ["experiment.model_step=system"],
    "gdm": ["experiment.model_step=system"],
    "ls_paper": [],
    "lm_paper": [],
    "gn_paper": [],
    "bfgs_paper": [],
    "alm": [],
    "dbfgs": [],
}
RESULTS = REPO / "results" / "paper"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), help=f"presets (default: {' '.join(METHODS)})")
    parser.add_argument("--iterations", type=int, default=None, help="iteration budget (default: the experiment's)")
    parser.add_argument("--results", type=Path, default=RESULTS, help=f"results folder (default {RESULTS})")
    parser.add_argument(
        "--runs",
        type=Path,
        default=REPO / "outputs" / "paper_runs",
        help="run directories with the checkpoints (default outputs/paper_runs)",
    )
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra Hydra override for every run (repeatable)",
    )
    parser.add_argument("--no-compile", action="store_true", help="run the quadrotor eagerly")
    parser.add_argument("--noisy", action="store_true", help="the <case>_noisy presets with --trials trials")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--render", action="store_true", help="only render the tables from the results files")
    parser.add_argument(
        "--no-render",
        action="store_true",
        help="write the results files only (an ablation into another --results folder, say)",
    )
    return parser.parse_args(argv)


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def _scalar(value):
    """A JSON-able copy of a step-record entry (0-d tensors as floats, batched ones as lists)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_scalar(v) for v in value]
    return value if value is None or isinstance(value, (str, int, float, bool)) else str(value)


def noisy_folder(results: Path) -> Path:
    """Where ``--noisy`` runs go: ``<results>_noisy`` beside the noise-free ``<results>``."""
    return results.parent / f"{results.name}_noisy"


def run_case(case: str, method: str, args: argparse.Namespace) -> dict:
    """Compose, run (or resume) and record one case × method; returns the results payload."""
    import difftune_torch
    from difftune_torch.runner import run_experiment

    preset = f"{case}_noisy" if args.noisy else case
    overrides = [
        f"experiment={preset}",
        f"optimizer={method}",
        *METHODS.get(method, []),
        "seed=0",
        "resume=true",
        "logging.tensorboard=false",
        "logging.progress=false",
    ]
    if case.startswith("quad") and not args.no_compile:
        overrides.append("compile=true")
    if args.iterations is not None:
        overrides.append(f"iterations={args.iterations}")
    if args.noisy:
        overrides.append(f"trials={args.trials}")
    overrides += args.override
    cfg = difftune_torch.compose(*overrides)
    run_dir = args.runs / preset / method
    records: dict[int, dict] = {}

    def keep_records(tuner, iteration):  # the step records of every iteration, resumed ones included
        for record in tuner.step_info:
            it = record.get("iteration")
            if it is not None:
                records[int(it)] = {k: _scalar(v) for k, v in record.items()}

    started = time.perf_counter()
    summary = run_experiment(cfg, run_dir, callback=keep_records)
    loss = cfg.experiment.loss
    payload = {
        "case": case,
        "preset": preset,
        "method": method,
        "command": "python scripts/reproduce_paper.py " + " ".join(sys.argv[1:]),
        "overrides": overrides,
        "setup": {
            "model_step": cfg.experiment.model_step,
            "plant": f"{cfg.experiment.plant.kind}/{cfg.experiment.plant.method}",
            "projection": cfg.optimizer.get("projection"),
            "gram_state_weights": None if loss.gram_state_weights is None else list(loss.gram_state_weights),
            "stop_on_rise": bool(cfg.stop_on_rise),
            "stall_iterations": cfg.stall_iterations,
            "max_backtracks": int(cfg.max_backtracks),
            "rtol": float(cfg.rtol),
            "iteration_budget": int(cfg.iterations),
            "compile": bool(cfg.compile),
            "dtype": cfg.dtype,
        },
        "generated": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _commit(),
        "this_call_seconds": time.perf_counter() - started,
        **summary,
        "step_records": [records[k] for k in sorted(records)],
    }
    folder = (noisy_folder(args.results) if args.noisy else args.results) / case
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{method}.json"
    if not records and (run_dir / "checkpoint.pt").exists():  # a finished run read back: its steps are kept there
        import torch

        state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)["tuner"]
        payload["step_records"] = [{k: _scalar(v) for k, v in record.items()} for record in state["step_info"]]
    path.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    return payload


def main(argv=None) -> int:
    args = parse_args(argv)
    args.results = args.results.resolve()
    args.runs = args.runs.resolve()
    if not args.render:
        for case in args.cases:
            for method in args.methods:
                t0 = time.perf_counter()
                print(f"[{datetime.now():%H:%M:%S}] {case} / {method}", flush=True)
                try:
                    r = run_case(case, method, args)
                except ValueError as error:  # a config error or a loop unstable at the start: report, go on
                    print(f"  failed: {error}", flush=True)
                    continue
                true = f", true RMSE {r['final_true_rmse']:.4g} m" if "final_true_rmse" in r else ""
                print(
                    f"  {r['iterations']} iterations, {r['status']}: RMSE {r['initial_rmse']:.4g} -> "
                    f"{r['final_rmse']:.4g} m{true} ({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    if args.no_render:
        return 0
    if args.noisy:
        import monte_carlo_tables  # beside this script

        runs = monte_carlo_tables.load(noisy_folder(args.results), args.results)
        for path in monte_carlo_tables.render_all(runs, write=True):
            print(f"rendered {path}")
        print(f"drew {monte_carlo_tables.figure(runs)}")
        return 0
    import render_paper_tables  # beside this script: Python puts its own folder first on the import path

    for path in render_paper_tables.render_all(args.results, write=True):
        print(f"rendered {path}")
    print(f"drew {render_paper_tables.loss_figure(args.results)}")
    return 0


def _print_iteration_lines() -> None:
    """The runner's one log line per iteration, with the time, on stdout (a command-line run only)."""
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%H:%M:%S"))
    logging.getLogger("difftune_torch").addHandler(handler)
    logging.getLogger("difftune_torch").setLevel(logging.INFO)


if __name__ == "__main__":
    _print_iteration_lines()
    raise SystemExit(main())
