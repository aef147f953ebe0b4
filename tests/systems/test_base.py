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
