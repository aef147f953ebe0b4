#!/usr/bin/env python
"""Reproduce the DiffTune+ paper's experiments and write a markdown report.

Runs the paper's three cases (``dubins_circle``, ``quad_circle``, ``quad_figure8``)
with every method through :func:`difftune_torch.experiment.run_experiment` (the
same code path as ``python -m difftune_torch``), one run directory each under
``--out``, then writes ``report.md`` there: the paper's Table 1 beside ours,
appendix-style gain tables, and the loss-reduction figure in the paper's layout
(one panel per case). Every run checkpoints each iteration and is started with
``resume=true``, so re-running the same command after an interruption continues
where it stopped; finished runs are read back, not recomputed.

Examples::

    python scripts/reproduce_paper.py                                  # everything, noise-free
    python scripts/reproduce_paper.py --cases dubins_circle            # the Dubins car only (minutes)
    python scripts/reproduce_paper.py --cases quad_circle --methods ls lm --iterations 20
    python scripts/reproduce_paper.py --noisy --trials 100             # Monte Carlo, *_noisy presets
    nohup python scripts/reproduce_paper.py --out outputs/repro > repro.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO / "configs"

CASES = ("dubins_circle", "quad_circle", "quad_figure8")
METHODS = ("gd", "gdm", "lm", "ls", "ls_paper", "gn", "bfgs", "alm", "dbfgs")
TITLES = {
    "dubins_circle": "Dubins car, circle",
    "quad_circle": "quadrotor, 3D circle",
    "quad_figure8": "quadrotor, 3D figure 8",
}
#: Table 1 of the paper: final RMSE [m].
PAPER_RMSE = {
    "gd": {"dubins_circle": 0.021, "quad_circle": 0.197, "quad_figure8": 0.377},
    "gdm": {"dubins_circle": 0.001, "quad_circle": 0.181, "quad_figure8": 0.346},
    "lm": {"dubins_circle": 0.01, "quad_circle": 0.128, "quad_figure8": 0.260},
    "ls": {"dubins_circle": 8.5e-5, "quad_circle": 0.119, "quad_figure8": 0.291},
    "ls_paper": {"dubins_circle": 8.5e-5, "quad_circle": 0.119, "quad_figure8": 0.291},
}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), help=f"cases (default: {' '.join(CASES)})")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), help=f"methods (default: {' '.join(METHODS)})")
    parser.add_argument("--iterations", type=int, default=None, help="iteration budget (default: each preset's)")
    parser.add_argument("--noisy", action="store_true", help="the noisy Monte Carlo (<case>_noisy presets)")
    parser.add_argument("--trials", type=int, default=100, help="Monte Carlo trials with --noisy (default 100)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default outputs/reproduction/<timestamp>)")
    parser.add_argument("--report", type=Path, default=None, help="report path (default <out>/report.md)")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="extra Hydra override for every run (repeatable), e.g. logging.figures=false")
    return parser.parse_args(argv)


def compose_config(case: str, method: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from difftune_torch.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("config", overrides=[f"experiment={case}", f"optimizer={method}", *overrides])


def run_all(args: argparse.Namespace) -> dict:
    """Every case × method, noise-free; with ``--noisy`` also the ``<case>_noisy`` Monte Carlo."""
    from difftune_torch.experiment import run_experiment

    variants = ["clean", "noisy"] if args.noisy else ["clean"]
    results: dict[str, dict[str, dict[str, dict]]] = {v: {} for v in variants}
    started = time.perf_counter()
    for variant in variants:
        for case in args.cases:
            preset = f"{case}_noisy" if variant == "noisy" else case
            results[variant][case] = {}
            for method in args.methods:
                run_dir = args.out / preset / method
                overrides = [f"seed={args.seed}", "resume=true", *args.override]
                if args.iterations is not None:
                    overrides.append(f"iterations={args.iterations}")
                if variant == "noisy":
                    overrides.append(f"trials={args.trials}")
                cfg = compose_config(preset, method, overrides)
                t0 = time.perf_counter()
                print(f"[{datetime.now():%H:%M:%S}] {preset} / {method} -> {run_dir}", flush=True)
                try:
                    summary = run_experiment(cfg, run_dir)
                except ValueError as error:  # a config or divergence error: report it, go on
                    print(f"  failed: {error}", flush=True)
                    results[variant][case][method] = {"error": str(error)}
                    continue
                summary["run_seconds"] = time.perf_counter() - t0
                results[variant][case][method] = summary
                print(f"  {summary['iterations']} iterations, {summary['status']}, RMSE {summary['initial_rmse']:.4g}"
                      f" -> {summary['final_rmse']:.4g} m ({summary['run_seconds']:.0f} s)", flush=True)
    total = time.perf_counter() - started
    return {"results": results, "total_seconds": total}


def tracking_runs(case: str, results: dict[str, dict], overrides: list[str]):
    """The noise-free closed loop of ``case`` at the initial gains and at each method's tuned gains."""
    import torch

    from difftune_torch.experiment import build_experiment
    from difftune_torch.rollout import rollout

    exp = build_experiment(compose_config(case, "gd", overrides))
    controller = exp.controller
    names = controller.gain_names()
    runs = {}
    first = next((r for r in results.values() if "gains" in r), None)
    if first is None:
        return None, runs, exp
    todo = {"initial": first["initial_gains"], **{m: r["gains"] for m, r in results.items() if "gains" in r}}
    for label, gains in todo.items():
        flat = []
        for value in gains.values():
            flat.extend(value if isinstance(value, list) else [value])
        controller.set_gains_vector(torch.tensor(flat, dtype=controller.gains_vector().dtype))
        run = rollout(exp.plant, controller, exp.reference, exp.x0, exp.times)
        runs[label] = run.states[0].numpy()
    assert len(flat) == len(names)
    reference = run.reference["state"][0].numpy()
    return reference, runs, exp


def _fmt(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, str):
        return value
    value = float(value)
    if value != 0 and (abs(value) < 1e-2 or abs(value) >= 1e4):
        return f"{value:.2e}"
    return f"{value:.3g}" if abs(value) < 1 else f"{value:.4g}"


def _gain_cells(gains: dict) -> list[str]:
    cells = []
    for value in gains.values():
        if isinstance(value, list):
            cells.append("(" + ", ".join(_fmt(v) for v in value) + ")")
        else:
            cells.append(_fmt(value))
    return cells


def write_report(args: argparse.Namespace, run: dict, path: Path) -> None:
    from difftune_torch.figures import loss_reduction_figure

    from difftune_torch.figures import paper_case_figure

    results = run["results"]["clean"]
    noisy_results = run["results"].get("noisy", {})
    cases = [c for c in args.cases if c in results]
    lines = [
        "# DiffTune+ paper reproduction" + (" (with the noisy Monte Carlo)" if args.noisy else ""),
        "",
        f"Generated {datetime.now():%Y-%m-%d %H:%M} by `scripts/reproduce_paper.py "
        + " ".join(sys.argv[1:]) + "`.",
        f"Total wall time: {run['total_seconds']:.0f} s ({run['total_seconds'] / 60:.1f} min).",
        "",
        "## Final RMSE [m] (paper Table 1 beside ours)",
        "",
    ]
    header = "| method | " + " | ".join(
        f"{TITLES.get(c, c)}: paper | ours | best (at iteration) | iterations, status" for c in cases) + " |"
    lines += [header, "|---|" + "---|---|---|---|" * len(cases)]
    for method in args.methods:
        cells = [method.upper()]
        for case in cases:
            res = results[case].get(method, {})
            paper = PAPER_RMSE.get(method, {}).get(case)
            if "error" in res:
                cells += [_fmt(paper), "error", "", res["error"][:60]]
                continue
            ours = res.get("final_rmse")
            ours_txt = _fmt(ours)
            history = res.get("rmse_history") or [None]
            best = min(range(len(history)), key=lambda i: float("inf") if history[i] is None else history[i])
            cells += [_fmt(paper), ours_txt, f"{_fmt(history[best])} ({best})",
                      f"{res.get('iterations', '–')}, {res.get('status', '–')}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Initial RMSE: " + ", ".join(
        f"{TITLES.get(c, c)} {_fmt(next((r['initial_rmse'] for r in results[c].values() if 'initial_rmse' in r), None))} m"
        for c in cases) + ".", ""]

    if noisy_results:
        lines += [f"## Noisy Monte Carlo ({args.trials} trials): final RMSE of the seen states, mean ± std [m]", "",
                  "| method | " + " | ".join(f"{TITLES.get(c, c)}: seen | true" for c in cases) + " |",
                  "|---|" + "---|---|" * len(cases)]
        for method in args.methods:
            cells = [method.upper()]
            for case in cases:
                res = noisy_results.get(case, {}).get(method, {})
                if "final_rmse" not in res:
                    cells += ["error" if "error" in res else "–", ""]
                    continue
                cells += [f"{_fmt(res['final_rmse'])} ± {_fmt(res.get('final_rmse_std'))}",
                          f"{_fmt(res.get('final_true_rmse'))} ± {_fmt(res.get('final_true_rmse_std'))}"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")

    figure = path.parent / "loss_reduction.png"
    curves = {c: {m: r["loss_history"] for m, r in results[c].items() if "loss_history" in r} for c in cases}
    loss_reduction_figure(curves, figure, titles=TITLES)
    lines += ["## Loss reduction", "", f"![loss reduction, all cases]({figure.name})", ""]
    overrides = list(args.override)
    for case in cases:
        reference, runs, exp = tracking_runs(case, results[case], overrides)
        if reference is None:
            continue
        noisy = {m: (r["loss_history_mean"], r["loss_history_std"])
                 for m, r in noisy_results.get(case, {}).items() if "loss_history_std" in r} or None
        state_names = list(exp.model.state_names) or ["x", "y"]
        case_png = path.parent / f"{case}.png"
        paper_case_figure(curves[case], runs, reference, case_png, noisy=noisy, title=TITLES.get(case, case),
                          names=state_names[:2])
        lines += [f"![{case}]({case_png.name})", ""]

    lines += ["## Tuned gains (appendix-style)", ""]
    for case in cases:
        done = {m: r for m, r in results[case].items() if "gains" in r}
        if not done:
            continue
        first = next(iter(done.values()))
        names = list(first["gains"])
        key = "gains"
        lines += [f"### {TITLES.get(case, case)}", "", "| method | " + " | ".join(names) + " | final RMSE [m] | s |",
                  "|---|" + "---|" * (len(names) + 2)]
        lines.append("| initial | " + " | ".join(_gain_cells(first["initial_gains"])) + " | "
                     + _fmt(first["initial_rmse"]) + " | |")
        for method, res in done.items():
            lines.append(f"| {method.upper()} | " + " | ".join(_gain_cells(res[key])) + f" | {_fmt(res['final_rmse'])}"
                         f" | {res.get('wall_time_s', 0):.1f} |")
        lines.append("")
    lines += ["Run directories (results.json, TensorBoard events, loss.png, tracking.png): "
              f"`{args.out}`.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    (path.parent / "reproduction.json").write_text(json.dumps(run, indent=1, default=str))


def main(argv=None) -> int:
    args = parse_args(argv)
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        print(f"unknown case(s) {unknown}; choose from {CASES}", file=sys.stderr)
        return 2
    if args.out is None:
        args.out = REPO / "outputs" / "reproduction" / f"{datetime.now():%Y-%m-%d_%H-%M-%S}"
    args.out = args.out.resolve()
    report = (args.report or args.out / "report.md").resolve()
    run = run_all(args)
    write_report(args, run, report)
    print(f"report: {report} ({run['total_seconds']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
