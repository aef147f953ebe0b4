"""Tables in the format of the paper's appendix A.1/A.2 from scripts/noisy_monte_carlo.py's JSON files.

    python scripts/monte_carlo_tables.py outputs/noisy_mc_reduced > tables.md
    python scripts/monte_carlo_tables.py results/noisy_mc_100x20 --figure docs/figures/noisy_vs_clean.png

Per trajectory: tuned gains, mean ± std over the noisy trials, per method, beside
the paper's values; then the largest relative gap between the mean noisy loss
and the noise-free loss per method, the true RMSE, and the EKF's estimation RMSE.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METHODS = ["gd", "gdm", "ls", "gn", "lm"]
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


def load(folder: Path) -> dict:
    runs = {}
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        if "noisy" in record:
            runs[(record["noisy"]["trajectory"], record["noisy"]["method"])] = record
    return runs


def figure(runs: dict, path: Path) -> None:
    """Per trajectory and method: the noise-free loss and the mean noisy loss ± 3 std over the trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajectories = [t for t in ("circle", "figure8") if any(key[0] == t for key in runs)]
    fig, axes = plt.subplots(
        len(trajectories), len(METHODS), figsize=(3.2 * len(METHODS), 2.8 * len(trajectories)), squeeze=False
    )
    for row, trajectory in enumerate(trajectories):
        for col, method in enumerate(METHODS):
            ax = axes[row][col]
            ax.set_title(f"{trajectory}, {method.upper()}", fontsize=9)
            if (trajectory, method) not in runs:
                ax.set_axis_off()
                continue
            record = runs[(trajectory, method)]
            noisy = record["noisy"]
            mean = noisy["loss_history_mean"]
            std = noisy["loss_history_std"]
            k = range(len(mean))
            ax.fill_between(
                k,
                [m - 3 * s for m, s in zip(mean, std)],
                [m + 3 * s for m, s in zip(mean, std)],
                alpha=0.3,
                label="noisy mean ± 3 std",
            )
            ax.plot(k, mean, marker="o", markersize=2, label=f"noisy mean ({noisy['trials']} trials)")
            if "noise_free" in record:
                ax.plot(record["noise_free"]["loss_history_mean"], "k--", marker="x", markersize=3, label="noise-free")
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel("loss", fontsize=8)
            ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(folder: Path) -> None:
    runs = load(folder)
    for trajectory in ("circle", "figure8"):
        methods = [m for m in METHODS if (trajectory, m) in runs]
        if not methods:
            continue
        first = runs[(trajectory, methods[0])]["noisy"]
        print(
            f"\n### Table {TITLES[trajectory]} (ours: {first['trials']} trials, {first['iterations']} iterations; "
            f"paper: 100 trials, 100 iterations)\n"
        )

        def ours(m, trajectory=trajectory, first=first):  # a run that stopped early: gains of its last iteration
            done = runs[(trajectory, m)]["noisy"]["iterations"]
            return f"{m.upper()} ours" + ("" if done == first["iterations"] else f" (iteration {done}: stopped)")

        print("| parameter | axis | " + " | ".join(f"{ours(m)} | {m.upper()} paper" for m in methods) + " |")
        print("|---|---|" + "---|---|" * len(methods))
        for g, (_name, label, init) in enumerate(GROUPS):
            for a, axis in enumerate(AXES):
                i = 3 * g + a
                cells = []
                for m in methods:
                    noisy = runs[(trajectory, m)]["noisy"]
                    pm, ps = PAPER[trajectory][m][i]
                    cells.append(f"{noisy['gains_mean'][i]:.2f} ± {noisy['gains_std'][i]:.3f} | {pm:.2f} ± {ps:.3f}")
                head = f"{label} (init. {init})" if a == 0 else ""
                print(f"| {head} | {axis} | " + " | ".join(cells) + " |")
        print(f"\n#### Noisy vs noise-free, {trajectory}\n")
        print(
            "| method | iterations noise-free / noisy (status) | compared at iteration "
            "| loss noise-free (first → there) | mean noisy loss (first → there) | largest relative gap "
            "| true RMSE noisy (m, there) "
            "| RMSE noise-free (m, there) | EKF RMSE p / v / Ω / θ | wall s (clean / noisy) |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        for m in methods:
            clean, noisy = runs[(trajectory, m)].get("noise_free"), runs[(trajectory, m)]["noisy"]
            lc, ln = clean["loss_history_mean"], noisy["loss_history_mean"]
            n = min(len(lc), len(ln))
            gap = max(abs(ln[k] - lc[k]) / lc[k] for k in range(n))
            e = noisy["ekf_rmse_final"]
            print(
                f"| {m.upper()} | {clean['iterations']} / {noisy['iterations']} "
                f"({clean['status']} / {noisy['status']}) "
                f"| {n - 1} | {lc[0]:.2f} → {lc[n - 1]:.2f} | {ln[0]:.2f} → {ln[n - 1]:.2f} "
                f"(std {noisy['loss_history_std'][n - 1]:.2f}) | {100 * gap:.2f} % "
                f"| {noisy['true_rmse_history_mean'][n - 1]:.4f} ± {noisy['true_rmse_history_std'][n - 1]:.4f} "
                f"| {clean['rmse_history_mean'][n - 1]:.4f} "
                f"| {e['position_m']:.4f} m / {e['velocity_m_s']:.4f} m/s / {e['angular_velocity_rad_s']:.5f} rad/s "
                f"/ {e['attitude_rad']:.5f} rad | {clean['wall_time_s']:.0f} / {noisy['wall_time_s']:.0f} |"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, nargs="?", default=Path("results/noisy_mc_100x20"))
    parser.add_argument("--figure", type=Path, default=None, help="also write the loss curves as a PNG")
    args = parser.parse_args()
    main(args.folder)
    if args.figure is not None:
        figure(load(args.folder), args.figure)
