#!/usr/bin/env python
"""Render the paper-reproduction tables from the results files of ``scripts/reproduce_paper.py``.

Reads ``results/paper/<case>/<method>.json`` and rewrites the generated blocks, each between
``<!-- paper-tables:NAME begin -->`` and ``<!-- paper-tables:NAME end -->``, of
``docs/explanation/paper-reproduction.md`` (the summary table, Table 1 side by side,
the gains against appendix A.1/A.2, every run, the held-control stability limits, the BFGS
stops). The text around the blocks is written by hand; the numbers in the blocks never are.

    python scripts/render_paper_tables.py            # rewrite the blocks
    python scripts/render_paper_tables.py --check    # exit 1 if a committed block differs from the data
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import re
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "results" / "paper"
SWEEP = REPO / "results" / "gram_sweep"
DOC = REPO / "docs" / "explanation" / "paper-reproduction.md"
FIGURE = REPO / "docs" / "paper_reproduction" / "loss_reduction.png"

CASES = ("dubins_circle", "quad_circle", "quad_figure8")
CASE_TITLES = {
    "dubins_circle": "Dubins car",
    "quad_circle": "quadrotor 3D circle",
    "quad_figure8": "quadrotor 3D figure 8",
}
#: the order of the methods in every table (Table 1's, then the safeguarded ones)
TABLE_ORDER = ("gd", "gdm", "lm_paper", "ls_paper", "gn_paper", "bfgs_paper", "alm", "dbfgs")
LABELS = {
    "gd": "GD (`gd`)",
    "gdm": "GDM (`gdm`)",
    "lm_paper": "LM (`lm_paper`)",
    "ls_paper": "LS (`ls_paper`)",
    "gn_paper": "GN (`gn_paper`)",
    "bfgs_paper": "BFGS (`bfgs_paper`)",
    "alm": "adaptive LM (`alm`, new)",
    "dbfgs": "damped BFGS (`dbfgs`, new)",
}
#: Table 1 of the paper: final RMSE [m].
PAPER_RMSE = {
    "gd": {"dubins_circle": 0.021, "quad_circle": 0.197, "quad_figure8": 0.377},
    "gdm": {"dubins_circle": 0.001, "quad_circle": 0.181, "quad_figure8": 0.346},
    "lm_paper": {"dubins_circle": 0.01, "quad_circle": 0.128, "quad_figure8": 0.260},
    "ls_paper": {"dubins_circle": 8.5e-5, "quad_circle": 0.119, "quad_figure8": 0.291},
}
QUAD_GAIN_ROWS = [(name, axis) for name in ("k_x", "k_v", "k_R", "k_Omega") for axis in "xyz"]
GAIN_SYMBOLS = {"k_x": "k_p", "k_v": "k_v", "k_R": "k_R", "k_Omega": "k_Ω"}
#: held-control stability limits: quadrotor k_Ω,i < 2 J_i / dt, Dubins k_v, k_ω < 2 / dt
QUAD_INERTIA, QUAD_DT, DUBINS_DT = (0.0820, 0.0845, 0.1377), 0.0025, 0.01


def _appendix() -> ModuleType:
    """``scripts/monte_carlo_tables.py``: the one copy of appendix A.1/A.2 (``PAPER``) and of the map from
    its method columns to our presets (``PRESETS``)."""
    spec = importlib.util.spec_from_file_location("monte_carlo_tables", REPO / "scripts" / "monte_carlo_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _paper_gains() -> dict:
    """Appendix A.1/A.2 (means) per case, keyed by our presets."""
    module = _appendix()
    out = {}
    for trajectory, case in (("circle", "quad_circle"), ("figure8", "quad_figure8")):
        out[case] = {module.PRESETS[m]: [mean for mean, _ in rows] for m, rows in module.PAPER[trajectory].items()}
    return out


def load_results(folder: Path = RESULTS) -> dict[str, dict[str, dict]]:
    results: dict[str, dict[str, dict]] = {}
    for case in CASES:
        results[case] = {}
        for path in sorted((folder / case).glob("*.json")):
            results[case][path.stem] = json.loads(path.read_text())
    return results


def fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    value = float(value)
    if value != 0 and (abs(value) < 1e-2 or abs(value) >= 1e4):
        return f"{value:.2e}"
    return f"{value:.4g}"


def pfmt(value: float) -> str:
    """A paper value as the paper prints it (its own digits)."""
    return f"{value:g}"


def _ordered(runs: dict) -> list[tuple[str, dict]]:
    """The runs of a case in the tables' method order, then any other preset."""
    return sorted(
        runs.items(),
        key=lambda item: (TABLE_ORDER.index(item[0]) if item[0] in TABLE_ORDER else len(TABLE_ORDER), item[0]),
    )


def rel(ours: float, paper: float) -> str:
    change = 100.0 * (ours - paper) / paper
    return f"{change:+.1f} %" if abs(change) < 10 else f"{change:+.0f} %"


def _flat_gains(gains: dict) -> list[float]:
    flat: list[float] = []
    for value in gains.values():
        flat.extend(value if isinstance(value, list) else [value])
    return flat


def _short(text: str | None, limit: int = 160) -> str:
    """A message cut to its first ``limit`` characters (the results file has all of it)."""
    text = (text or "").replace("|", "/")
    return text if len(text) <= limit else text[: limit - 1].rstrip() + "…"


def _run_note(r: dict) -> str:
    """Iterations and status where the run did not simply use its whole budget."""
    budget = r.get("setup", {}).get("iteration_budget")
    if r["status"] == "max_iterations" and r["iterations"] == budget:
        return ""
    return f", {r['iterations']} it., {r['status']}"


def readme_block(results: dict) -> str:
    lines = [
        "| method | " + " | ".join(f"{CASE_TITLES[c]} (paper)" for c in CASES) + " |",
        "|---|" + "---|" * len(CASES),
    ]
    for method in TABLE_ORDER:
        cells = [LABELS[method]]
        for case in CASES:
            r = results[case].get(method)
            paper = PAPER_RMSE.get(method, {}).get(case)
            if r is None:
                cells.append("not run" + (f" ({pfmt(paper)})" if paper else ""))
                continue
            text = fmt(r["final_rmse"]) + _run_note(r)
            cells.append(text + (f" ({pfmt(paper)}, {rel(r['final_rmse'], paper)})" if paper else ""))
        lines.append("| " + " | ".join(cells) + " |")
    initial = [fmt(next((r["initial_rmse"] for r in results[c].values()), None)) for c in CASES]
    lines += ["", "Initial RMSE: " + ", ".join(f"{i} ({CASE_TITLES[c]})" for i, c in zip(initial, CASES)) + "."]
    return "\n".join(lines)


def table1_block(results: dict) -> str:
    lines = [
        "| method | " + " | ".join(f"{CASE_TITLES[c]}: paper | ours | Δ" for c in CASES) + " |",
        "|---|" + "---|---|---|" * len(CASES),
    ]
    for method in PAPER_RMSE:
        cells = [LABELS[method]]
        for case in CASES:
            paper = PAPER_RMSE[method][case]
            r = results[case].get(method)
            if r is None:
                cells += [pfmt(paper), "not run", ""]
            else:
                cells += [pfmt(paper), fmt(r["final_rmse"]) + _run_note(r), rel(r["final_rmse"], paper)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gains_block(results: dict, case: str) -> str:
    paper = _paper_gains()[case]
    methods = list(_appendix().PRESETS.values())
    lines = [
        "| gain | " + " | ".join(f"{LABELS[m]}: paper / ours (Δ)" for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    ours = {m: _flat_gains(results[case][m]["gains"]) for m in methods if m in results[case]}
    for i, (name, axis) in enumerate(QUAD_GAIN_ROWS):
        cells = [f"{GAIN_SYMBOLS[name]},{axis}"]
        for m in methods:
            p = paper[m][i]
            if m not in ours:
                cells.append(f"{pfmt(p)} / not run")
            else:
                cells.append(f"{pfmt(p)} / {fmt(ours[m][i])} ({rel(ours[m][i], p)})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_block(results: dict, case: str) -> str:
    lines = [
        (
            "| method | final RMSE | best (at it.) | iterations, status | stop | model step, projection, G from "
            "| max θ/θ₀ | tuning s |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for method, r in _ordered(results[case]):
        hist = r["rmse_history"]
        best = min(range(len(hist)), key=lambda k: hist[k])
        s = r.get("setup", {})
        weights = s.get("gram_state_weights")
        metric = "the loss's states" if weights is None else "weights " + ",".join(fmt(w) for w in weights)
        ratio = max(f / i for f, i in zip(_flat_gains(r["gains"]), _flat_gains(r["initial_gains"])))
        lines.append(
            f"| {LABELS.get(method, method)} | {fmt(r['final_rmse'])} | {fmt(hist[best])} ({best}) | "
            f"{r['iterations']}, {r['status']} | {_short(r.get('message'))} | {s.get('model_step')}, "
            f"{s.get('projection') or '–'}, {metric} | {ratio:.3g} | {r.get('wall_time_s', 0):.0f} |"
        )
    return "\n".join(lines)


def dubins_gains_block(results: dict) -> str:
    runs = results["dubins_circle"]
    if not runs:
        return "not run"
    names = list(next(iter(runs.values()))["gains"])
    lines = ["| method | " + " | ".join(names) + " | final RMSE |", "|---|" + "---|" * (len(names) + 1)]
    first = next(iter(runs.values()))
    lines.append(
        "| initial | "
        + " | ".join(fmt(v) for v in _flat_gains(first["initial_gains"]))
        + f" | {fmt(first['initial_rmse'])} |"
    )
    for method, r in _ordered(runs):
        lines.append(
            f"| {LABELS.get(method, method)} | "
            + " | ".join(fmt(v) for v in _flat_gains(r["gains"]))
            + f" | {fmt(r['final_rmse'])} |"
        )
    return "\n".join(lines)


def stability_block(results: dict) -> str:
    limits = [2.0 * j / QUAD_DT for j in QUAD_INERTIA]
    lines = [
        (
            f"Limits: quadrotor k_Ω < 2J/dt = {', '.join(f'{v:.1f}' for v in limits)} (x, y, z); "
            f"Dubins car k_v, k_ω < 2/dt = {2.0 / DUBINS_DT:.0f}. Each cell: the tuned gains over their limit."
        ),
        "",
        "| method | Dubins k_v, k_ω | 3D circle k_Ω (x, y, z) | 3D figure 8 k_Ω (x, y, z) |",
        "|---|---|---|---|",
    ]
    for method in TABLE_ORDER:
        cells = [LABELS[method]]
        r = results["dubins_circle"].get(method)
        if r is None:
            cells.append("not run")
        else:
            g = r["gains"]
            cells.append(f"{g['k_v'] * DUBINS_DT / 2:.2f}, {g['k_omega'] * DUBINS_DT / 2:.2f}")
        for case in ("quad_circle", "quad_figure8"):
            r = results[case].get(method)
            if r is None:
                cells.append("not run")
            else:
                cells.append(", ".join(f"{k / lim:.2f}" for k, lim in zip(r["gains"]["k_Omega"], limits)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bfgs_block(results: dict) -> str:
    lines = [
        ("| case | iterations, status | steps accepted / rejected / converged | first step that did not move | stop |"),
        "|---|---|---|---|---|",
    ]
    for case in CASES:
        r = results[case].get("bfgs_paper")
        if r is None:
            lines.append(f"| {CASE_TITLES[case]} | not run | | | |")
            continue
        steps = r.get("steps", {})
        still = next((s.get("iteration") for s in r.get("step_records", []) if s.get("decision") != "accepted"), None)
        reason = next(
            (
                s.get("message") or s.get("stop_test")
                for s in r.get("step_records", [])
                if s.get("decision") != "accepted"
            ),
            None,
        )
        lines.append(
            f"| {CASE_TITLES[case]} | {r['iterations']}, {r['status']} | {steps.get('accepted', 0)} / "
            f"{steps.get('rejected', 0)} / {steps.get('converged', 0)} | "
            f"{'none' if still is None else still}{'' if not reason else ': ' + _short(str(reason), 90)} | "
            f"{_short(r.get('message'), 90)} |"
        )
    return "\n".join(lines)


def sweep_block(folder: Path = SWEEP) -> str:
    """The Gram-metric sweep (``scripts/sweep_gram_metric.py``): RMSE at 20 iterations and at the end."""
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    if not runs:
        return "not run"
    lines = [
        "| case | method | G from | RMSE after 20 it. | final RMSE (iterations, status) | k_p | k_R (Dubins: k_ψ) "
        "| k_Ω (Dubins: k_ω) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["case"], r["method"], r["setting"])):
        hist = r["rmse_history"]
        at20 = fmt(hist[20]) if len(hist) > 20 else "–"
        g = list(r["gains"].values())

        def vec(v):
            return "(" + ", ".join(fmt(x) for x in v) + ")" if isinstance(v, list) else fmt(v)

        cells = [
            r["case"],
            f"`{r['method']}`",
            f"`{r['setting']}`",
            at20,
            f"{fmt(r['final_rmse'])} ({r['iterations']}, {r['status']})",
            vec(g[0]),
            vec(g[2]) if len(g) > 3 else "",
            vec(g[3]) if len(g) > 3 else "",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def blocks(results: dict) -> dict[Path, dict[str, str]]:
    return {
        DOC: {
            "summary": readme_block(results),
            "table1": table1_block(results),
            "gains_circle": gains_block(results, "quad_circle"),
            "gains_figure8": gains_block(results, "quad_figure8"),
            "runs_dubins": runs_block(results, "dubins_circle"),
            "runs_circle": runs_block(results, "quad_circle"),
            "runs_figure8": runs_block(results, "quad_figure8"),
            "dubins_gains": dubins_gains_block(results),
            "stability": stability_block(results),
            "bfgs": bfgs_block(results),
            "sweep": sweep_block(),
        },
    }


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- paper-tables:{name} begin -->\n)(.*?)(\n<!-- paper-tables:{name} end -->)", re.DOTALL)


def committed_block(text: str, name: str) -> str | None:
    match = _pattern(name).search(text)
    return None if match is None else match.group(2)


def render_all(folder: Path = RESULTS, write: bool = True) -> list[Path]:
    """Rewrite (``write``) or compare the generated blocks; returns the files that differ(ed)."""
    return rewrite_blocks(blocks(load_results(folder)), write)


def rewrite_blocks(named_blocks: dict[Path, dict[str, str]], write: bool = True) -> list[Path]:
    """Put each ``{file: {block name: body}}`` between its markers (``write``) or compare; the files
    that differ(ed). A block name missing from its file is an error."""
    changed = []
    for path, named in named_blocks.items():
        text = path.read_text()
        new = text
        for name, body in named.items():
            if committed_block(new, name) is None:
                raise ValueError(f"{path.relative_to(REPO)} has no block '{name}' (<!-- paper-tables:{name} begin -->)")
            new = _pattern(name).sub(lambda m, body=body: m.group(1) + body + m.group(3), new)
        if new != text:
            changed.append(path)
            if write:
                path.write_text(new)
    return changed


def loss_figure(folder: Path = RESULTS, path: Path = FIGURE) -> Path:
    """The paper's loss-reduction figure (one panel per case, loss per iteration per method)."""
    from difftune_torch.figures import loss_reduction_figure

    results = load_results(folder)
    curves = {c: {LABELS.get(m, m): r["loss_history"] for m, r in results[c].items()} for c in CASES if results[c]}
    path.parent.mkdir(parents=True, exist_ok=True)
    return loss_reduction_figure(curves, path, titles=CASE_TITLES)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 if a block differs")
    parser.add_argument("--figure", action="store_true", help=f"also draw {FIGURE.relative_to(REPO)}")
    args = parser.parse_args(argv)
    if args.figure and not args.check:
        print(f"drew {loss_figure(args.results).relative_to(REPO)}")
    changed = render_all(args.results, write=not args.check)
    for path in changed:
        print(f"{'differs' if args.check else 'rendered'}: {path.relative_to(REPO)}")
    return 1 if args.check and changed else 0


if __name__ == "__main__":
    sys.exit(main())
