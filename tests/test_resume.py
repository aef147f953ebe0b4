"""A run killed part-way and resumed ends with the same results as an uninterrupted one."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from difftune_torch import compose as make_cfg
from difftune_torch.checkpoint import CHECKPOINT_NAME, load_checkpoint
from difftune_torch.rollout import rollout
from difftune_torch.runner import run_experiment

REPO = Path(__file__).resolve().parent.parent
#: A short noisy Dubins problem: fresh sensor noise on the seen states at every evaluation.
NOISY = [
    "experiment.duration=1.0",
    "+experiment.estimator._target_=tests.test_resume.noisy_states",
    "+experiment.estimator.sigma=1e-3",
    "logging.figures=false",
    "logging.progress=false",
]


def noisy_states(sigma: float):
    """An estimator-hook factory for the tests: the plant's states plus Gaussian noise (torch RNG)."""

    def factory(experiment):
        def simulate(controller):
            run = rollout(experiment.plant, controller, experiment.reference, experiment.x0, experiment.times)
            noise = sigma * torch.randn(run.states.shape, dtype=run.states.dtype)
            noise[:, 0] = 0.0
            run.true_states, run.states = run.states, run.states + noise
            return run

        return simulate

    return factory


class Interrupt(RuntimeError):
    pass


def _kill_after(k: int):
    def callback(tuner, iteration):
        if iteration == k:
            raise Interrupt(f"simulated kill after iteration {k}")

    return callback


def _same(a: dict, b: dict) -> None:
    a, b = dict(a), dict(b)
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b


@pytest.mark.parametrize("optimizer, trials", [("gdm", 1), ("alm", 1), ("dbfgs", 2)])
def test_killed_and_resumed_run_matches_the_uninterrupted_one(tmp_path, optimizer, trials):
    # gdm: momentum buffers; alm: damping state and trial evaluations (noise draws inside a step);
    # dbfgs with 2 Monte Carlo trials: per-trial inverse Hessians and backtracking.
    overrides = [f"optimizer={optimizer}", "iterations=5", f"trials={trials}", *NOISY]
    reference = run_experiment(make_cfg(*overrides), tmp_path / "straight")
    assert reference["iterations"] == 5

    run_dir = tmp_path / "killed"
    with pytest.raises(Interrupt):
        run_experiment(make_cfg(*overrides), run_dir, callback=_kill_after(2))
    assert not (run_dir / "results.json").exists()
    assert (run_dir / CHECKPOINT_NAME).exists() and not (run_dir / (CHECKPOINT_NAME + ".tmp")).exists()
    resumed = run_experiment(make_cfg(*overrides, "resume=true"), run_dir)
    _same(resumed, reference)
    assert json.loads((run_dir / "results.json").read_text())["final_rmse"] == reference["final_rmse"]


def test_the_ekf_preset_resumes_exactly_with_its_own_noise_stream(tmp_path):
    # dubins_circle_noisy: an EKF in the loop whose NoiseStream has its own generators (not torch's RNG).
    overrides = [
        "experiment=dubins_circle_noisy",
        "optimizer=lm",
        "iterations=3",
        "experiment.duration=1.0",
        "logging.figures=false",
        "logging.progress=false",
    ]
    reference = run_experiment(make_cfg(*overrides), tmp_path / "straight")
    assert "final_true_rmse" in reference and len(reference["true_rmse_history"]) == 4
    # the filter's error against the truth, per state (x, y, ψ, v, ω): below the sensors' σ of 0.01
    estimated = reference["estimation_rmse_final"]
    assert len(estimated) == 5 and all(0.0 < e < 0.01 for e in estimated), estimated
    with pytest.raises(Interrupt):
        run_experiment(make_cfg(*overrides), tmp_path / "killed", callback=_kill_after(1))
    _same(run_experiment(make_cfg(*overrides, "resume=true"), tmp_path / "killed"), reference)


def test_resuming_a_finished_run_returns_its_results_and_can_extend_it(tmp_path):
    overrides = ["optimizer=ls", "iterations=2", *NOISY]
    first = run_experiment(make_cfg(*overrides), tmp_path)
    again = run_experiment(make_cfg(*overrides, "resume=true"), tmp_path)
    _same(again, first)
    longer = run_experiment(make_cfg("optimizer=ls", "iterations=4", *NOISY, "resume=true"), tmp_path)
    straight = run_experiment(make_cfg("optimizer=ls", "iterations=4", *NOISY), tmp_path / "straight")
    _same(longer, straight)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("stop", [["iterations=2"], ["iterations=20", "rtol=0.5"]], ids=["budget", "converged"])
def test_resuming_an_ended_run_with_the_same_config_changes_nothing(tmp_path, stop, caplog):
    """No iteration, no file written or added (results.json, events, checkpoint, figures byte for byte),
    and a line that says the run had ended and how to extend it."""
    overrides = ["optimizer=ls", *stop, "experiment.duration=1.0", "logging.progress=false"]
    first = run_experiment(make_cfg(*overrides), tmp_path)
    assert first["status"] in ("max_iterations", "converged")
    before = _files(tmp_path)
    with caplog.at_level("INFO", logger="difftune_torch.runner"):
        again = run_experiment(make_cfg(*overrides, "resume=true"), tmp_path)
    assert again == json.loads(before["results.json"])
    assert _files(tmp_path) == before
    assert f"had ended at iteration {first['iterations']} (status {first['status']})" in caplog.text
    assert "resume=true iterations=" in caplog.text
    longer = run_experiment(
        make_cfg(*[o for o in overrides if "iterations" not in o], "iterations=25", "resume=true"), tmp_path
    )
    assert longer["iterations"] > first["iterations"]


def test_resume_refuses_a_checkpoint_of_another_configuration(tmp_path):
    run_experiment(make_cfg("iterations=1", *NOISY), tmp_path)
    with pytest.raises(ValueError, match=r"config error at 'resume'.*experiment\.dt"):
        run_experiment(make_cfg("iterations=1", "experiment.dt=0.02", *NOISY, "resume=true"), tmp_path)
    with pytest.raises(ValueError, match="config error at 'resume'"):
        load_checkpoint(tmp_path / CHECKPOINT_NAME, make_cfg("iterations=1", "optimizer=lm", *NOISY))


def test_resume_without_a_checkpoint_starts_afresh(tmp_path):
    summary = run_experiment(make_cfg("iterations=1", *NOISY, "resume=true"), tmp_path)
    assert summary["iterations"] == 1


def test_jobs_leave_no_global_state_behind(tmp_path):
    torch.manual_seed(123)
    random.seed(123)
    np.random.seed(123)
    expected = (torch.rand(1).item(), random.random(), np.random.rand())
    torch.manual_seed(123)
    random.seed(123)
    np.random.seed(123)
    threads = torch.get_num_threads()
    first = run_experiment(make_cfg("iterations=2", "threads=2", *NOISY))
    second = run_experiment(make_cfg("iterations=2", *NOISY))  # same seed: the same noise, the same result
    assert torch.get_num_threads() == threads
    assert (torch.rand(1).item(), random.random(), np.random.rand()) == expected
    _same(first, second)
    other_seed = run_experiment(make_cfg("iterations=2", "seed=1", *NOISY))
    assert other_seed["final_rmse"] != first["final_rmse"]


@pytest.mark.slow
def test_a_real_kill_of_the_process_resumes_to_the_same_result(tmp_path):
    # Two interpreter starts and a SIGKILL mid-run (~30 s on a loaded machine): behind -m slow.
    overrides = ["optimizer=gdm", "iterations=15", *NOISY]
    run_dir = tmp_path / "killed"
    command = [sys.executable, "-m", "difftune_torch", *overrides, f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    checkpoint = run_dir / CHECKPOINT_NAME
    deadline = time.monotonic() + 120
    done = None
    while time.monotonic() < deadline and process.poll() is None:
        if checkpoint.exists():
            try:
                done = torch.load(checkpoint, weights_only=False)["tuner"]["history"]["loss"]
            except Exception:  # pragma: no cover - os.replace makes a partial read impossible
                done = None
            if done is not None and len(done) >= 3:
                break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    if not (run_dir / "results.json").exists():
        assert done is not None and 3 <= len(done) <= 16, "the run was not killed part-way"
    resumed = subprocess.run(command + ["resume=true"], cwd=REPO, env=env, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    straight = run_experiment(make_cfg(*overrides), tmp_path / "straight")
    _same(json.loads((run_dir / "results.json").read_text()), json.loads(json.dumps(straight)))
