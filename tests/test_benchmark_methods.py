"""The benchmark checks itself (``python -m benchmarks.run --check``), here on a simulated second device.

The check asserts that the peers compute our g and G (so that their times compare like
with like: (3) equals ours with the model's step, (5) ours with the plant's integrator),
that every method keeps its outputs on ``--device``, and that the device's rollout, L, g
and G equal the CPU's (on the simulated device, whose arithmetic is the CPU's: exactly).
It runs as a subprocess, as a user runs it; tests import nothing from ``benchmarks``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

ON_SIMULATED_DEVICE = """
import runpy, sys
from tests.simulated_device import SIMULATED, SimulatedDevice
sys.argv = ["benchmarks.run", "--check", "--device", SIMULATED.type, "--systems", *sys.argv[1:]]
with SimulatedDevice():
    runpy.run_module("benchmarks.run", run_name="__main__")
"""


@pytest.mark.parametrize(
    "systems",
    [
        pytest.param(("dubins",), id="dubins"),
        pytest.param(("dubins", "quadrotor"), id="both", marks=pytest.mark.slow),  # minutes on the simulated device
    ],
)
def test_the_benchmarks_self_check_passes_on_another_device(systems):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", ON_SIMULATED_DEVICE, *systems],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    log = done.stderr
    assert done.returncode == 0, log[-4000:]
    assert log.rstrip().endswith("check passed")
    for system in systems:
        assert f"{system} per_step_jacobians: relative difference from ours" in log
        assert f"{system} jacfwd: relative difference from ours (model_step=plant)" in log
        for method in (
            "rollout",
            "tuning_iteration",
            "per_step_jacobians",
            "backprop",
            "jacfwd",
            "adjoint",
            "sensitivities_only",
        ):
            assert f"{system} {method} on meta: outputs on ['meta']" in log
        assert (
            f"{system} meta against the CPU: {{'device': 'meta', 'max_abs_state': 0.0, 'rel_loss': 0.0, "
            "'rel_grad': 0.0, 'rel_gram': 0.0}" in log
        )
    assert log.count("**met**") == len(systems)
