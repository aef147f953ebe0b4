import pytest
import torch

from difftune_torch.estimation import (
    EstimatedClosedLoop,
    ExtendedKalmanFilter,
    Manifold,
    NoiseStream,
    QuadrotorManifold,
    QuadrotorSensor,
    StateSensor,
    estimation_rmse,
)
from difftune_torch.lie import exp_so3, orthogonality_error
from difftune_torch.rollout import ODEPlant
from difftune_torch.systems.quadrotor import Quadrotor, join_state, split_state
from tests.dubins_setup import dubins_problem


def _quad_state(seed=0, batch=2):
    g = torch.Generator().manual_seed(seed)
    p, v, w = (torch.randn(batch, 3, generator=g, dtype=torch.float64) for _ in range(3))
    R = exp_so3(torch.randn(batch, 3, generator=g, dtype=torch.float64))
    return join_state(p, v, w, R)


def test_quadrotor_manifold_retract_local_inverse():
    M = QuadrotorManifold()
    x = _quad_state()
    delta = 1e-4 * torch.randn(2, 12, dtype=torch.float64)
    y = M.retract(x, delta)
    assert orthogonality_error(split_state(y)[3]).max() < 1e-12
    torch.testing.assert_close(M.local(x, y), delta, atol=1e-10, rtol=1e-5)
    big = torch.zeros(2, 12, dtype=torch.float64)
    big[:, 9:] = torch.tensor([0.3, -0.2, 0.5])
    torch.testing.assert_close(M.error(M.retract(x, big), x), big, atol=1e-10, rtol=0)


def _fd_jacobian(fn, d, eps=1e-6):
    cols = []
    for i in range(d):
        e = torch.zeros(d, dtype=torch.float64)
        e[i] = eps
        cols.append((fn(e) - fn(-e)) / (2 * eps))
    return torch.stack(cols, dim=-1)


def test_quadrotor_ekf_jacobians_match_finite_differences():
    quad, sensor, M = Quadrotor(), QuadrotorSensor(), QuadrotorManifold()
    ekf = ExtendedKalmanFilter(quad, sensor, 1e-3, 1e-3, M)
    x = _quad_state(1)
    u = torch.tensor([[40.0, 0.1, -0.2, 0.05], [45.0, 0.0, 0.3, -0.1]], dtype=torch.float64)
    dt = torch.tensor(0.0025, dtype=torch.float64)
    x_next = quad.step(x, u, dt)
    F = ekf.transition_jacobian(x, u, dt)
    H = ekf.measurement_jacobian(x, u)
    assert F.shape == (2, 12, 12) and H.shape == (2, 10, 12)
    F_fd = _fd_jacobian(lambda e: M.local(x_next, quad.step(M.retract(x, e.expand(2, 12)), u, dt)), 12)
    H_fd = _fd_jacobian(lambda e: sensor.measure(M.retract(x, e.expand(2, 12)), u), 12)
    torch.testing.assert_close(F, F_fd, atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(H, H_fd, atol=1e-7, rtol=1e-6)


def test_filter_validates_dimensions():
    quad = Quadrotor()
    with pytest.raises(ValueError, match="dimension 12"):
        ExtendedKalmanFilter(quad, QuadrotorSensor(), [1e-3] * 15, 1e-3, QuadrotorManifold())
    with pytest.raises(ValueError, match="manifold"):
        ExtendedKalmanFilter(quad, QuadrotorSensor(), 1e-3, 1e-3, Manifold(5))


def test_linear_kalman_update_matches_closed_form():
    # a vector-space EKF on a measured state is the textbook Kalman update
    model, controller, times, reference, x0, loss = dubins_problem()
    sensor = StateSensor([0, 1], [0.1, 0.2])
    ekf = ExtendedKalmanFilter(model, sensor, 1e-3, [0.3, 0.3, 0.1, 0.1, 0.1])
    x = torch.zeros(1, 5, dtype=torch.float64)
    P = ekf.initial_covariance(1, x)
    y = torch.tensor([[0.05, -0.1]], dtype=torch.float64)
    x_new, P_new, H = ekf.update(x, P, y, torch.zeros(1, 2, dtype=torch.float64))
    gain = 0.09 / (0.09 + torch.tensor([0.01, 0.04], dtype=torch.float64))
    torch.testing.assert_close(x_new[0, :2], gain * y[0])
    torch.testing.assert_close(P_new[0, :2, :2].diagonal(), 0.09 * (1 - gain))


def test_dubins_ekf_beats_raw_measurements():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.6)
    sensor = StateSensor([0, 1, 2, 3, 4], [0.02] * 5, angle_indices=(2,))
    ekf = ExtendedKalmanFilter(model, sensor, [1e-4, 1e-4, 1e-4, 1e-3, 1e-3], 1e-3)
    loop = EstimatedClosedLoop(ODEPlant(model), ekf, reference, times, x0, NoiseStream(0, 3))
    traj = loop(controller)
    assert traj.states.shape == traj.true_states.shape == (3, times.shape[0], 5)
    est = estimation_rmse(traj, ekf.manifold)
    assert (est[:, :2] < 0.5 * 0.02).all()  # position estimate much better than one measurement
    P = loop.last_covariances
    torch.testing.assert_close(P, P.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(P) > 0).all()
