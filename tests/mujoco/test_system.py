"""MuJoCoSystem: mj_step under torch.func, mjd_transitionFD Jacobians against central differences of mj_step."""

import math

import mujoco
import numpy as np
import pytest
import torch
from torch.func import jacfwd, jacrev, vmap

from difftune_torch import check_model, check_sensitivities, sample_times
from difftune_torch.loss import TrackingLoss
from difftune_torch.mujoco import JointPD, JointSines, MuJoCoGeometricController, MuJoCoSystem, _engine
from difftune_torch.mujoco.references import QuadrotorReferenceInMuJoCo
from difftune_torch.trajectories import Circle3D


def central_difference(fn, x, h=1e-6):
    columns = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[i] = h
        columns.append((fn(x + e) - fn(x - e)) / (2 * h))
    return torch.stack(columns, dim=-1)


@pytest.fixture
def arm():
    return MuJoCoSystem("arm.xml", substeps=5)


@pytest.fixture
def quad():
    return MuJoCoSystem("quadrotor.xml", substeps=4)


def moving_state(system, seed=0):
    generator = torch.Generator().manual_seed(seed)
    x = system.initial_state() + 0.3 * torch.randn(system.state_dim, generator=generator)
    for qa in system.quaternions:  # a unit quaternion of a tilted attitude
        x[qa : qa + 4] = x[qa : qa + 4] / x[qa : qa + 4].norm()
    return x


def test_state_layout_names_units_and_size(arm, quad):
    assert arm.state_names == ("shoulder", "elbow", "shoulder_vel", "elbow_vel")
    assert arm.state_units == ("rad", "rad", "rad/s", "rad/s")
    assert (quad.state_dim, quad.control_dim, quad.quaternions) == (13, 4, [3])
    assert quad.state_names[3:7] == ("root.qw", "root.qx", "root.qy", "root.qz")
    assert quad.is_plant_step and MuJoCoSystem.is_plant_step


def test_step_jacobians_chain_the_substeps_and_match_central_differences_of_the_steps(arm):
    x, u = moving_state(arm), torch.tensor([1.5, -0.7])
    A, B = arm.step_jacobians(x, u, torch.tensor(0.01))
    A_fd = central_difference(lambda v: arm.step(v, u, 0.01), x)
    B_fd = central_difference(lambda v: arm.step(x, v, 0.01), u)
    assert (A - A_fd).abs().max() / A.abs().max() < 1e-7
    assert (B - B_fd).abs().max() / B.abs().max() < 1e-7
    one = MuJoCoSystem("arm.xml", substeps=1)
    assert not torch.allclose(one.step_jacobians(x, u, torch.tensor(0.002))[0], A)  # five substeps, not one


def test_free_joint_jacobians_through_the_tangent_maps_match_central_differences(quad):
    x, u = moving_state(quad, seed=1), torch.tensor([9.0, 11.0, 12.0, 10.0])
    A, B = quad.step_jacobians(x, u, torch.tensor(0.01))
    A_fd = central_difference(lambda v: quad.step(v, u, 0.01), x)
    B_fd = central_difference(lambda v: quad.step(x, v, 0.01), u)
    assert (A - A_fd).abs().max() / A.abs().max() < 1e-7
    assert (B - B_fd).abs().max() / B.abs().max() < 1e-7
    # off the unit sphere too (check_model perturbs the quaternion's norm): the step sees q/|q| only
    x[3:7] *= 1.03
    A = quad.step_jacobians(x, u, torch.tensor(0.01))[0]
    A_fd = central_difference(lambda v: quad.step(v, u, 0.01), x)
    assert (A - A_fd).abs().max() / A.abs().max() < 1e-7


def test_step_under_jacrev_jacfwd_and_vmap_is_the_step_jacobians(quad):
    X = torch.stack([moving_state(quad, seed=s) for s in range(3)])
    U = torch.tensor([[9.0, 11.0, 12.0, 10.0]]).expand(3, 4)
    dt = torch.full((3,), 0.01)
    A, B = vmap(quad.step_jacobians)(X, U, dt)
    A_rev, B_rev = vmap(jacrev(quad.step, argnums=(0, 1)))(X, U, dt)
    A_fwd, B_fwd = vmap(jacfwd(quad.step, argnums=(0, 1)))(X, U, dt)
    for a, b in ((A_rev, B_rev), (A_fwd, B_fwd)):
        torch.testing.assert_close(a, A, rtol=0, atol=1e-12)
        torch.testing.assert_close(b, B, rtol=0, atol=1e-12)
    torch.testing.assert_close(vmap(quad.step)(X, U, dt), quad.step(X, U, 0.01), rtol=0, atol=0)


def test_check_model_passes_on_the_arm_and_the_quadrotor(arm, quad):
    check_model(arm, JointPD(arm), JointSines(arm), arm.initial_state(), 0.01, strict=True)
    check_model(
        quad, MuJoCoGeometricController(quad), QuadrotorReferenceInMuJoCo(quad, Circle3D()), quad.initial_state(), 0.01
    )


def test_a_clamped_actuator_has_a_zero_column_in_the_control_jacobian(quad):
    x = quad.initial_state()
    B = quad.step_jacobians(x, torch.tensor([10.0, -1.0, 50.0, 10.0]), torch.tensor(0.01))[1]
    assert B[:, 1].abs().max() == 0 and B[:, 2].abs().max() == 0  # below 0 and above 40: clamped
    assert B[:, 0].abs().max() > 0 and B[:, 3].abs().max() > 0


def test_a_step_mujoco_reports_as_blown_up_is_nan():
    arm = MuJoCoSystem("arm.xml", substeps=5)
    x_next = arm.step(torch.tensor([0.0, 0.0, 0.0, 0.0]), torch.tensor([1e12, 0.0]), 0.01)
    assert torch.isnan(x_next).all()
    assert torch.isfinite(arm.step(torch.zeros(4), torch.tensor([1.0, 0.0]), 0.01)).all()


def test_a_sample_interval_other_than_substeps_times_timestep_is_refused(arm):
    with pytest.raises(ValueError, match=r"substeps × timestep = 5 × 0.002 s = 0.01 s"):
        arm.step(torch.zeros(4), torch.zeros(2), 0.02)


def test_a_joint_type_the_tangent_maps_do_not_cover_is_named(monkeypatch):
    monkeypatch.delitem(_engine.TANGENT_JOINTS, int(mujoco.mjtJoint.mjJNT_FREE))
    with pytest.raises(ValueError, match=r"joint 'root' has type 0, which the tangent maps do not cover"):
        MuJoCoSystem("quadrotor.xml")


def test_a_model_that_does_not_load_is_named_with_mujocos_message(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/></body></worldbody><actuator><motor joint='x'/>")
    with pytest.raises(ValueError, match=r"MuJoCo cannot load '.*broken.xml'"):
        MuJoCoSystem(str(bad))
    with pytest.raises(ValueError, match=r"no MuJoCo model at '.*missing.xml'"):
        MuJoCoSystem(str(tmp_path / "missing.xml"))


def test_trial_models_step_their_own_block_of_rows():
    nominal = mujoco.MjModel.from_xml_path(str(_arm_path()))
    heavy = mujoco.MjModel.from_xml_path(str(_arm_path()))
    heavy.body_mass[1:] *= 2.0
    system = MuJoCoSystem(nominal, substeps=5, trial_models=[nominal, heavy], workers=2)
    x, u = torch.zeros(4, 4), torch.zeros(4, 2)
    out = system.step(x, u, 0.01)  # rows 0, 1 on the nominal model, 2, 3 on the heavy one
    torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)
    torch.testing.assert_close(out[2], out[3], rtol=0, atol=0)
    assert not torch.allclose(out[0], out[2])
    alone = MuJoCoSystem(heavy, substeps=5).step(torch.zeros(4), torch.zeros(2), 0.01)
    torch.testing.assert_close(out[2], alone, rtol=0, atol=0)


def _arm_path():
    from difftune_torch.mujoco.system import model_path

    return model_path("arm.xml")


def test_quaternion_difference_is_the_rotation_error_and_sign_invariant(quad):
    x = quad.initial_state()
    angle = 0.3
    turned = x.clone()
    turned[3:7] = torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    error = quad.state_difference(turned, x)
    assert error[3] == 0 and error[4:7].tolist() == pytest.approx([0.0, 0.0, math.sin(angle)], abs=1e-15)
    flipped = turned.clone()
    flipped[3:7] = -flipped[3:7]
    torch.testing.assert_close(quad.state_difference(flipped, x), error)
    torch.testing.assert_close(quad.state_difference(x, x), torch.zeros(13))


def test_sensitivities_of_a_loss_on_the_attitude_match_finite_differences(quad):
    controller = MuJoCoGeometricController(quad)
    times = sample_times(1.0, 0.01)
    reference = QuadrotorReferenceInMuJoCo(quad, Circle3D())(times)
    weights = TrackingLoss.weights_by_name(quad.state_names, {"root": 1.0})
    loss = TrackingLoss(weights, difference=quad.state_difference)
    check = check_sensitivities(quad, controller, reference, times, quad.initial_state(), loss, directions=2)
    assert check.passed, str(check)
    assert loss.difference_jacobian(reference["state"], reference["state"]).shape == (101, 13, 13)


def test_rows_in_a_thread_pool_give_the_rows_one_by_one(arm):
    threaded = MuJoCoSystem("arm.xml", substeps=5, workers=2)
    X = torch.stack([moving_state(arm, seed=s) for s in range(6)])
    U = torch.randn(6, 2, generator=torch.Generator().manual_seed(0))
    A, B = threaded.step_jacobians(X, U, torch.tensor(0.01))
    for r in range(6):
        a, b = arm.step_jacobians(X[r], U[r], torch.tensor(0.01))
        torch.testing.assert_close(A[r], a, rtol=0, atol=0)
        torch.testing.assert_close(B[r], b, rtol=0, atol=0)
    assert np.isfinite(A.numpy()).all()


def test_rk4_models_get_central_differences_in_the_tangent_space():
    """mjd_transitionFD refuses RK4; the engine's own differences take its place, free joints included."""
    from difftune_torch.mujoco.system import load_model

    model = load_model("quadrotor.xml")
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    quad = MuJoCoSystem(model, substeps=4)
    x, u = moving_state(quad, seed=2), torch.tensor([9.0, 11.0, -1.0, 10.0])
    A, B = quad.step_jacobians(x, u, torch.tensor(0.01))
    A_fd = central_difference(lambda v: quad.step(v, u, 0.01), x)
    B_fd = central_difference(lambda v: quad.step(x, v, 0.01), u)
    assert (A - A_fd).abs().max() / A.abs().max() < 1e-7
    assert (B - B_fd).abs().max() / B.abs().max() < 1e-7
    assert B[:, 2].abs().max() == 0  # clamped below its range
    euler = MuJoCoSystem("quadrotor.xml", substeps=4)  # the same differences as mjd_transitionFD's on Euler
    engine = euler.engine
    data = engine.data(0)
    engine.load(data, x.numpy(), u.numpy())
    own, theirs = torch.zeros(12, 12).numpy(), torch.zeros(12, 12).numpy()
    B_own, B_theirs = torch.zeros(12, 4).numpy(), torch.zeros(12, 4).numpy()
    engine.tangent_differences(euler.model, data, own, B_own)
    mujoco.mjd_transitionFD(euler.model, data, 1e-6, True, theirs, B_theirs, None, None)
    assert abs(own - theirs).max() < 1e-6 and abs(B_own - B_theirs).max() < 1e-6


def test_forward_differences_cost_half_and_stay_close(arm):
    forward = MuJoCoSystem("arm.xml", substeps=5, fd_centered=False)
    x, u = moving_state(arm), torch.tensor([1.5, -0.7])
    A, B = arm.step_jacobians(x, u, torch.tensor(0.01))
    A_fwd, B_fwd = forward.step_jacobians(x, u, torch.tensor(0.01))
    assert 0 < (A - A_fwd).abs().max() / A.abs().max() < 1e-4
    assert (B - B_fwd).abs().max() / B.abs().max() < 1e-4
