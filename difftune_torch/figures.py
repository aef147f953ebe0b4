"""PNG figures of a tuning run (matplotlib, Agg canvas; no pyplot global state).

- :func:`loss_curve`: the loss per iteration (log scale), beside it the RMSE in its unit
  and the gains; with several trials the mean and the mean ± 3 std band;
- :func:`tracking_plot`: the tracked states of the closed loop at the initial
  and the tuned gains against the reference (the path in the plane of the first
  two tracked states, each tracked state against time, and the tracking error);
- :func:`loss_reduction_figure`: the paper's layout, one panel per case with
  every method's loss curve (used by ``scripts/reproduce_paper.py``).
- :func:`write_figures`: a run's loss curve and tracking plot, as the runner writes them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _positive(values: np.ndarray) -> np.ndarray:
    tiny = np.finfo(float).tiny
    return np.where(values > 0, values, tiny)


def loss_curve(
    loss_history: np.ndarray,
    path: Path,
    title: str = "",
    ylabel: str = "loss",
    *,
    rmse_history: np.ndarray | None = None,
    unit: str | None = None,
    gains_history: np.ndarray | None = None,
    gain_names: Sequence[str] = (),
) -> Path:
    """``loss_history`` ``(I+1,)`` or ``(I+1, B)`` (B trials): the curve, or mean ± 3 std over trials.

    With ``rmse_history`` (same shape) a second panel shows the RMSE in ``unit``; with
    ``gains_history`` ``(I+1, p)`` (trials: ``(I+1, B, p)``, their mean is drawn) a third shows
    each gain (named by ``gain_names``) against the iteration. Each curve's last value is labelled.
    """
    panels = [("loss", np.asarray(loss_history, dtype=float), ylabel)]
    if rmse_history is not None:
        panels.append(("rmse", np.asarray(rmse_history, dtype=float), f"RMSE [{unit}]" if unit else "RMSE"))
    if gains_history is not None:
        panels.append(("gains", np.asarray(gains_history, dtype=float), "gain"))
    fig = Figure(figsize=(5.0 * len(panels), 4.0))
    for k, (kind, values, label) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        iterations = np.arange(values.shape[0])
        marker = "." if values.shape[0] < 30 else None
        if kind == "gains":
            gains = values.mean(1) if values.ndim == 3 else values.reshape(values.shape[0], -1)
            names = list(gain_names) if len(gain_names) == gains.shape[1] else [f"θ{i}" for i in range(gains.shape[1])]
            for i, name in enumerate(names):
                ax.plot(iterations, gains[:, i], marker=marker, label=f"{name} → {gains[-1, i]:.4g}")
            if np.all(gains > 0):
                ax.set_yscale("log")
            ax.legend(fontsize="small", ncol=2 if len(names) > 6 else 1)
            ax.set_title("gains" + (" (mean over trials)" if values.ndim == 3 else ""))
        elif values.ndim == 2 and values.shape[1] > 1:
            mean, std = values.mean(1), values.std(1, ddof=1)
            ax.fill_between(iterations, _positive(mean - 3 * std), mean + 3 * std, alpha=0.3, label="mean ± 3 std")
            ax.plot(iterations, mean, label=f"mean of {values.shape[1]} trials, final {mean[-1]:.4g}")
            ax.legend(fontsize="small")
        else:
            curve = values.reshape(values.shape[0], -1)
            curve = curve.sum(1) if kind == "loss" else curve.mean(1)
            ax.plot(iterations, curve, marker=marker, label=f"{curve[0]:.4g} → {curve[-1]:.4g}")
            ax.legend(fontsize="small")
        if kind != "gains":
            ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def tracking_plot(
    times: np.ndarray,
    reference: np.ndarray,
    runs: Mapping[str, np.ndarray],
    indices: Sequence[int],
    names: Sequence[str],
    path: Path,
    title: str = "",
    error_label: str = "tracking error",
) -> Path:
    """``reference`` ``(N, n)`` and ``runs`` label → states ``(N, n)``; plots the states in ``indices``.

    The reference is a wide grey band under the runs, so a run that tracks it well does not hide
    it. The last row is the tracking error ``‖x_i − r_i‖`` over ``indices`` against time (log scale).
    """
    indices = list(indices)
    times = np.asarray(times, dtype=float)
    planar = len(indices) >= 2
    rows = max(len(indices), 1) + 1
    fig = Figure(figsize=(12.0 if planar else 6.5, max(2.0 * rows, 5.0)))
    grid = fig.add_gridspec(rows, 2 if planar else 1, width_ratios=[1.2, 1.0] if planar else None)
    band = {"color": "0.55", "lw": 6.0, "alpha": 0.45, "solid_capstyle": "round", "zorder": 1}
    styles = [{"lw": 1.2, "ls": ":", "color": "tab:red"}, {"lw": 1.4, "color": "tab:blue"}]
    style = {label: styles[min(k, 1)] if len(runs) <= 2 else {"lw": 1.2} for k, label in enumerate(runs)}
    if planar:
        ax = fig.add_subplot(grid[:, 0])
        i, j = indices[0], indices[1]
        ax.plot(reference[:, i], reference[:, j], label="reference", **band)
        for label, states in runs.items():
            ax.plot(states[:, i], states[:, j], label=label, zorder=2, **style[label])
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend()
    for row, index in enumerate(indices):
        ax = fig.add_subplot(grid[row, 1 if planar else 0])
        ax.plot(times, reference[:, index], **band)
        for label, states in runs.items():
            ax.plot(times, states[:, index], zorder=2, **style[label])
        ax.set_ylabel(names[index])
        ax.grid(True, alpha=0.3)
        if not planar and row == 0:
            ax.legend(["reference", *runs], fontsize="small")
    ax = fig.add_subplot(grid[rows - 1, 1 if planar else 0])
    for label, states in runs.items():
        error = np.linalg.norm(states[:, indices] - reference[:, indices], axis=1)
        rms = float(np.sqrt(np.mean(error**2)))
        shown = np.where(error > 0, error, np.nan)  # an exact start (error 0) has no place on a log axis
        ax.plot(times, shown, label=f"{label}: RMSE {rms:.3g}", zorder=2, **style[label])
    ax.set_yscale("log")
    ax.set_ylabel(error_label)
    ax.set_xlabel("t [s]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def loss_reduction_figure(
    cases: Mapping[str, Mapping[str, Sequence[float]]],
    path: Path,
    titles: Mapping[str, str] | None = None,
    bands: Mapping[str, Mapping[str, Sequence[float]]] | None = None,
) -> Path:
    """The paper's loss-reduction figure: one panel per case, one (log-scale) curve per method.

    ``cases``: case → method → loss per iteration; ``bands`` (Monte Carlo):
    case → method → std per iteration, drawn as mean ± 3 std.
    """
    fig = Figure(figsize=(5.0 * len(cases), 4.0))
    for k, (case, methods) in enumerate(cases.items()):
        ax = fig.add_subplot(1, len(cases), k + 1)
        for method, loss in methods.items():
            loss = np.asarray(loss, dtype=float)
            line = ax.plot(np.arange(loss.size), loss, label=method.upper())[0]
            if bands and case in bands and method in bands[case]:
                std = np.asarray(bands[case][method], dtype=float)
                ax.fill_between(
                    np.arange(loss.size), _positive(loss - 3 * std), loss + 3 * std, color=line.get_color(), alpha=0.2
                )
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("loss")
        ax.set_title((titles or {}).get(case, case))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    return _save(fig, path)


def run_title(experiment_name: str, optimizer: str, status: str, initial_rmse: float, final_rmse: float, unit) -> str:
    """``dubins_circle / ls: stalled, RMSE 0.06155 → 4.791e-09 m``: the title of a run's figures."""
    suffix = f" {unit}" if unit else ""
    return f"{experiment_name} / {optimizer}: {status}, RMSE {initial_rmse:.4g} → {final_rmse:.4g}{suffix}"


def write_figures(cfg, experiment, result, initial_gains, output_dir: Path) -> list[Path]:
    """A run's ``loss.png`` (loss, RMSE and gains per iteration) and ``tracking.png`` in ``output_dir``.

    The tracking plot is the noise-free loop (the plant, full state feedback)
    at the initial and the tuned gains, with the tracking error against time;
    with several trials, trial 0. The controller's gains are restored afterwards.
    """
    from .results import rmse_unit
    from .rollout import rollout

    unit = rmse_unit(experiment)
    rmse = result.rmse_history.detach().double().cpu().numpy()
    title = run_title(
        experiment.name, cfg.optimizer.name, result.status, float(rmse[0].mean()), float(rmse[-1].mean()), unit
    )
    controller = experiment.controller
    per_trial = experiment.options.per_trial
    loss = result.loss_history if per_trial else result.total_loss_history
    paths = [
        loss_curve(
            loss.detach().cpu().numpy(),
            Path(output_dir) / "loss.png",
            title=title,
            rmse_history=rmse if per_trial else rmse.mean(-1),
            unit=unit,
            gains_history=result.gains_history.detach().double().cpu().numpy(),
            gain_names=result.gain_names,
        )
    ]
    final = controller.gains_vector()
    runs = {}
    try:
        for label, gains in (("initial gains", initial_gains), ("tuned gains", result.final_gains)):
            controller.set_gains_vector(gains.to(final))
            trajectory = rollout(experiment.plant, controller, experiment.reference, experiment.x0, experiment.times)
            runs[label] = trajectory.states[0].detach().cpu().numpy()
    finally:
        controller.set_gains_vector(final)
    reference = trajectory.reference["state"][0].detach().cpu().numpy()
    index, _ = experiment.loss.weighted_indices(experiment.model.state_dim)
    names = list(experiment.model.state_names) or [f"x{i}" for i in range(experiment.model.state_dim)]
    units = list(getattr(experiment.model, "state_units", ()) or ())
    if len(units) == len(names):  # axis labels with units: "x [m]"
        names = [f"{name} [{unit}]" if unit else name for name, unit in zip(names, units, strict=True)]
    paths.append(
        tracking_plot(
            experiment.times.cpu().numpy(),
            reference,
            runs,
            index.tolist()[:3],
            names,
            Path(output_dir) / "tracking.png",
            title=title,
            error_label=f"tracking error [{unit}]" if unit else "tracking error",
        )
    )
    return paths
