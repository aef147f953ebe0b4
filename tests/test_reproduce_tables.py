"""The docs' paper tables are rendered from results/paper, never edited by hand."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _renderer():
    return _script("render_paper_tables")


def test_the_committed_tables_are_the_rendered_results():
    renderer = _renderer()
    differs = renderer.render_all(renderer.RESULTS, write=False)
    assert not differs, (
        f"{[str(p.relative_to(REPO)) for p in differs]} differ from results/paper: "
        f"run python scripts/render_paper_tables.py instead of editing the tables"
    )


def test_every_summary_number_has_a_results_file():
    renderer = _renderer()
    results = renderer.load_results()
    block = renderer.committed_block(renderer.DOC.read_text(), "summary")
    assert block is not None
    for case in renderer.CASES:
        for method in renderer.TABLE_ORDER:
            r = results[case].get(method)
            if r is None:
                continue
            assert renderer.fmt(r["final_rmse"]) in block, (case, method)


def test_a_missing_run_is_marked_not_run(tmp_path):
    renderer = _renderer()
    folder = tmp_path / "dubins_circle"
    folder.mkdir()
    run = {
        "final_rmse": 7.85e-5,
        "initial_rmse": 0.0615,
        "iterations": 45,
        "status": "stalled",
        "setup": {"iteration_budget": 100},
        "gains": {"k_p": 1.0, "k_v": 2.0, "k_psi": 3.0, "k_omega": 4.0},
    }
    (folder / "ls_paper.json").write_text(json.dumps(run))
    results = renderer.load_results(tmp_path)
    table = renderer.table1_block(results)
    row = next(line for line in table.splitlines() if line.startswith("| LS"))
    assert "7.85e-05, 45 it., stalled | -7.6 %" in row
    assert row.count("not run") == 2  # the two quadrotor cases


def test_the_committed_monte_carlo_tables_are_the_rendered_results():
    tables = _script("monte_carlo_tables")
    differs = tables.render_all(write=False)
    assert not differs, (
        f"{[str(p.relative_to(REPO)) for p in differs]} differ from results/paper_noisy and results/paper: "
        f"run python scripts/monte_carlo_tables.py instead of editing the tables"
    )


def _runner_file(loss: list[float], k_x: list[float], **extra) -> dict:
    gains = {"k_x": k_x, "k_v": [5.6] * 3, "k_R": [8.81] * 3, "k_Omega": [2.54] * 3}
    return {
        "trials": 3,
        "iterations": len(loss) - 1,
        "status": "max_iterations",
        "wall_time_s": 12.0,
        "loss_history": loss,
        "rmse_history": [0.3] * len(loss),
        "gains": gains,
        **extra,
    }


def test_the_monte_carlo_tables_read_the_runner_files(tmp_path):
    tables = _script("monte_carlo_tables")
    noisy, clean = tmp_path / "paper_noisy" / "quad_circle", tmp_path / "paper" / "quad_circle"
    noisy.mkdir(parents=True)
    clean.mkdir(parents=True)
    est = [3.0, 4.0, 0.0] + [0.0, 0.0, 1.0] + [2.0, 0.0, 0.0] + [0.0, 0.0, 0.5]
    noisy_run = _runner_file(
        [101.0, 52.0, 22.0],
        [16.0, 17.0, 18.0],
        loss_history_mean=[101.0, 52.0, 22.0],
        loss_history_std=[1.0, 2.0, 3.0],
        gains_mean={"k_x": [16.0, 17.0, 18.0], "k_v": [5.6] * 3, "k_R": [8.81] * 3, "k_Omega": [2.54] * 3},
        gains_std={"k_x": [0.1, 0.2, 0.3], "k_v": [0.0] * 3, "k_R": [0.0] * 3, "k_Omega": [0.0] * 3},
        true_rmse_history=[0.3, 0.2, 0.1],
        true_rmse_history_std=[0.01, 0.02, 0.03],
        estimation_rmse_final=est,
    )
    (noisy / "ls_paper.json").write_text(json.dumps(noisy_run))
    # the noise-free run is longer: the comparison stops at the noisy run's last iteration (2)
    (clean / "ls_paper.json").write_text(json.dumps(_runner_file([100.0, 50.0, 20.0, 10.0], [16.0] * 3)))
    runs = tables.load(tmp_path / "paper_noisy", tmp_path / "paper", earlier=None)
    assert set(runs) == {("circle", "ls")}
    run = runs[("circle", "ls")]
    gap, worst, last = tables.largest_gap(run)
    assert (worst, last) == (2, 2) and abs(gap - 0.1) < 1e-12  # |22 - 20| / 20
    assert run["ekf"] == {
        "position_m": 5.0,
        "velocity_m_s": 1.0,
        "angular_velocity_rad_s": 2.0,
        "attitude_rad": 0.5,
    }
    row = next(line for line in tables.gains_block(runs, "circle").splitlines() if line.startswith("| k_p"))
    assert row.startswith("| k_p (init. 16) | x | 16.00 ± 0.100 | 16.18 ± 0.001 |")
    assert "| LS (`ls_paper`) | 10.00 % (2 / 2) | 0.1000 ± 0.0300 / 0.3000 | not run | – |" in tables.gaps_block(runs)


@pytest.mark.slow
def test_the_noisy_path_of_the_one_command_writes_what_the_tables_read(tmp_path):
    # a tiny Monte Carlo through reproduce_paper.py (2 trials, 1 iteration, 0.3 s of the Dubins car)
    # and a noise-free run beside it; the tables' loader reads both without a key missing
    script = _script("reproduce_paper")
    common = ["--cases", "dubins_circle", "--methods", "lm_paper", "--iterations", "1", "--no-render"]
    common += ["--override", "experiment.duration=0.3", "--override", "logging.figures=false"]
    common += ["--results", str(tmp_path / "paper"), "--runs", str(tmp_path / "runs")]
    assert script.main(common) == 0
    assert script.main([*common, "--noisy", "--trials", "2"]) == 0
    noisy = json.loads((tmp_path / "paper_noisy" / "dubins_circle" / "lm_paper.json").read_text())
    assert noisy["preset"] == "dubins_circle_noisy" and noisy["trials"] == 2
    for key in ("loss_history_mean", "loss_history_std", "true_rmse_history", "true_rmse_history_std"):
        assert len(noisy[key]) == 2, key
    assert set(noisy["gains_mean"]) == {"k_p", "k_v", "k_psi", "k_omega"}
    assert len(noisy["estimation_rmse_final"]) == 5 and all(e > 0 for e in noisy["estimation_rmse_final"])
    clean = json.loads((tmp_path / "paper" / "dubins_circle" / "lm_paper.json").read_text())
    assert "estimation_rmse_final" not in clean and clean["trials"] == 1
