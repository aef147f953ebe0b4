#!/usr/bin/env python
"""The stability margins of every method's tuned gains on the paper's three cases.

For each case (``dubins_circle``, ``quad_circle``, ``quad_figure8``) the initial gains and the
tuned gains of each method in ``results/paper/<case>/<method>.json`` are measured on the case's
noise-free RK4 plant with :func:`difftune_torch.margins.stability_margins`: the delay margin in
samples, the gain margin (the smallest and largest uniform gain scale), the largest closed-loop
spectral radius of the plant's own step, and the undelayed RMSE; the threshold of "holds" uses
the initial gains' RMSE. Written to ``results/deployable/margins.json``; the how-to
``docs/how-to/deployable-gains.md`` quotes it.

    python scripts/deployable_margins.py
    python scripts/deployable_margins.py --cases quad_circle quad_figure8 --max-delay 5 --compile
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CASES = ("dubins_circle", "quad_circle", "quad_figure8")


def _flat(controller, gains: dict):
    import torch

    values = [torch.as_tensor(gains[name], dtype=torch.float64).reshape(-1) for name in controller._gain_specs]
    return torch.cat(values)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES))
    parser.add_argument("--methods", nargs="+", default=None, help="result files to measure (default: all)")
    parser.add_argument("--max-delay", type=int, default=10)
    parser.add_argument("--compile", action="store_true", help="compile the margins' loop (long horizons)")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "deployable" / "margins.json")
    args = parser.parse_args(argv)
    import torch

    import difftune_torch
    from difftune_torch.builder import build_experiment
    from difftune_torch.margins import stability_margins

    out: dict = json.loads(args.out.read_text()) if args.out.exists() else {"cases": {}}
    out.pop("command", None)
    command = "python scripts/deployable_margins.py " + " ".join(sys.argv[1:] if argv is None else argv)
    out["commands"] = [c for c in out.get("commands", []) if c != command] + [command]
    torch.set_num_threads(1)
    for case in args.cases:
        # the plant's own RK4 step as the model: its spectral radius is the loop's
        exp = build_experiment(difftune_torch.compose(f"experiment={case}", "experiment.model_step=plant"))
        common = (exp.plant, exp.controller, exp.reference, exp.x0, exp.times, exp.loss)
        rows = out["cases"].setdefault(case, {})
        started = time.perf_counter()
        initial = stability_margins(*common, model=exp.model, max_delay=args.max_delay, compile=args.compile)
        rows["initial"] = {"gains": exp.controller.gains_dict(), **initial.as_dict()}
        print(case, "initial", json.dumps(initial.as_dict()), f"{time.perf_counter() - started:.0f} s", flush=True)
        for path in sorted((REPO / "results" / "paper" / case).glob("*.json")):
            method = path.stem
            if args.methods is not None and method not in args.methods:
                continue
            result = json.loads(path.read_text())
            gains = _flat(exp.controller, result["gains"])
            started = time.perf_counter()
            margins = stability_margins(
                *common,
                gains=gains,
                model=exp.model,
                initial_rmse=initial.rmse,
                max_delay=args.max_delay,
                compile=args.compile,
            )
            rows[method] = {"gains": result["gains"], **margins.as_dict()}
            print(case, method, json.dumps(margins.as_dict()), f"{time.perf_counter() - started:.0f} s", flush=True)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(out, indent=1) + "\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
