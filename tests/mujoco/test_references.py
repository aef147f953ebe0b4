"""References in a MuJoCo model's state layout."""

import math

import pytest
import torch

from difftune_torch import sample_times
from difftune_torch.mujoco import JointSines, MuJoCoSystem, QuadrotorReferenceInMuJoCo
from difftune_torch.trajectories import Circle3D


def test_joint_sines_one_per_actuated_joint_inside_the_joint_ranges(tmp_path):
    path = tmp_path / "limited.xml"
    path.write_text(
        "<mujoco><compiler angle='radian'/><worldbody>"
        "<body><joint name='a' axis='0 1 0' range='-0.2 1' limited='true'/><geom size='.1'/>"
        "<body pos='.5 0 0'><joint name='b' axis='0 1 0'/><geom size='.1'/></body></body></worldbody>"
        "<actuator><motor joint='b'/><motor joint='a'/></actuator></mujoco>"
    )
    system = MuJoCoSystem(str(path))
    reference = JointSines(system, amplitude=0.5, frequency=0.25)
    assert reference.amplitudes == [0.1, 0.5]  # half the room to the nearer limit of joint a
    times = sample_times(2.0, 0.01)
    samples = reference(times)
    t = times[37]
    expected = [0.1 * math.sin(2 * math.pi * 0.25 * t), 0.5 * math.sin(2 * math.pi * 0.375 * t)]
    assert samples["q_d"][37].tolist() == pytest.approx(expected)
    torch.testing.assert_close(samples["state"][:, :2], samples["q_d"])
    torch.testing.assert_close(samples["state"][:, 2:], samples["qd_d"])


def test_the_quadrotor_reference_state_is_the_controllers_flipped():
    system = MuJoCoSystem("quadrotor.xml")
    times = sample_times(1.0, 0.01)
    samples = QuadrotorReferenceInMuJoCo(system, Circle3D())(times)
    flip = torch.tensor([1.0, -1.0, -1.0])
    torch.testing.assert_close(samples["state"][:, :3], flip * samples["p_d"])
    torch.testing.assert_close(samples["state"][:, 7:10], flip * samples["v_d"])
    assert samples["state"][:, 3:7].tolist() == [[1.0, 0.0, 0.0, 0.0]] * 101
