"""The MuJoCo tuning runs of the docs, end to end through the runner's builder (slow)."""

from pathlib import Path

import pytest
import torch

from difftune_torch import build_tuner, compose

USER_ARM = Path(__file__).parent / "data" / "user_arm.xml"

pytestmark = pytest.mark.slow


def tuned(*overrides, iterations):
    _, tuner = build_tuner(compose(*overrides))
    result = tuner.run(iterations)
    assert torch.isfinite(result.loss_history).all(), "a diverged iterate was accepted"
    return result.rmse_history[0].item(), result.rmse_history[-1].item()


# The docs' table of tuned arms ("What it measured") is of runs without a kept delay margin (delay_margin=0).
@pytest.mark.parametrize("optimizer", ["gn", "alm"])
def test_the_arm_tunes_from_over_0_3_rad_to_under_0_02_rad(optimizer):
    first, last = tuned("experiment=mujoco_arm", f"optimizer={optimizer}", "delay_margin=0", iterations=30)
    assert first >= 0.3 and last <= 0.02, (first, last)


def test_a_users_arm_by_path_tunes_to_a_fifth_of_its_initial_rmse():
    overrides = ("experiment=mujoco_arm", f"experiment.mujoco.xml={USER_ARM}", "optimizer=alm", "delay_margin=0")
    first, last = tuned(*overrides, iterations=30)
    assert last <= 0.2 * first, (first, last)


def test_the_arm_keeping_a_delay_margin_tunes_to_under_0_1_rad():
    first, last = tuned("experiment=mujoco_arm", "optimizer=alm", iterations=30)
    assert first >= 0.3 and last <= 0.1, (first, last)


def test_the_quadrotor_tunes_to_half_its_initial_rmse():
    first, last = tuned("experiment=mujoco_quadrotor", "optimizer=alm", iterations=20)
    assert last <= 0.5 * first, (first, last)
