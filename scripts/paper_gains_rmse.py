#!/usr/bin/env python
"""The RMSE of the paper's appendix gains on our plant, and how much each differing gain matters.

For each quadrotor trajectory and each method of appendix A.1/A.2, one noise-free rollout at the
paper's mean gains, and, for every gain where our tuned value (``results/paper/<case>/<method>.json``)
differs from the paper's by more than ``--threshold``, one rollout at our gains with that one gain
set to the paper's value. Written to ``results/paper_ablations/paper_gains_rmse.json``; the docs'
explanation of the gain differences quotes it.

    python scripts/paper_gains_rmse.py
    python scripts/paper_gains_rmse.py --cases quad_circle --methods gn_paper   # one row, the others kept
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threshold", type=float, default=0.10)
    parser.add_argument("--cases", nargs="+", default=["quad_circle", "quad_figure8"])
    parser.add_argument("--methods", nargs="+", default=None, help="appendix columns (default: all five)")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "paper_ablations" / "paper_gains_rmse.json")
    args = parser.parse_args(argv)
    import render_paper_tables as renderer  # beside this script: Python puts its own folder first on the import path
    import torch

    import difftune_torch
    from difftune_torch.builder import build_experiment
    from difftune_torch.rollout import rollout

    paper = renderer._paper_gains()
    results = renderer.load_results()
    # a partial run (--cases, --methods) updates the rows it computes and keeps the others
    out: dict = json.loads(args.out.read_text()) if args.out.exists() else {"cases": {}}
    out.setdefault("commands", []).append("python scripts/paper_gains_rmse.py " + " ".join(sys.argv[1:]))
    out.pop("command", None)
    for case in args.cases:
        exp = build_experiment(difftune_torch.compose(f"experiment={case}", "optimizer=gd"))
        controller = exp.controller
        dtype = controller.gains_vector().dtype

        def rmse(gains: list[float], exp=exp, controller=controller, dtype=dtype) -> float:
            controller.set_gains_vector(torch.tensor(gains, dtype=dtype))
            run = rollout(exp.plant, controller, exp.reference, exp.x0, exp.times)
            return float(exp.loss(run).double().div(len(exp.times)).sqrt()[0])

        names = [f"{renderer.GAIN_SYMBOLS[n]},{a}" for n, a in renderer.QUAD_GAIN_ROWS]
        rows = out["cases"].setdefault(case, {})
        for method, theirs in paper[case].items():
            if args.methods is not None and method not in args.methods:
                continue
            row = {"paper_gains_rmse": rmse(theirs)}
            r = results[case].get(method)
            if r is not None:
                ours = renderer._flat_gains(r["gains"])
                row["ours_rmse"] = rmse(ours)
                swaps = {}
                for i, (a, b) in enumerate(zip(ours, theirs)):
                    if abs(a - b) > args.threshold * abs(b):
                        swapped = list(ours)
                        swapped[i] = b
                        swaps[names[i]] = {"ours": a, "paper": b, "rmse_with_paper_value": rmse(swapped)}
                row["one_gain_at_the_paper_value"] = swaps
            rows[method] = row
            print(case, method, json.dumps(row)[:300], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
