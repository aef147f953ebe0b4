"""The Dubins tracking controller's hand-derived Jacobians against torch.func and central differences."""

import pytest
import torch
from torch.func import vmap

from difftune_torch.controllers import DubinsTrackingController
from difftune_torch.controllers.base import Controller
from difftune_torch.trajectories import PlanarCircle

DTYPE = torch.float64


def _samples(count, seed):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(count, 5, generator=gen, dtype=DTYPE)
    x[:, 2] *= 3.0  # headings beyond ±π: no wrapping anywhere
    reference = PlanarCircle()(torch.rand(count, generator=gen, dtype=DTYPE) * 6.28)
    return x, reference


@pytest.mark.parametrize("mass, inertia", [(1.0, 1.0), (2.5, 0.3)])
def test_hand_derived_control_jacobians_match_torch_func(mass, inertia):
    c = DubinsTrackingController(k_p=3.0, k_v=4.0, k_psi=6.0, k_omega=2.0, mass=mass, inertia=inertia)
    x, ref = _samples(32, seed=1)
    ref["dv"] = torch.linspace(-1.0, 1.0, 32, dtype=DTYPE)  # a reference that accelerates
    ref["domega"] = torch.linspace(0.5, -0.5, 32, dtype=DTYPE)
    theta = c.gains_vector() + torch.rand(32, 4, generator=torch.Generator().manual_seed(2), dtype=DTYPE)
    want = vmap(lambda x, r, t: Controller.control_jacobians(c, x, r, t))(x, ref, theta)
    for got in (vmap(c.control_jacobians)(x, ref, theta), c.control_jacobians(x, ref, theta)):
        for mine, auto in zip(got, want):
            assert mine.shape == auto.shape
            assert (mine - auto).abs().max() <= 1e-13 * auto.abs().max()


def test_hand_derived_control_jacobians_match_central_differences():
    c = DubinsTrackingController()
    x, ref = _samples(1, seed=3)
    x, ref = x[0], {k: v[0] for k, v in ref.items()}
    theta = c.gains_vector()
    _, du_dx, du_dtheta = c.control_jacobians(x, ref, theta)
    h = 1e-6
    for z, analytic, fn in (
        (x, du_dx, lambda z: c.control_with_gains(z, ref, theta)),
        (theta, du_dtheta, lambda z: c.control_with_gains(x, ref, z)),
    ):
        eye = torch.eye(z.numel(), dtype=DTYPE)
        numeric = torch.stack([(fn(z + h * e) - fn(z - h * e)) / (2 * h) for e in eye], dim=-1)
        assert (analytic - numeric).abs().max() <= 1e-8 * analytic.abs().max()
