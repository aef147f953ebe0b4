"""The geometric controller: hover, structure, batching, and the analytic Ṙc, R̈c along a flown trajectory."""

import pytest
import torch
from torch.func import jacrev, vmap
from torchdiffeq import odeint

from difftune_torch.controllers import GeometricController
from difftune_torch.lie import exp_so3, hat, orthogonality_error, vee
from difftune_torch.systems import Quadrotor
from difftune_torch.trajectories import Circle3D, Figure8

DTYPE = torch.float64


def _ref_at(reference, t):
    return {k: v[0] for k, v in reference.sample(torch.as_tensor([t], dtype=DTYPE)).items()}


def test_gains_are_named_per_axis_with_the_paper_defaults():
    c = GeometricController()
    assert c.num_gains == 12
    assert c.gain_names()[:4] == ["k_x[0]", "k_x[1]", "k_x[2]", "k_v[0]"]
    assert c.gain_names()[-1] == "k_Omega[2]"
    theta = c.gains_vector()
    assert torch.allclose(theta, torch.tensor([16.0] * 3 + [5.6] * 3 + [8.81] * 3 + [2.54] * 3))
    lower, _ = c.bounds()
    assert torch.all(lower == 0.5)
    c2 = GeometricController(k_x=(1.0, 2.0, 3.0))
    assert c2.k_x.tolist() == [1.0, 2.0, 3.0]


def test_hover_at_rest_needs_weight_and_no_moment():
    quad = Quadrotor()
    c = GeometricController.for_system(quad)
    x = Quadrotor.hover_state(position=(1.0, -2.0, 0.5), angular_velocity=(0.0, 0.0, 0.0))
    ref = {k: torch.zeros(3) for k in ("v_d", "a_d", "j_d", "s_d", "b1d_dot", "b1d_ddot")}
    ref["p_d"] = torch.tensor([1.0, -2.0, 0.5])
    ref["b1d"] = torch.tensor([1.0, 0.0, 0.0])
    u = c(x, ref)
    assert torch.allclose(u, torch.tensor([quad.mass * quad.gravity, 0.0, 0.0, 0.0]), atol=1e-12)
    assert torch.allclose(quad.rhs(x, u), torch.zeros(18), atol=1e-12)


def test_errors_vanish_on_the_commanded_attitude():
    c = GeometricController()
    ref = _ref_at(Figure8(), 0.7)
    x = Quadrotor.hover_state()
    out = c.evaluate(x, ref)
    Rc = out["Rc"]
    assert orthogonality_error(Rc) < 1e-12 and torch.det(Rc) > 0
    # Rc depends on p, v and the reference only: flying on it zeroes e_R
    x_on = torch.cat([x[:9], Rc.flatten()])
    out_on = c.evaluate(x_on, ref)
    assert torch.allclose(out_on["Rc"], Rc, atol=1e-14)
    assert out_on["e_R"].abs().max() < 1e-12
    assert torch.allclose(out_on["e_Omega"], x_on[6:9] - out_on["Omega_c"], atol=1e-14)
    # a small attitude error about body axis i shows up in e_R[i]
    tilted = Rc @ exp_so3(torch.tensor([0.0, 1e-4, 0.0]))
    e_R = c.evaluate(torch.cat([x[:9], tilted.flatten()]), ref)["e_R"]
    assert torch.allclose(e_R, torch.tensor([0.0, 1e-4, 0.0]), atol=1e-10)


def test_thrust_direction_follows_A():
    c = GeometricController()
    ref = _ref_at(Circle3D(), 1.3)
    x = Quadrotor.hover_state()
    out = c.evaluate(x, ref)
    b3c = out["Rc"][:, 2]
    assert torch.allclose(b3c, -out["A"] / out["A"].norm(), atol=1e-14)
    assert torch.allclose(out["f"], -out["A"] @ torch.tensor([0.0, 0.0, 1.0]))


def test_batched_states_gains_and_vmap_agree_with_single_samples():
    c = GeometricController()
    reference = Figure8()
    t = torch.linspace(0.0, 2.0, 5)
    ref = reference.sample(t)
    gen = torch.Generator().manual_seed(3)
    x = Quadrotor.hover_state().expand(5, 18).clone()
    x[:, :9] += 0.1 * torch.randn(5, 9, generator=gen)
    x[:, 9:] = (exp_so3(0.3 * torch.randn(5, 3, generator=gen))).flatten(-2)
    single = torch.stack([c(x[i], {k: v[i] for k, v in ref.items()}) for i in range(5)])
    assert torch.allclose(c(x, ref), single, atol=1e-12)
    theta = c.gains_vector()
    assert torch.allclose(vmap(lambda xi, ri: c.control_with_gains(xi, ri, theta))(x, ref), single, atol=1e-12)
    # per-trial gains (B, 3)
    cb = GeometricController()
    cb.batch_gains(5)
    thetas = theta + 0.5 * torch.rand(5, 12, generator=gen)
    cb.set_gains_vector(thetas)
    per_trial = torch.stack(
        [c.control_with_gains(x[i], {k: v[i] for k, v in ref.items()}, thetas[i]) for i in range(5)]
    )
    assert torch.allclose(cb(x, ref), per_trial, atol=1e-12)
    # Jacobians are finite at the paper's initial state
    ref0 = {k: v[0] for k, v in ref.items()}
    jx, jt = jacrev(c.control_with_gains, argnums=(0, 2))(Quadrotor.hover_state(), ref0, theta)
    assert torch.isfinite(jx).all() and torch.isfinite(jt).all()


@pytest.mark.parametrize("reference", [Circle3D(), Figure8()], ids=["circle", "figure8"])
def test_commanded_attitude_derivatives_match_time_differences(reference):
    """Along the continuous closed loop (control not held), Ṙc = d Rc/dt and R̈c = d² Rc/dt².

    This checks the whole chain Ȧ (through the acceleration the thrust implies), Ä (through
    ḟ and R Ω^ e3), the derivatives of the normalisations and cross products, Ωc and Ω̇c.
    """
    quad = Quadrotor()
    c = GeometricController.for_system(quad)
    x0 = Quadrotor.hover_state()

    def closed_loop(t, x):
        return quad.rhs(x, c(x, _ref_at(reference, t)))

    h = 1e-4
    centre = 0.3
    times = torch.tensor([0.0, centre - 2 * h, centre - h, centre, centre + h, centre + 2 * h])
    with torch.no_grad():
        xs = odeint(closed_loop, x0, times, method="dopri5", rtol=1e-13, atol=1e-13)
        outs = [c.evaluate(xs[i], _ref_at(reference, times[i])) for i in range(1, 6)]
    Rc = torch.stack([o["Rc"] for o in outs])
    A = torch.stack([o["A"] for o in outs])
    mid = outs[2]
    dA_fd = (A[3] - A[1]) / (2 * h)
    ddA_fd = (A[3] - 2 * A[2] + A[1]) / h**2
    assert torch.allclose(mid["dA"], dA_fd, rtol=0, atol=1e-6 * mid["dA"].norm())
    assert torch.allclose(mid["ddA"], ddA_fd, rtol=0, atol=1e-4 * mid["ddA"].norm())
    dRc_fd = (Rc[3] - Rc[1]) / (2 * h)
    ddRc_fd = (Rc[3] - 2 * Rc[2] + Rc[1]) / h**2
    assert torch.allclose(mid["dRc"], dRc_fd, rtol=0, atol=1e-6 * mid["dRc"].norm())
    assert torch.allclose(mid["ddRc"], ddRc_fd, rtol=0, atol=1e-4 * mid["ddRc"].norm())
    omega_c_fd = vee(Rc[2].T @ dRc_fd)
    assert torch.allclose(mid["Omega_c"], omega_c_fd, rtol=0, atol=1e-6 * mid["Omega_c"].norm())
    # Ω̇c against the time difference of Ωc (fourth-order stencil)
    omega = torch.stack([o["Omega_c"] for o in outs])
    domega_fd = (-omega[4] + 8 * omega[3] - 8 * omega[1] + omega[0]) / (12 * h)
    assert torch.allclose(mid["dOmega_c"], domega_fd, rtol=0, atol=1e-6 * mid["dOmega_c"].norm())
    # consistency of the definitions: Ṙc = Rc Ωc^
    assert torch.allclose(mid["dRc"], mid["Rc"] @ hat(mid["Omega_c"]), atol=1e-12)


def _random_samples(count, seed, rate_scale=1.0):
    """States with random attitudes and rates, reference samples of the figure 8 at random times."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(count, 18, generator=gen, dtype=DTYPE) * 0.5
    x[:, 6:9] *= rate_scale
    x[:, 9:] = exp_so3(torch.randn(count, 3, generator=gen, dtype=DTYPE)).flatten(-2)
    times = torch.rand(count, generator=gen, dtype=DTYPE) * 6.0
    return x, Figure8().sample(times)


@pytest.mark.parametrize("rate_scale", [0.0, 1.0, 20.0])
def test_forward_mode_jacobians_match_torch_func(rate_scale):
    from difftune_torch.controllers.base import Controller

    c = GeometricController(k_x=(16.0, 14.0, 12.0), k_v=(5.6, 5.0, 6.0), k_R=(8.81, 7.0, 9.0), k_Omega=(2.54, 3.0, 2.0))
    x, ref = _random_samples(16, seed=5, rate_scale=rate_scale)
    x[0] = Quadrotor.hover_state(dtype=DTYPE)  # the paper's start: Ω = (0, 0, 0.001), R = I
    theta = c.gains_vector() * (1.0 + 0.1 * torch.arange(16, dtype=DTYPE)[:, None])  # per-sample gains
    want = vmap(lambda x, r, t: Controller.control_jacobians(c, x, r, t))(x, ref, theta)
    assert torch.equal(want[0], c.control_with_gains(x, ref, theta))
    for got in (vmap(c.forward_mode_jacobians)(x, ref, theta), c.forward_mode_jacobians(x, ref, theta)):
        for mine, auto in zip(got, want):
            assert mine.shape == auto.shape
            assert (mine - auto).abs().max() <= 1e-12 * auto.abs().max()


def test_forward_mode_jacobians_match_central_differences():
    c = GeometricController()
    x, ref = _random_samples(1, seed=6)
    x, ref = x[0], {k: v[0] for k, v in ref.items()}
    theta = c.gains_vector()
    u, du_dx, du_dtheta = c.forward_mode_jacobians(x, ref, theta)
    h = 1e-6
    for z, analytic, fn in (
        (x, du_dx, lambda z: c.control_with_gains(z, ref, theta)),
        (theta, du_dtheta, lambda z: c.control_with_gains(x, ref, z)),
    ):
        eye = torch.eye(z.numel(), dtype=DTYPE)
        numeric = torch.stack([(fn(z + h * e) - fn(z - h * e)) / (2 * h) for e in eye], dim=-1)
        assert (analytic - numeric).abs().max() <= 1e-7 * analytic.abs().max()


def test_forward_mode_jacobians_as_the_hook_pass_the_model_check():
    from difftune_torch.checks import check_model
    from difftune_torch.trajectories import sample_times

    class ForwardMode(GeometricController):
        control_jacobians = GeometricController.forward_mode_jacobians

    quad = Quadrotor()
    times = sample_times(0.05, 0.0025)
    check_model(quad, ForwardMode.for_system(quad), Circle3D()(times), Quadrotor.hover_state(), 0.0025, strict=True)
