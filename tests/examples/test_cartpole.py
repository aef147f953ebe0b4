"""The worked examples: tuned from Python (LS and adaptive LM), from the CLI, and the copyable template."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from difftune_torch.checks import check_model, check_sensitivities
from examples import cartpole

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("method, iterations, drop", [("ls", 8, 0.5), ("alm", 8, 0.8)])
def test_cartpole_tunes_with_ls_and_adaptive_lm(method, iterations, drop):
    result, problem = cartpole.tune(method, iterations=iterations, duration=4.0)
    loss = result.total_loss_history
    assert result.status in ("max_iterations", "converged")
    assert loss[-1] < (1 - drop) * loss[0], loss
    assert (loss[1:] <= loss[:-1] * (1 + 1e-12)).all()  # both methods are monotone
    lower, upper = problem["controller"].bounds()
    assert ((result.final_gains >= lower) & (result.final_gains <= upper)).all()
    assert result.gain_names == ["k_p", "k_theta", "k_v", "k_omega"]


def test_cartpole_passes_the_model_check_and_the_fd_self_check():
    problem = cartpole.make_problem(duration=3.0)
    report = check_model(problem["model"], problem["controller"], problem["reference"], problem["x0"], 0.02)
    assert report.warnings == []
    p = problem
    check = check_sensitivities(p["model"], p["controller"], p["reference"], p["times"], p["x0"], p["loss"])
    assert check.passed, str(check)


def test_pendulum_is_a_complete_model_in_40_code_lines():
    from difftune_torch.loss import TrackingLoss
    from difftune_torch.optim import LineSearch
    from difftune_torch.trajectories import sample_times
    from difftune_torch.tuner import Tuner
    from examples.pendulum import Pendulum, PendulumPD, Swing

    code_lines = [line for line in (ROOT / "examples" / "pendulum.py").read_text().splitlines() if line.strip()]
    assert len(code_lines) <= 40
    times = sample_times(3.0, 0.01)
    model, controller = Pendulum(), PendulumPD()
    tuner = Tuner(
        model,
        controller,
        Swing()(times),
        times,
        torch.tensor([0.3, 0.0]),
        TrackingLoss([1.0, 0.0], 1e-4),
        LineSearch(controller.gain_param_groups()),
    )
    result = tuner.run(5)
    assert result.total_loss_history[-1] < 0.2 * result.total_loss_history[0]


def test_template_is_working_code(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "template"))
    import my_system

    from difftune_torch.loss import TrackingLoss
    from difftune_torch.optim import AdaptiveLevenbergMarquardt
    from difftune_torch.trajectories import sample_times
    from difftune_torch.tuner import Tuner

    times = sample_times(2.0, 0.01)
    model, controller = my_system.MySystem(), my_system.MyController()
    reference, x0 = my_system.MyReference()(times), torch.tensor([0.5, 0.0, 0.0, 0.0])
    loss = TrackingLoss([1.0, 1.0, 0.0, 0.0], 1e-4)
    assert check_model(model, controller, reference, x0, 0.01).warnings == []
    assert check_sensitivities(model, controller, reference, times, x0, loss, directions=2).passed
    controller.batch_gains(2)  # per-trial gains of shape (B, 2) broadcast in forward()
    tuner = Tuner(
        model, controller, reference, times, x0, loss, AdaptiveLevenbergMarquardt(controller.gain_param_groups())
    )
    result = tuner.run(4)
    assert (result.loss_history[-1] < 0.5 * result.loss_history[0]).all()


def test_template_preset_composes_and_runs(monkeypatch, tmp_path):
    from hydra import compose, initialize_config_dir

    from difftune_torch.config import register_configs
    from difftune_torch.runner import run_experiment

    monkeypatch.syspath_prepend(str(ROOT / "template"))
    register_configs()
    searchpath = f"hydra.searchpath=[file://{ROOT / 'template' / 'configs'}]"
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                searchpath,
                "experiment=my_experiment",
                "optimizer=ls",
                "plant=discrete",
                "iterations=2",
                "logging=minimal",
                "experiment.duration=1.0",
            ],
        )
    summary = run_experiment(cfg, tmp_path)
    assert summary["experiment"] == "my_experiment" and summary["iterations"] == 2
    assert summary["final_rmse"] < summary["initial_rmse"]
    assert set(summary["gains"]) == {"k_p", "k_d"} and len(summary["gains"]["k_p"]) == 2


def test_cartpole_from_the_command_line_with_a_user_preset(tmp_path):
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "difftune_torch",
        "hydra.searchpath=[file://examples/configs]",
        "experiment=cartpole",
        "optimizer=alm",
        "plant=discrete",
        "iterations=2",
        "experiment.duration=2.0",
        "logging=minimal",
        f"hydra.run.dir={out}",
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == "cartpole" and results["optimizer"] == "alm"
    assert results["final_rmse"] < results["initial_rmse"]
