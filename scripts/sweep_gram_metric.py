#!/usr/bin/env python
"""Sweep the Gram metric of the paper presets: which states enter G, with which weights.

The paper's eq. 13 sums ``(∂x_k/∂θ)ᵀ(∂x_k/∂θ)`` over the whole state ``x_k``, while its
loss is the position error only. The Gram matrix ``G`` of the quadratic model (used by
LS for α*, by GN/LM/BFGS for the step) can therefore be built from other states than the
loss: ``experiment.loss.gram_state_weights`` (one weight per state, null = the loss's own
weights, the exact Gauss-Newton matrix). ``g`` and ``L`` stay the position loss.

Each (case, method, setting) runs through the runner (:func:`run_experiment`, the path of
``python -m difftune_torch``) with ``resume=true`` in ``<runs>/<case>/<method>/<setting>``,
so a larger ``--iterations`` extends a finished run. One JSON per run goes to
``--out`` (default ``results/gram_sweep``): the setting's weights, RMSE and loss
histories, final gains, status and message, the step decisions and the wall time.

Quadrotor state order (18): p (0-2), v (3-5), Ω (6-8), R row-major (9-17). With the
attitude sensitivity tangent to SO(3) (``δR = R [δφ]×``, as for the discrete model's
``R exp(dt Ω^)``), ``‖δR‖_F² = 2 ‖δφ‖²``: weight ``w`` on the nine entries of R is weight
``2w`` on the attitude as a 3-vector error, so the settings below cover that form too.

Examples::

    python scripts/sweep_gram_metric.py --case quad_circle --methods gn_paper ls_paper --iterations 20
    python scripts/sweep_gram_metric.py --case quad_circle --methods gn_paper --settings all --iterations 100
    python scripts/sweep_gram_metric.py --summary      # the table of every JSON in --out
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

#: The Gram-metric settings of the quadrotor (18 states): name -> weights, or None for the loss's own.
QUAD_SETTINGS: dict[str, list[float] | None] = {
    "pos": None,
    "pos_vel": [1.0] * 6 + [0.0] * 12,
    "pos_vel_omega": [1.0] * 9 + [0.0] * 9,
    "pos_vel_R": [1.0] * 6 + [0.0] * 3 + [1.0] * 9,
    "all": [1.0] * 18,
    "pos_vel_0.1omega": [1.0] * 6 + [0.1] * 3 + [0.0] * 9,
    "all_0.1attitude": [1.0] * 6 + [0.1] * 12,
    "pos_0.1vel": [1.0] * 3 + [0.1] * 3 + [0.0] * 12,
    "pos_0.3vel": [1.0] * 3 + [0.3] * 3 + [0.0] * 12,
    "pos_vel_0.1R": [1.0] * 6 + [0.0] * 3 + [0.1] * 9,
}
#: The Dubins car (5 states: x, y, ψ, v, ω).
DUBINS_SETTINGS: dict[str, list[float] | None] = {
    "pos": None,
    "all": [1.0] * 5,
}


def settings_for(case: str) -> dict[str, list[float] | None]:
    return DUBINS_SETTINGS if case.startswith("dubins") else QUAD_SETTINGS


def compose_run(case: str, method: str, weights: list[float] | None, overrides: list[str]):
    """The run's config, composed from the packaged configs as ``python -m difftune_torch`` does."""
    items = [f"experiment={case}", f"optimizer={method}", *overrides]
    # always explicit: a paper preset would otherwise take the experiment's chosen metric
    value = "null" if weights is None else "[" + ",".join(repr(float(w)) for w in weights) + "]"
    items.append(f"experiment.loss.gram_state_weights={value}")
    import difftune_torch

    if hasattr(difftune_torch, "compose"):
        return difftune_torch.compose(*items)
    from hydra import compose, initialize_config_dir

    from difftune_torch.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("config", overrides=items)


def run_one(case: str, method: str, setting: str, iterations: int, runs: Path, out: Path, extra: list[str]) -> dict:
    from difftune_torch.runner import run_experiment

    weights = settings_for(case)[setting]
    overrides = [
        f"iterations={iterations}",
        "resume=true",
        "logging.tensorboard=false",
        "logging.figures=false",
        "logging.progress=false",
        *extra,
    ]
    cfg = compose_run(case, method, weights, overrides)
    run_dir = runs / case / method / setting
    decisions: list = []

    def record_steps(tuner, iteration):
        if iteration > 0 and tuner.step_info:
            info = tuner.step_info[-1]
            decisions.append(
                {
                    k: info.get(k)
                    for k in ("iteration", "decision", "status", "stop_test", "message")
                    if info.get(k) is not None
                }
            )

    started = time.perf_counter()
    summary = run_experiment(cfg, run_dir, callback=record_steps)
    payload = {
        "case": case,
        "method": method,
        "setting": setting,
        "gram_state_weights": weights,
        "overrides": overrides,
        "command": "python scripts/sweep_gram_metric.py " + " ".join(sys.argv[1:]),
        "model_step": cfg.experiment.model_step,
        "projection": cfg.optimizer.get("projection"),
        "this_call_seconds": time.perf_counter() - started,
        "steps_this_call": decisions,
        **summary,
    }
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{case}__{method}__{setting}.json"
    path.write_text(json.dumps(payload, indent=1, default=str))
    return payload


def summary_table(out: Path) -> str:
    rows = [
        "| case | method | G from | iterations | status | RMSE at 20 | final RMSE | k_x | k_R | k_Ω |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(out.glob("*.json")):
        r = json.loads(path.read_text())
        hist = r["rmse_history"]
        g = r["gains"]

        def fmt(key, g=g):
            value = g.get(key)
            return "(" + ", ".join(f"{v:.3g}" for v in value) + ")" if isinstance(value, list) else f"{value:.3g}"

        keys = list(g)
        cells = [
            r["case"],
            r["method"],
            r["setting"],
            str(r["iterations"]),
            r["status"],
            f"{hist[min(20, len(hist) - 1)]:.4f}",
            f"{r['final_rmse']:.4f}",
        ]
        cells += [fmt(keys[0]), fmt(keys[2]) if len(keys) > 2 else "", fmt(keys[3]) if len(keys) > 3 else ""]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", default="quad_circle")
    parser.add_argument("--methods", nargs="+", default=["gn_paper", "ls_paper"])
    parser.add_argument("--settings", nargs="+", default=None, help="names of the settings (default: all)")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--out", type=Path, default=REPO / "results" / "gram_sweep")
    parser.add_argument(
        "--runs",
        type=Path,
        default=REPO / "outputs" / "gram_sweep",
        help="run directories (checkpoints; resumed by a later call)",
    )
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--summary", action="store_true", help="print the table of the JSONs in --out and stop")
    args = parser.parse_args(argv)
    if args.summary:
        print(summary_table(args.out))
        return 0
    table = settings_for(args.case)
    names = args.settings or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"unknown setting(s) {unknown}; choose from {list(table)}", file=sys.stderr)
        return 2
    for setting in names:
        for method in args.methods:
            t0 = time.perf_counter()
            try:
                r = run_one(args.case, method, setting, args.iterations, args.runs, args.out, args.override)
            except ValueError as error:
                print(f"{args.case} {method} {setting}: failed: {error}", flush=True)
                continue
            print(
                f"{args.case} {method} {setting}: {r['iterations']} it., {r['status']}, RMSE "
                f"{r['initial_rmse']:.4f} -> {r['final_rmse']:.4f} ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
