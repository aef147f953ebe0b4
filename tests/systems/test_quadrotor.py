"""The quadrotor model and the SO(3) helpers it rests on."""

import pytest
import torch
from torch.func import jacfwd, jacrev, vmap

from difftune_torch.lie import cross, exp_coefficients, exp_so3, hat, orthogonality_error, vee
from difftune_torch.systems import Quadrotor
from difftune_torch.systems.quadrotor import join_state, split_state

DTYPE = torch.float64


def test_hat_vee_and_cross():
    gen = torch.Generator().manual_seed(0)
    w, v = torch.randn(7, 3, generator=gen), torch.randn(7, 3, generator=gen)
    W = hat(w)
    assert torch.allclose(W, -W.transpose(-1, -2))
    assert torch.equal(vee(W), w)
    assert torch.allclose((W @ v[..., None])[..., 0], torch.linalg.cross(w, v))
    assert torch.allclose(cross(w, v), torch.linalg.cross(w, v))
    assert torch.allclose(cross(w[0], v), torch.linalg.cross(w[0].expand(7, 3), v))  # broadcasting


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 1e-3, 0.5, 3.0])
def test_exp_matches_matrix_exponential(scale):
    w = scale * torch.tensor([0.3, -0.5, 0.8])
    R = exp_so3(w)
    assert torch.allclose(R, torch.linalg.matrix_exp(hat(w)), rtol=0, atol=1e-15)
    assert orthogonality_error(R) < 1e-14
    # both branches of the switch agree at the threshold
    a, b = exp_coefficients(torch.tensor([1e-6 * (1 - 1e-12), 1e-6 * (1 + 1e-12)]))
    assert torch.allclose(a[0], a[1], rtol=1e-15) and torch.allclose(b[0], b[1], rtol=1e-15)


def test_exp_jacobians_are_finite_at_zero():
    zero = torch.zeros(3)
    J = jacrev(exp_so3)(zero)
    assert torch.isfinite(J).all()
    assert torch.allclose(J.permute(2, 0, 1), hat(torch.eye(3)))  # d exp(w^)/dw_i at 0 = e_i^
    H = jacfwd(jacrev(exp_so3))(zero)
    assert torch.isfinite(H).all()
    # and the derivative agrees with the matrix exponential's near zero
    w = torch.tensor([1e-5, -2e-5, 3e-5])
    expected = jacrev(lambda w: torch.linalg.matrix_exp(hat(w)))(w)
    assert torch.allclose(jacrev(exp_so3)(w), expected, atol=1e-14)
    assert torch.isfinite(vmap(jacrev(exp_so3))(torch.zeros(4, 3))).all()


def test_state_layout():
    x = Quadrotor.hover_state()
    assert x.shape == (18,)
    p, v, omega, R = split_state(x)
    assert torch.equal(omega, torch.tensor([0.0, 0.0, 0.001]))
    assert torch.equal(R, torch.eye(3))
    assert torch.equal(join_state(p, v, omega, R), x)
    assert len(Quadrotor.state_names) == 18 and Quadrotor.state_names[9] == "R11"


def test_rhs_is_the_rigid_body_model():
    quad = Quadrotor()
    gen = torch.Generator().manual_seed(1)
    R = exp_so3(torch.randn(3, generator=gen))
    omega = torch.randn(3, generator=gen)
    x = join_state(torch.randn(3, generator=gen), torch.randn(3, generator=gen), omega, R)
    u = torch.tensor([30.0, 0.1, -0.2, 0.05])
    dx = quad.rhs(x, u)
    J = torch.diag(torch.tensor([0.0820, 0.0845, 0.1377]))
    assert torch.allclose(dx[:3], x[3:6])
    assert torch.allclose(dx[3:6], torch.tensor([0.0, 0.0, 9.81]) - 30.0 / 4.34 * R[:, 2])
    assert torch.allclose(dx[6:9], torch.linalg.solve(J, u[1:] - torch.linalg.cross(omega, J @ omega)))
    assert torch.allclose(dx[9:].reshape(3, 3), R @ hat(omega))
    # batched over leading dimensions
    xb, ub = x.expand(2, 4, 18), u.expand(2, 4, 4)
    assert torch.allclose(quad.rhs(xb, ub), dx.expand(2, 4, 18))
    assert torch.allclose(quad.step(xb, ub, 0.01), quad.step(x, u, 0.01).expand(2, 4, 18))


def test_step_is_euler_with_the_exponential_map_and_stays_on_so3():
    quad = Quadrotor()
    gen = torch.Generator().manual_seed(2)
    x = join_state(
        torch.randn(3, generator=gen), torch.randn(3, generator=gen), 3 * torch.randn(3, generator=gen), torch.eye(3)
    )
    u = torch.tensor([40.0, 0.3, -0.1, 0.2])
    dt = 0.0025
    nxt = quad.step(x, u, dt)
    euler = x + dt * quad.rhs(x, u)
    assert torch.allclose(nxt[:9], euler[:9])
    assert torch.allclose(nxt[9:].reshape(3, 3), torch.linalg.matrix_exp(dt * hat(x[6:9])), atol=1e-15)
    # 4000 steps of a fast spin keep R on SO(3)
    for _ in range(4000):
        x = quad.step(x, torch.tensor([42.0, 0.0, 0.0, 0.0]), torch.tensor(dt))
    assert orthogonality_error(x[9:].reshape(3, 3)) < 1e-12


def test_step_jacobians_are_finite_at_zero_rate():
    quad = Quadrotor()
    x = Quadrotor.hover_state(angular_velocity=(0.0, 0.0, 0.0))
    u = torch.tensor([42.0, 0.0, 0.0, 0.0])
    dfdx, dfdu = jacrev(quad.step, argnums=(0, 1))(x, u, torch.tensor(0.0025))
    assert torch.isfinite(dfdx).all() and torch.isfinite(dfdu).all()
    # ∂R_{k+1}/∂Ω at R = I, Ω = 0 is dt e_i^
    dR = dfdx[9:, 6:9].reshape(3, 3, 3).permute(2, 0, 1)
    assert torch.allclose(dR, 0.0025 * hat(torch.eye(3)))
    batched = vmap(jacrev(quad.step, argnums=(0, 1)), in_dims=(0, 0, None))(x.expand(3, 18), u.expand(3, 4), 0.0025)
    assert all(torch.isfinite(j).all() for j in batched)


def test_hover_is_an_equilibrium():
    quad = Quadrotor()
    x = Quadrotor.hover_state(angular_velocity=(0.0, 0.0, 0.0))
    u = torch.tensor([quad.mass * quad.gravity, 0.0, 0.0, 0.0])
    assert torch.allclose(quad.rhs(x, u), torch.zeros(18))
    assert torch.allclose(quad.step(x, u, 0.0025), x)


def test_invalid_parameters():
    with pytest.raises(ValueError):
        Quadrotor(mass=0.0)
    with pytest.raises(ValueError):
        Quadrotor(inertia=(1.0, 1.0))


def test_projected_plant_keeps_r_on_so3():
    from difftune_torch.controllers import GeometricController
    from difftune_torch.rollout import ODEPlant, Plant, rollout
    from difftune_torch.systems.quadrotor import SO3ProjectedPlant, orthonormalize_rotation
    from difftune_torch.trajectories import Figure8, sample_times

    gen = torch.Generator().manual_seed(4)
    R = exp_so3(torch.randn(5, 3, generator=gen)) + 1e-6 * torch.randn(5, 3, 3, generator=gen)
    x = join_state(torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5, 3), R)
    fixed = orthonormalize_rotation(x)
    assert orthogonality_error(fixed[:, 9:].unflatten(-1, (3, 3))).max() < 1e-10  # the error is squared
    twice = orthonormalize_rotation(x, iterations=2)
    assert orthogonality_error(twice[:, 9:].unflatten(-1, (3, 3))).max() < 1e-14
    assert torch.allclose(fixed[:, 9:], x[:, 9:], atol=1e-5)
    quad = Quadrotor()
    plant = SO3ProjectedPlant(ODEPlant(quad, "rk4"))
    assert isinstance(plant, Plant)
    times = sample_times(0.25, 0.0025)
    reference = Figure8()(times)
    gains = GeometricController(k_R=80.0, k_Omega=25.0)  # a fast attitude loop
    projected = rollout(plant, gains, reference, Quadrotor.hover_state(), times).states[0]
    plain = rollout(ODEPlant(quad, "rk4"), gains, reference, Quadrotor.hover_state(), times).states[0]
    assert orthogonality_error(projected[:, 9:].unflatten(-1, (3, 3))).max() < 1e-14
    assert torch.allclose(projected, plain, atol=1e-6)


@pytest.mark.parametrize("rate_scale", [0.0, 1e-6, 1.0, 30.0])
def test_hand_derived_step_jacobians_match_jacfwd(rate_scale):
    # rate 0 and 1e-6 exercise the Taylor branch of the right Jacobian, 30 rad/s the exact one
    quad = Quadrotor()
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(16, 18, generator=gen, dtype=torch.float64)
    x[:, 6:9] *= rate_scale
    x[:, 9:] = exp_so3(torch.randn(16, 3, generator=gen, dtype=torch.float64)).flatten(-2)
    u = torch.randn(16, 4, generator=gen, dtype=torch.float64) * 10
    dt = torch.full((16,), 0.0025, dtype=torch.float64)
    want = vmap(jacfwd(quad.step, argnums=(0, 1)))(x, u, dt)
    for got in (vmap(quad.step_jacobians)(x, u, dt), quad.step_jacobians(x, u, dt), quad.step_jacobians(x, u, 0.0025)):
        torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-13)
        torch.testing.assert_close(got[1], want[1], rtol=0, atol=1e-13)
