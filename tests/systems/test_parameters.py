"""ParameterStates and per-member parameters: each member's system is the system with its values."""

import pytest
import torch

from difftune_torch.systems import DubinsCar, IntegratedSystem, Quadrotor, System
from difftune_torch.systems.parameters import ParameterStates, check_member_parameters, with_parameters

torch.set_default_dtype(torch.float64)


def test_parameter_states_step_as_each_members_own_system():
    car = IntegratedSystem(DubinsCar(), "rk4")  # the attributes live on the wrapped system
    states = ParameterStates(car, ["mass", "inertia"])
    x = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5], [0.5, 0.4, 0.3, 0.2, 0.1]])
    u = torch.tensor([[1.0, -1.0], [0.5, 2.0]])
    values = {"mass": torch.tensor([0.7, 1.3]), "inertia": torch.tensor([2.0, 0.5])}
    z = states.initial_state(x, values)
    z_next = states.step(z, u, 0.01)
    for b in range(2):
        own = IntegratedSystem(DubinsCar(mass=float(values["mass"][b]), inertia=float(values["inertia"][b])), "rk4")
        assert torch.allclose(z_next[b, :5], own.step(x[b], u[b], 0.01), rtol=0, atol=1e-14)
        assert torch.equal(z_next[b, 5:], z[b, 5:])
    assert car.system.mass == 1.0  # restored


def test_quadrotor_mass_and_inertia_vary_per_member():
    quad = Quadrotor()
    x = Quadrotor.hover_state().expand(2, 18)
    u = torch.tensor([[40.0, 0.1, 0.0, 0.0], [45.0, 0.0, 0.1, 0.0]])
    values = {"mass": torch.tensor([3.0, 5.0]), "inertia": quad.inertia * torch.tensor([[0.8], [1.2]])}
    check_member_parameters(quad, values, x, u, 0.0025)
    batched = with_parameters(quad, values)
    assert batched.inertia.shape == (2, 3) and quad.inertia.shape == (3,)


class _Scalar(System):
    """``ẋ = a x + u`` written so that a per-member ``a`` of shape ``(B,)`` does not broadcast per row."""

    state_dim, control_dim = 1, 1

    def __init__(self) -> None:
        super().__init__()
        self.a = 2.0

    def rhs(self, x, u):
        return self.a * x + u  # (B,) * (B, 1) is (B, B): not the member's row


def test_a_system_that_does_not_broadcast_its_parameter_is_refused_by_name():
    x, u = torch.ones(2, 1), torch.zeros(2, 1)
    with pytest.raises(ValueError, match="_Scalar.*per-member a"):
        check_member_parameters(_Scalar(), {"a": torch.tensor([1.0, 3.0])}, x, u, 0.1)
    with pytest.raises(ValueError, match="no parameter 'weight'"):
        ParameterStates(_Scalar(), ["weight"])
