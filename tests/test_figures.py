"""The run figures: titles an engineer reads, RMSE with its unit, gains, the reference under the runs."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from difftune_torch import figures


def test_the_title_names_experiment_optimizer_status_and_the_rmse_with_its_unit():
    title = figures.run_title("dubins_circle", "ls", "stalled", 0.061553, 4.791e-9, "m")
    assert title == "dubins_circle / ls: stalled, RMSE 0.06155 → 4.791e-09 m"
    assert figures.run_title("x", "gd", "converged", 1.0, 0.5, None).endswith("RMSE 1 → 0.5")


def test_the_loss_figure_has_loss_rmse_and_gains_panels(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: seen.append(fig) or path)
    loss = np.array([4.0, 1.0, 0.25])
    gains = np.array([[1.0, 2.0], [1.5, 2.5], [2.0, 3.0]])
    figures.loss_curve(
        loss,
        tmp_path / "l.png",
        "t",
        rmse_history=np.sqrt(loss),
        unit="m",
        gains_history=gains,
        gain_names=["k_p", "k_v"],
    )
    fig: Figure = seen[0]
    loss_ax, rmse_ax, gains_ax = fig.axes
    assert rmse_ax.get_ylabel() == "RMSE [m]"
    assert loss_ax.get_legend().get_texts()[0].get_text() == "4 → 0.25"
    assert [t.get_text() for t in gains_ax.get_legend().get_texts()] == ["k_p → 2", "k_v → 3"]


def test_the_tracking_plot_draws_the_reference_under_the_runs_and_an_error_panel(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: seen.append(fig) or path)
    t = np.linspace(0, 1, 50)
    reference = np.stack([np.cos(t), np.sin(t)], 1)
    runs = {"initial gains": reference + 0.1, "tuned gains": reference + 1e-3}
    figures.tracking_plot(t, reference, runs, [0, 1], ["x [m]", "y [m]"], tmp_path / "t.png", "t", "error [m]")
    plane, x_ax, y_ax, error_ax = seen[0].axes
    band, *paths = plane.get_lines()
    assert band.get_linewidth() > max(p.get_linewidth() for p in paths) and band.get_zorder() < paths[0].get_zorder()
    assert error_ax.get_ylabel() == "error [m]" and error_ax.get_yscale() == "log"
    errors = [line.get_ydata() for line in error_ax.get_lines()]
    assert np.allclose(errors[1], np.sqrt(2) * 1e-3)
