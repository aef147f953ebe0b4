import math

import pytest
import torch

from difftune_torch.estimation import DubinsSensor, NoiseStream, QuadrotorSensor, StateSensor, wrap_angle
from difftune_torch.lie import exp_so3
from difftune_torch.systems.quadrotor import join_state


def test_quadrotor_sensor_appendix_values_and_measurement():
    sensor = QuadrotorSensor()
    std = sensor.std
    assert std[:3].tolist() == [0.014] * 3
    assert std[3:6].tolist() == [0.02] * 3
    assert std[6:9].tolist() == [1.4e-3] * 3
    assert std[9].item() == 1.7e-3
    yaw = 0.3
    R = exp_so3(torch.tensor([0.0, 0.0, yaw], dtype=torch.float64))
    x = join_state(
        torch.tensor([1.0, 2.0, 3.0]).double(), torch.zeros(3).double(), torch.tensor([0.1, 0.2, 0.3]).double(), R
    )
    u = torch.tensor([4.34 * 9.81, 0.0, 0.0, 0.0], dtype=torch.float64)
    y = sensor.measure(x, u)
    assert y.shape == (10,)
    torch.testing.assert_close(y[:3], x[:3])
    torch.testing.assert_close(y[3:6], torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0)  # hover
    torch.testing.assert_close(y[6:9], x[6:9])
    assert y[9].item() == pytest.approx(yaw)


def test_yaw_innovation_wraps():
    sensor = QuadrotorSensor()
    y = torch.zeros(10, dtype=torch.float64)
    y_hat = torch.zeros(10, dtype=torch.float64)
    y[9], y_hat[9] = math.pi - 0.01, -math.pi + 0.01
    assert sensor.residual(y, y_hat)[9].item() == pytest.approx(-0.02)
    assert wrap_angle(torch.tensor(3 * math.pi)).abs().item() == pytest.approx(math.pi)


def test_state_sensor_validates():
    with pytest.raises(ValueError, match="standard deviations"):
        StateSensor([0, 1], [0.1])
    with pytest.raises(ValueError, match="std must be finite"):
        StateSensor([0], [0.0])
    assert DubinsSensor().dim == 5


def test_noise_stream_reproducible_and_fresh():
    a, b = NoiseStream(3, 4), NoiseStream(3, 4)
    first = a.draw((50, 2))
    assert first.shape == (4, 50, 2)
    torch.testing.assert_close(first, b.draw((50, 2)))
    second = a.draw((50, 2))
    assert not torch.equal(first, second)  # each rollout a new experiment
    assert not torch.equal(first[0], first[1])  # each trial its own stream
    assert not torch.equal(NoiseStream(4, 4).draw((50, 2)), first)


def test_noise_stream_trial_independent_of_batch_size():
    batch = NoiseStream(11, 5).draw((20, 3))
    for i in range(5):
        alone = NoiseStream(11, 1, trial_offset=i).draw((20, 3))
        torch.testing.assert_close(alone[0], batch[i])


def test_noise_stream_resume_from_state():
    stream = NoiseStream(5, 2)
    stream.draw((3,))
    state = stream.state_dict()
    expected = stream.draw((3,))
    resumed = NoiseStream(5, 2)
    resumed.load_state_dict(state)
    torch.testing.assert_close(resumed.draw((3,)), expected)
    with pytest.raises(ValueError, match="checkpoint"):
        NoiseStream(6, 2).set_state(state)


def test_noise_statistics():
    eps = NoiseStream(0, 8).draw((4000, 10))
    assert abs(eps.mean().item()) < 0.01
    assert eps.std().item() == pytest.approx(1.0, abs=0.01)
