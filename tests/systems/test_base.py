"""IntegratedSystem: the model's rhs integrated as the ODE plant integrates it, so the
sensitivities are the exact derivatives of the simulated loss."""

import pytest
import torch

from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems import DubinsCar, IntegratedSystem, Quadrotor
from difftune_torch.trajectories import sample_times
from difftune_torch.trajectories.quadrotor import Circle3D


@pytest.mark.parametrize("method,substeps", [("rk4", 1), ("rk4", 3), ("euler", 2)])
def test_step_is_the_plants_step(method, substeps):
    system = DubinsCar()
    model = IntegratedSystem(system, method, substeps)
    plant = ODEPlant(system, method, substeps=substeps)
    x = torch.tensor([[0.1, -0.2, 0.3, 0.5, 0.1]])
    u = torch.tensor([[0.7, -0.4]])
    t0, t1 = torch.tensor(0.0), torch.tensor(0.01)
    torch.testing.assert_close(model.step(x, u, t1 - t0), plant.advance(x, u, t0, t1), rtol=0, atol=1e-14)
    assert (model.state_dim, model.control_dim) == (system.state_dim, system.control_dim)


def test_quadrotor_gradient_is_exact_for_the_rk4_plant_where_the_own_step_is_not():
    system = Quadrotor()
    controller = GeometricController.for_system(system)
    times = sample_times(0.5, 0.0025)
    reference = Circle3D()(times)
    x0 = Quadrotor.hover_state()
    loss = TrackingLoss([1.0] * 3 + [0.0] * 15)
    plant = ODEPlant(system, "rk4")
    theta = controller.gains_vector().clone()
    direction = torch.randn(theta.shape, generator=torch.Generator().manual_seed(3), dtype=theta.dtype)
    direction = direction / direction.norm()

    def simulated_loss(t):
        controller.set_gains_vector(theta + t * direction)
        return loss(rollout(plant, controller, reference, x0, times))[0]

    h = 1e-4
    finite_difference = (simulated_loss(h) - simulated_loss(-h)) / (2 * h)
    controller.set_gains_vector(theta)
    run = rollout(plant, controller, reference, x0, times)
    slopes = {}
    for name, model in (("integrated", IntegratedSystem(system, "rk4")), ("own", system)):
        sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
        slopes[name] = float(sens.grad[0] @ direction)
    # central differences: truncation ~h² · L''' ≈ 1e-8 relative here; round-off ~1e-16 / h
    assert slopes["integrated"] == pytest.approx(float(finite_difference), rel=1e-6)
    assert abs(slopes["own"] - float(finite_difference)) > 100 * abs(slopes["integrated"] - float(finite_difference))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="method"):
        IntegratedSystem(DubinsCar(), "dopri5")
    with pytest.raises(ValueError, match="substeps"):
        IntegratedSystem(DubinsCar(), "rk4", 0)


def test_the_integrated_system_reads_the_wrapped_systems_attributes_through():
    quadrotor = Quadrotor()
    model = IntegratedSystem(quadrotor)
    assert model.mass == quadrotor.mass and torch.equal(model.inertia, quadrotor.inertia)
    assert model.method == "rk4" and model.system is quadrotor  # its own attributes first
    with pytest.raises(AttributeError, match="no_such_attribute"):
        _ = model.no_such_attribute


def _random_inputs(system, count, seed):
    from difftune_torch.lie import exp_so3

    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(count, system.state_dim, generator=gen, dtype=torch.float64)
    if isinstance(system, Quadrotor):
        x[:, 9:] = exp_so3(torch.randn(count, 3, generator=gen, dtype=torch.float64)).flatten(-2)
    u = 5.0 * torch.randn(count, system.control_dim, generator=gen, dtype=torch.float64)
    return x, u


@pytest.mark.parametrize("system", [DubinsCar(), Quadrotor()], ids=["dubins", "quadrotor"])
def test_hand_derived_rhs_jacobians_match_jacfwd(system):
    from torch.func import jacfwd, vmap

    x, u = _random_inputs(system, 8, seed=1)
    want = vmap(jacfwd(system.rhs, argnums=(0, 1)))(x, u)
    for got in (vmap(system.rhs_jacobians)(x, u), system.rhs_jacobians(x, u)):
        for mine, auto in zip(got, want):
            torch.testing.assert_close(mine, auto, rtol=0, atol=1e-15 * float(auto.abs().max()))


@pytest.mark.parametrize("system", [DubinsCar(), Quadrotor()], ids=["dubins", "quadrotor"])
@pytest.mark.parametrize("method,substeps", [("rk4", 1), ("rk4", 3), ("euler", 1), ("euler", 2)])
def test_step_jacobians_chained_through_the_stages_equal_jacfwd_through_the_step(system, method, substeps):
    from torch.func import jacfwd, vmap

    from difftune_torch.integrators import fixed_grid_step_jacobians
    from difftune_torch.systems.base import System

    model = IntegratedSystem(system, method, substeps)
    x, u = _random_inputs(system, 8, seed=2)
    dt = torch.full((8,), 0.01, dtype=torch.float64)
    want = vmap(jacfwd(model.step, argnums=(0, 1)))(x, u, dt)
    chained = vmap(model.step_jacobians)(x, u, dt)
    chained_generic = vmap(  # the default rhs_jacobians (jacfwd of rhs), chained alike
        lambda x, u, dt: fixed_grid_step_jacobians(
            system.rhs, lambda y, v: System.rhs_jacobians(system, y, v), x, u, dt, method, substeps
        )
    )(x, u, dt)
    for got in (chained, chained_generic):
        for mine, auto in zip(got, want):
            assert (mine - auto).abs().max() <= 1e-14 * auto.abs().max()
