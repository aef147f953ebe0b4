"""Trials across processes: the shards, and torchrun with two processes against one process."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from difftune_torch import compose
from difftune_torch.distributed import shard_bounds, world_size
from difftune_torch.runner import run_experiment

from .distributed_jobs import TINY

ROOT = Path(__file__).resolve().parents[1]


def test_shards_are_contiguous_cover_every_trial_and_differ_by_at_most_one():
    for trials in (1, 2, 7, 100):
        for processes in range(1, min(trials, 5) + 1):
            bounds = [shard_bounds(trials, processes, i) for i in range(processes)]
            assert bounds[0][0] == 0 and bounds[-1][1] == trials
            assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:]))
            sizes = [stop - start for start, stop in bounds]
            assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)
    with pytest.raises(ValueError, match="trials"):
        shard_bounds(2, 3, 0)


def test_one_process_without_a_launcher_is_a_world_of_one():
    assert world_size() == 1


def _torchrun(*arguments: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *arguments]
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def _flat(gains: dict) -> list[float]:
    out = []
    for value in gains.values():
        while isinstance(value, list) and value and isinstance(value[0], list):
            value = [x for row in value for x in row]
        out += value if isinstance(value, list) else [value]
    return out


def _assert_same_run(two: dict, one: dict) -> None:
    assert two["processes"] == 2 and one["processes"] == 1
    assert two["iterations"] == one["iterations"] == 2
    assert max(abs(a - b) for a, b in zip(_flat(two["gains"]), _flat(one["gains"]))) <= 1e-10
    assert two["loss_history"] == pytest.approx(one["loss_history"], rel=1e-12)


def test_torchrun_with_two_processes_gives_the_one_process_runs_and_resumes(tmp_path):
    """Per-trial gains (run for 1 iteration, resumed to 2) and shared gains, 3 trials on 2 processes."""
    done = _torchrun(str(ROOT / "tests" / "distributed_jobs.py"), str(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    for name, per_trial in (("per_trial", "true"), ("shared", "false")):
        one = run_experiment(compose(*TINY, f"per_trial={per_trial}", "iterations=2"))
        _assert_same_run(json.loads((tmp_path / name / "results.json").read_text()), one)


@pytest.mark.slow
def test_the_command_line_under_torchrun_writes_one_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    done = _torchrun("-m", "difftune_torch", *TINY, "iterations=2", f"hydra.run.dir={run_dir}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("results:") == 1  # process 0 alone reports
    one = run_experiment(compose(*TINY, "iterations=2"))
    _assert_same_run(json.loads((run_dir / "results.json").read_text()), one)
    assert sorted(p.name for p in run_dir.iterdir()) == [".hydra", "app.log", "checkpoint.pt", "results.json"]


def test_the_processes_of_a_node_share_its_cores(monkeypatch):
    from difftune_torch.job import default_threads

    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert default_threads(8) == max(1, (os.cpu_count() or 1) // 2)
    assert default_threads(1) == 1
