"""The real entry points as subprocesses: outputs of a run, error messages, sweeps with launchers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHORT = ["experiment.duration=1.0", "logging.progress=false"]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"}


def _run(args: list[str], tmp_path: Path, console_script: bool = False) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("difftune")
    command = [str(script)] if console_script else [sys.executable, "-m", "difftune_torch"]
    return subprocess.run(command + args, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)


def _scalars(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir))
    events.Reload()
    return events


@pytest.mark.skipif(shutil.which("difftune", path=str(Path(sys.executable).parent)) is None,
                    reason="the difftune console script is not installed")
def test_a_run_through_the_console_script_writes_results_events_and_figures(tmp_path):
    run_dir = tmp_path / "run"
    done = _run(["optimizer=lm", "iterations=3", *SHORT, f"hydra.run.dir={run_dir}"], tmp_path, console_script=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "dubins_circle / lm: 3 iterations" in done.stdout
    results = json.loads((run_dir / "results.json").read_text())
    for key in ("experiment", "optimizer", "iterations", "initial_rmse", "final_rmse", "rmse_history", "loss_history",
                "initial_gains", "gains", "wall_time_s", "status"):
        assert key in results
    assert results["optimizer"] == "lm" and results["iterations"] == 3
    assert set(results["gains"]) == {"k_p", "k_v", "k_psi", "k_omega"}
    assert (run_dir / "loss.png").stat().st_size > 1000 and (run_dir / "tracking.png").stat().st_size > 1000
    assert (run_dir / "checkpoint.pt").exists() and (run_dir / ".hydra" / "config.yaml").exists()
    assert not list(tmp_path.glob("outputs"))  # nothing in the working directory
    events = _scalars(run_dir)
    tags = set(events.Tags()["scalars"])
    expected = {"tracking/loss", "tracking/rmse", "gains/k_p", "gains/k_v", "gains/k_psi", "gains/k_omega",
                "optimizer/damping", "reduction/predicted", "reduction/actual", "steps/accepted",
                "steps/accepted_total", "steps/rejected_total"}
    assert expected <= tags, expected - tags
    rmse = events.Scalars("tracking/rmse")
    assert [e.step for e in rmse] == [0, 1, 2, 3]
    assert rmse[-1].value == pytest.approx(results["final_rmse"], rel=1e-6)
    assert events.Scalars("optimizer/damping")[0].value == pytest.approx(0.01)


def test_monte_carlo_run_logs_spread_and_draws_the_band(tmp_path):
    from difftune_torch.experiment import run_experiment

    from difftune_torch import compose as make_cfg

    cfg = make_cfg("optimizer=gd", "iterations=2", "trials=3", *SHORT, "+experiment.estimator.sigma=1e-3",
                   "+experiment.estimator._target_=tests.test_resume.noisy_states")
    results = run_experiment(cfg, tmp_path)
    for key in ("loss_history_mean", "loss_history_std", "gains_mean", "gains_std"):
        assert key in results
    assert len(results["gains"]["k_p"]) == 3 and results["loss_history_std"][-1] > 0
    assert json.loads((tmp_path / "results.json").read_text())["trials"] == 3
    tags = set(_scalars(tmp_path).Tags()["scalars"])
    assert {"tracking/loss_std", "tracking/rmse_std", "optimizer/lr"} <= tags
    assert (tmp_path / "loss.png").exists() and (tmp_path / "tracking.png").exists()


def test_a_wrong_value_on_the_command_line_fails_naming_the_key(tmp_path):
    done = _run(["iterations=lots", f"hydra.run.dir={tmp_path / 'bad'}"], tmp_path)
    assert done.returncode != 0
    assert "full_key: iterations" in done.stderr  # (an unknown optimizer name: tests/test_config.py)
    assert not (tmp_path / "bad" / "results.json").exists()


def _sweep(tmp_path: Path, launcher: list[str]) -> list[dict]:
    sweep_dir = tmp_path / "sweep"
    done = _run(["-m", "optimizer=gd,ls", "iterations=1", *SHORT, "logging=minimal", *launcher,
                 f"hydra.sweep.dir={sweep_dir}"], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    found = sorted(sweep_dir.glob("*/results.json"))
    assert [p.parent.name for p in found] == ["0_dubins_circle_gd", "1_dubins_circle_ls"]
    return [json.loads(p.read_text()) for p in found]


def test_a_sweep_with_the_basic_launcher(tmp_path):
    gd, ls = _sweep(tmp_path, [])
    assert (gd["optimizer"], ls["optimizer"]) == ("gd", "ls")


def test_a_two_job_sweep_with_the_joblib_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    gd, ls = _sweep(tmp_path, ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])
    assert gd["iterations"] == ls["iterations"] == 1


@pytest.mark.slow
def test_a_sweep_with_the_submitit_local_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    gd, ls = _sweep(tmp_path, ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5"])
    assert gd["final_rmse"] < gd["initial_rmse"]
