import math

import pytest
import torch

from difftune_torch.controllers import DubinsTrackingController
from difftune_torch.controllers.base import Controller


class _Vector(Controller):
    def __init__(self):
        super().__init__()
        self.add_gain("k_a", 1.0, lower=0.0)
        self.add_gain("k_b", [2.0, 3.0, 4.0], lower=0.5, upper=10.0)

    def forward(self, x, ref):
        return self.k_a * x + self.k_b.sum()


def test_gain_names_vector_and_bounds():
    c = _Vector()
    assert c.gain_names() == ["k_a", "k_b[0]", "k_b[1]", "k_b[2]"]
    assert c.gains_vector().tolist() == [1.0, 2.0, 3.0, 4.0]
    lower, upper = c.bounds()
    assert lower.tolist() == [0.0, 0.5, 0.5, 0.5] and upper.tolist() == [math.inf, 10.0, 10.0, 10.0]
    c.set_gains_vector(torch.tensor([-1.0, 0.0, 20.0, 5.0]))
    c.project_()
    assert c.gains_vector().tolist() == [0.0, 0.5, 10.0, 5.0]
    assert c.gains_dict() == {"k_a": 0.0, "k_b": [0.5, 10.0, 5.0]}
    groups = c.gain_param_groups()
    assert [g["name"] for g in groups] == ["k_a", "k_b"] and groups[1]["lower"] == 0.5


def test_batched_gains_and_functional_call():
    c = _Vector().batch_gains(2)
    assert c.gains_vector().shape == (2, 4)
    theta = torch.tensor([2.0, 1.0, 1.0, 1.0])
    out = c.control_with_gains(torch.ones(3), {}, theta)
    assert torch.allclose(out, torch.full((3,), 5.0))
    with pytest.raises(ValueError, match="expected"):
        c.set_gains_vector(theta)


def test_add_gain_validation():
    c = _Vector()
    with pytest.raises(ValueError, match="declared twice"):
        c.add_gain("k_a", 1.0)
    with pytest.raises(ValueError, match="outside"):
        c.add_gain("k_c", -1.0, lower=0.0)
    with pytest.raises(ValueError, match="not finite"):
        c.add_gain("k_d", float("nan"))
    with pytest.raises(ValueError, match="exceeds"):
        c.add_gain("k_e", 1.0, lower=2.0, upper=1.0)


def test_dubins_controller_is_zero_on_the_reference():
    c = DubinsTrackingController()
    desired = torch.tensor([0.3, 0.2, 0.5, 1.0, 1.0])
    u = c(desired, {"state": desired, "dv": torch.tensor(0.0), "domega": torch.tensor(0.0)})
    assert torch.allclose(u, torch.zeros(2))


def test_dubins_controller_takes_upper_bounds_for_all_or_by_name():
    import math

    import pytest

    c = DubinsTrackingController(upper=20.0)
    assert [(s.lower, s.upper) for s in c.gain_specs] == [(0.1, 20.0)] * 4
    c = DubinsTrackingController(lower={"k_psi": 1.0}, upper={"k_p": 50.0})
    bounds = {s.name: (s.lower, s.upper) for s in c.gain_specs}
    assert bounds == {"k_p": (0.1, 50.0), "k_v": (0.1, math.inf), "k_psi": (1.0, math.inf), "k_omega": (0.1, math.inf)}
    groups = {g["name"]: (g["lower"], g["upper"]) for g in c.gain_param_groups()}
    assert groups == bounds
    with pytest.raises(ValueError, match=r"upper names unknown gains \['k_x'\]"):
        DubinsTrackingController(upper={"k_x": 1.0})
    with pytest.raises(ValueError, match="outside"):
        DubinsTrackingController(k_p=30.0, upper={"k_p": 20.0})
