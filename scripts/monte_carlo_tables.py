"""Tables in the format of the paper's appendix A.1/A.2 from the noisy Monte Carlo's results files.

The noisy runs are the files of ``scripts/reproduce_paper.py --noisy`` (the ``<case>_noisy``
presets through the runner), ``results/paper_noisy/<case>/<method>.json``, each beside the
noise-free run of the same case and method, ``results/paper/<case>/<method>.json``, compared over
the iterations both have. An appendix column with no such run is read from the earlier runs in
``results/noisy_mc_100x20/`` (``<trajectory>_<method>.json`` with a ``noise_free`` and a ``noisy``
part, made before the paper presets existed, with the library methods of that time); the
column's header says which.

    python scripts/monte_carlo_tables.py            # rewrite the generated blocks of the docs
    python scripts/monte_carlo_tables.py --check    # exit 1 if a committed block differs from the data
    python scripts/monte_carlo_tables.py --figure   # also draw docs/figures/noisy_vs_clean.png

Per trajectory: the tuned gains, mean ± std over the noisy trials, per method, beside the
paper's; then per method the largest relative gap between the mean noisy loss and the
noise-free loss, the true RMSE, and the EKF's estimation RMSE. The blocks, each between
``<!-- paper-tables:NAME begin -->`` and ``<!-- paper-tables:NAME end -->``, are in
``docs/explanation/monte-carlo.md`` and (the gaps) ``docs/explanation/paper-reproduction.md``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
NOISY = REPO / "results" / "paper_noisy"
CLEAN = REPO / "results" / "paper"
EARLIER = REPO / "results" / "noisy_mc_100x20"
DOC = REPO / "docs" / "explanation" / "monte-carlo.md"
PAPER_DOC = REPO / "docs" / "explanation" / "paper-reproduction.md"
FIGURE = REPO / "docs" / "figures" / "noisy_vs_clean.png"

#: appendix columns -> the preset that is the paper's method
PRESETS = {"gd": "gd", "gdm": "gdm", "ls": "ls_paper", "gn": "gn_paper", "lm": "lm_paper"}
METHODS = list(PRESETS)
TRAJECTORIES = {"circle": "quad_circle", "figure8": "quad_figure8"}
AXES = ["x", "y", "z"]
GROUPS = [("k_x", "k_p", 16), ("k_v", "k_v", 5.6), ("k_R", "k_R", 8.8), ("k_Omega", "k_ω", 2.54)]
# Paper appendix tables A.1 (3D circle) and A.2 (3D figure 8): (mean, std) per gain, x/y/z, per method.
PAPER = {
    "circle": {
        "gd": [
            (16.07, 0),
            (16.74, 0.002),
            (16.01, 0),
            (5.78, 0),
            (8.12, 0.004),
            (5.61, 0),
            (9.49, 0.001),
            (9.00, 0),
            (8.81, 0),
            (0.5, 0),
            (1.84, 0),
            (2.54, 0),
        ],
        "gdm": [
            (16.10, 0),
            (17.18, 0.003),
            (16.01, 0),
            (5.88, 0),
            (9.48, 0.006),
            (5.61, 0),
            (9.86, 0.001),
            (9.10, 0),
            (8.81, 0),
            (0.5, 0),
            (1.31, 0.001),
            (2.54, 0),
        ],
        "ls": [
            (16.18, 0.001),
            (19.61, 0.037),
            (16.01, 0.002),
            (6.11, 0.002),
            (14.15, 0.017),
            (5.72, 0.007),
            (11.80, 0.012),
            (9.29, 0.002),
            (8.81, 0),
            (0.5, 0),
            (0.5, 0),
            (2.55, 0),
        ],
        "gn": [
            (86.05, 0.242),
            (99.48, 0.084),
            (103.59, 0.259),
            (14.90, 0.063),
            (18.92, 0.029),
            (11.37, 0.050),
            (173.08, 2.316),
            (57.91, 0.556),
            (3.82, 0.016),
            (19.00, 0.289),
            (4.00, 0.038),
            (0.5, 0),
        ],
        "lm": [
            (16.33, 0.001),
            (22.33, 0.018),
            (15.96, 0.003),
            (6.45, 0.002),
            (16.16, 0.015),
            (5.74, 0.006),
            (10.37, 0.002),
            (9.38, 0),
            (8.83, 0),
            (0.5, 0),
            (0.5, 0),
            (2.47, 0),
        ],
    },
    "figure8": {
        "gd": [
            (17.12, 0),
            (19.23, 0.009),
            (16.35, 0.001),
            (7.61, 0.001),
            (9.53, 0.009),
            (6.23, 0.002),
            (9.85, 0.002),
            (9.45, 0),
            (8.82, 0),
            (0.5, 0),
            (0.5, 0),
            (2.55, 0),
        ],
        "gdm": [
            (17.92, 0),
            (21.16, 0.015),
            (16.61, 0.002),
            (8.93, 0.001),
            (11.24, 0.011),
            (6.78, 0.003),
            (10.93, 0.003),
            (9.78, 0.001),
            (8.82, 0),
            (0.5, 0),
            (0.5, 0),
            (2.57, 0),
        ],
        "ls": [
            (18.38, 0.014),
            (22.53, 0.060),
            (16.74, 0.007),
            (9.45, 0.029),
            (12.10, 0.041),
            (6.85, 0.015),
            (11.88, 0.019),
            (9.96, 0.009),
            (8.81, 0),
            (0.5, 0),
            (0.5, 0),
            (2.59, 0),
        ],
        "gn": [
            (83.29, 0.752),
            (74.41, 1.282),
            (112.13, 17.798),
            (14.70, 0.320),
            (12.71, 0.517),
            (47.01, 8.629),
            (82.66, 63.496),
            (739.05, 148.869),
            (10.86, 0.336),
            (7.29, 4.968),
            (23.69, 3.283),
            (0.93, 0.189),
        ],
        "lm": [
            (26.08, 0.003),
            (35.47, 0.034),
            (19.89, 0.008),
            (12.77, 0.003),
            (14.23, 0.020),
            (11.71, 0.011),
            (11.60, 0.007),
            (8.40, 0.002),
            (8.46, 0.002),
            (0.5, 0),
            (0.5, 0),
            (2.80, 0.004),
        ],
    },
}
TITLES = {"circle": "A.1 — 3D circle", "figure8": "A.2 — 3D figure 8"}
PLACES = {"circle": "3D circle", "figure8": "3D figure 8"}
#: the estimator's error coordinates (QuadrotorManifold: δp, δv, δΩ, δθ), three each
EKF_GROUPS = ("position_m", "velocity_m_s", "angular_velocity_rad_s", "attitude_rad")


def _flat_gains(gains: dict) -> list[float]:
    return [float(v) for name, _, _ in GROUPS for v in gains[name]]


def _from_runner(noisy: dict, clean: dict | None, method: str) -> dict:
    """A ``reproduce_paper.py --noisy`` run (and its noise-free counterpart) in the tables' terms."""
    est = noisy["estimation_rmse_final"]
    return {
        "label": f"{method.upper()} (`{PRESETS[method]}`)",
        "earlier": False,
        "trials": noisy["trials"],
        "iterations": noisy["iterations"],
        "status": noisy["status"],
        "wall_s": noisy["wall_time_s"],
        "gains_mean": _flat_gains(noisy["gains_mean"]),
        "gains_std": _flat_gains(noisy["gains_std"]),
        "loss_mean": noisy["loss_history_mean"],
        "loss_std": noisy["loss_history_std"],
        "true_rmse_mean": noisy["true_rmse_history"],
        "true_rmse_std": noisy["true_rmse_history_std"],
        "ekf": {key: math.sqrt(sum(e * e for e in est[3 * i : 3 * i + 3])) for i, key in enumerate(EKF_GROUPS)},
        "clean": None
        if clean is None
        else {
            "iterations": clean["iterations"],
            "status": clean["status"],
            "loss": clean["loss_history"],
            "rmse": clean["rmse_history"],
        },
    }


def _from_earlier(record: dict, method: str) -> dict:
    """A file of the earlier Monte Carlo (``noise_free`` and ``noisy`` parts) in the tables' terms."""
    noisy, clean = record["noisy"], record.get("noise_free")
    return {
        "label": f"{method.upper()} (earlier `{method}`)",
        "earlier": True,
        "trials": noisy["trials"],
        "iterations": noisy["iterations"],
        "status": noisy["status"],
        "wall_s": noisy["wall_time_s"],
        "gains_mean": noisy["gains_mean"],
        "gains_std": noisy["gains_std"],
        "loss_mean": noisy["loss_history_mean"],
        "loss_std": noisy["loss_history_std"],
        "true_rmse_mean": noisy["true_rmse_history_mean"],
        "true_rmse_std": noisy["true_rmse_history_std"],
        "ekf": noisy["ekf_rmse_final"],
        "clean": None
        if clean is None
        else {
            "iterations": clean["iterations"],
            "status": clean["status"],
            "loss": clean["loss_history_mean"],
            "rmse": clean["rmse_history_mean"],
        },
    }


def load(noisy: Path = NOISY, clean: Path = CLEAN, earlier: Path | None = EARLIER) -> dict:
    """``{(trajectory, method): run}``: the runner's noisy files first, else the earlier ones."""
    runs = {}
    for trajectory, case in TRAJECTORIES.items():
        for method, preset in PRESETS.items():
            path = noisy / case / f"{preset}.json"
            if path.exists():
                clean_path = clean / case / f"{preset}.json"
                clean_run = json.loads(clean_path.read_text()) if clean_path.exists() else None
                runs[(trajectory, method)] = _from_runner(json.loads(path.read_text()), clean_run, method)
                continue
            path = None if earlier is None else earlier / f"{trajectory}_{method}.json"
            if path is not None and path.exists():
                runs[(trajectory, method)] = _from_earlier(json.loads(path.read_text()), method)
    return runs


def largest_gap(run: dict) -> tuple[float, int, int] | None:
    """``max_k |mean noisy loss_k − noise-free loss_k| / noise-free loss_k`` over the iterations both
    runs have, the k where it is largest, and the last k compared; None without a noise-free run."""
    if run["clean"] is None:
        return None
    clean, noisy = run["clean"]["loss"], run["loss_mean"]
    n = min(len(clean), len(noisy))
    gaps = [abs(noisy[k] - clean[k]) / clean[k] for k in range(n)]
    worst = max(range(n), key=gaps.__getitem__)
    return gaps[worst], worst, n - 1


def gains_block(runs: dict, trajectory: str) -> str:
    methods = [m for m in METHODS if (trajectory, m) in runs]
    if not methods:
        return f"(no noisy runs of the {trajectory} yet)"
    first = runs[(trajectory, methods[0])]
    lines = [
        f"Table {TITLES[trajectory]} (ours: {first['trials']} trials, {first['iterations']} iterations; "
        "paper: 100 trials, 100 iterations)",
        "",
    ]

    def header(m: str) -> str:  # a run that stopped early: the gains of its last iteration
        run = runs[(trajectory, m)]
        stopped = "" if run["iterations"] == first["iterations"] else f", iteration {run['iterations']}: stopped"
        return f"{run['label']} ours{stopped} | {m.upper()} paper"

    lines.append("| parameter | axis | " + " | ".join(header(m) for m in methods) + " |")
    lines.append("|---|---|" + "---|---|" * len(methods))
    for g, (_name, label, init) in enumerate(GROUPS):
        for a, axis in enumerate(AXES):
            i = 3 * g + a
            cells = []
            for m in methods:
                run = runs[(trajectory, m)]
                pm, ps = PAPER[trajectory][m][i]
                cells.append(f"{run['gains_mean'][i]:.2f} ± {run['gains_std'][i]:.3f} | {pm:.2f} ± {ps:.3f}")
            head = f"{label} (init. {init})" if a == 0 else ""
            lines.append(f"| {head} | {axis} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparison_block(runs: dict, trajectory: str) -> str:
    methods = [m for m in METHODS if (trajectory, m) in runs]
    lines = [
        "| method | iterations noisy (status) | noise-free run (status) | compared at iteration "
        "| loss noise-free (first → there) | mean noisy loss (first → there) | largest relative gap (at it.) "
        "| true RMSE noisy (m, there) | RMSE noise-free (m, there) | EKF RMSE p / v / Ω / θ | wall s noisy |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        run = runs[(trajectory, m)]
        clean, e = run["clean"], run["ekf"]
        ekf = (
            f"{e['position_m']:.4f} m / {e['velocity_m_s']:.4f} m/s / {e['angular_velocity_rad_s']:.5f} rad/s "
            f"/ {e['attitude_rad']:.5f} rad"
        )
        noisy_cells = f"{run['iterations']} ({run['status']})"
        if clean is None:
            lines.append(
                f"| {run['label']} | {noisy_cells} | not run | – | – | – | – | – | – | {ekf} | {run['wall_s']:.0f} |"
            )
            continue
        gap, worst, n = largest_gap(run)
        lc, ln = clean["loss"], run["loss_mean"]
        lines.append(
            f"| {run['label']} | {noisy_cells} | {clean['iterations']} ({clean['status']}) | {n} "
            f"| {lc[0]:.2f} → {lc[n]:.2f} | {ln[0]:.2f} → {ln[n]:.2f} (std {run['loss_std'][n]:.2f}) "
            f"| {100 * gap:.2f} % ({worst}) "
            f"| {run['true_rmse_mean'][n]:.4f} ± {run['true_rmse_std'][n]:.4f} | {clean['rmse'][n]:.4f} "
            f"| {ekf} | {run['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def gaps_block(runs: dict) -> str:
    """Per method and trajectory: the largest noisy-vs-noise-free gap, and the true RMSE of both runs."""
    lines = [
        "| method | "
        + " | ".join(f"{t}: largest gap (at it. / of) | true RMSE noisy / noise-free (m)" for t in PLACES.values())
        + " |",
        "|---|" + "---|---|" * len(PLACES),
    ]
    for m in METHODS:
        cells, label = [], None
        for t in PLACES:
            run = runs.get((t, m))
            found = None if run is None else largest_gap(run)
            label = label or (None if run is None else run["label"])
            if found is None:
                cells.append("not run | –")
                continue
            gap, worst, n = found
            cells.append(
                f"{100 * gap:.2f} % ({worst} / {n}) | {run['true_rmse_mean'][n]:.4f} ± "
                f"{run['true_rmse_std'][n]:.4f} / {run['clean']['rmse'][n]:.4f}"
            )
        if label is not None:
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def blocks(runs: dict) -> dict[Path, dict[str, str]]:
    return {
        DOC: {
            "mc_gains_circle": gains_block(runs, "circle"),
            "mc_noisy_vs_clean_circle": comparison_block(runs, "circle"),
            "mc_gains_figure8": gains_block(runs, "figure8"),
            "mc_noisy_vs_clean_figure8": comparison_block(runs, "figure8"),
            "mc_gaps": gaps_block(runs),
        },
        PAPER_DOC: {"mc_gaps": gaps_block(runs)},
    }


def render_all(runs: dict | None = None, write: bool = True) -> list[Path]:
    """Rewrite (``write``) or compare the generated blocks; returns the files that differ(ed)."""
    spec = importlib.util.spec_from_file_location("render_paper_tables", REPO / "scripts" / "render_paper_tables.py")
    renderer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(renderer)
    return renderer.rewrite_blocks(blocks(load() if runs is None else runs), write=write)


def figure(runs: dict, path: Path = FIGURE) -> Path:
    """Per trajectory and method: the noise-free loss and the mean noisy loss ± 3 std over the trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajectories = [t for t in TRAJECTORIES if any(key[0] == t for key in runs)]
    fig, axes = plt.subplots(
        len(trajectories), len(METHODS), figsize=(3.2 * len(METHODS), 2.8 * len(trajectories)), squeeze=False
    )
    for row, trajectory in enumerate(trajectories):
        for col, method in enumerate(METHODS):
            ax = axes[row][col]
            if (trajectory, method) not in runs:
                ax.set_title(f"{trajectory}, {method.upper()}", fontsize=9)
                ax.set_axis_off()
                continue
            run = runs[(trajectory, method)]
            ax.set_title(f"{trajectory}, {run['label'].replace('`', '')}", fontsize=8)
            mean, std = run["loss_mean"], run["loss_std"]
            k = range(len(mean))
            ax.fill_between(
                k,
                [m - 3 * s for m, s in zip(mean, std)],
                [m + 3 * s for m, s in zip(mean, std)],
                alpha=0.3,
                label="noisy mean ± 3 std",
            )
            ax.plot(k, mean, marker="o", markersize=2, label=f"noisy mean ({run['trials']} trials)")
            if run["clean"] is not None:
                clean = run["clean"]["loss"][: len(mean)]
                ax.plot(clean, "k--", marker="x", markersize=3, label="noise-free")
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel("loss", fontsize=8)
            ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--noisy", type=Path, default=NOISY, help=f"the noisy runs (default {NOISY})")
    parser.add_argument("--clean", type=Path, default=CLEAN, help=f"the noise-free runs (default {CLEAN})")
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 if a block differs")
    parser.add_argument("--figure", action="store_true", help=f"also draw {FIGURE.relative_to(REPO)}")
    parser.add_argument("--print", action="store_true", help="print the blocks instead of writing them")
    args = parser.parse_args(argv)
    runs = load(args.noisy, args.clean)
    if args.print:
        for named in blocks(runs).values():
            for name, body in named.items():
                print(f"\n<!-- {name} -->\n{body}")
        return 0
    if args.figure and not args.check:
        print(f"drew {figure(runs).relative_to(REPO)}")
    changed = render_all(runs, write=not args.check)
    for path in changed:
        print(f"{'differs' if args.check else 'rendered'}: {path.relative_to(REPO)}")
    return 1 if args.check and changed else 0


if __name__ == "__main__":
    sys.exit(main())
