"""Quadrotor references: analytic derivatives against autograd of the position formula."""

import math

import pytest
import torch
from torch.func import jacfwd, vmap

from difftune_torch.trajectories import Circle3D, Figure8, FunctionReference, sample_times
from difftune_torch.trajectories.quadrotor import HEADING_KEYS, POSITION_KEYS

DTYPE = torch.float64


def circle(t):
    return torch.stack([2 * (1 - torch.cos(t)), 2 * torch.sin(t), 0.1 * torch.sin(t)])


def figure8(t):
    return torch.stack([torch.sin(2 * t), torch.sin(4 * t), torch.sin(t)])


def autograd_derivatives(fn, t):
    fns = [fn]
    for _ in range(4):
        fns.append(jacfwd(fns[-1]))
    return torch.stack([vmap(f)(t) for f in fns], dim=1)


@pytest.mark.parametrize("reference, formula", [(Circle3D(), circle), (Figure8(), figure8)], ids=["circle", "figure8"])
def test_analytic_derivatives_match_autograd(reference, formula):
    t = torch.rand(50, generator=torch.Generator().manual_seed(0)) * 10.0
    expected = autograd_derivatives(formula, t)
    got = reference.position_derivatives(t)
    assert got.shape == (50, 5, 3)
    assert torch.allclose(got, expected, rtol=0, atol=1e-12)
    samples = reference(t)
    for i, key in enumerate(POSITION_KEYS):
        assert torch.equal(samples[key], got[:, i])


@pytest.mark.parametrize("reference", [Circle3D(), Figure8()], ids=["circle", "figure8"])
def test_samples_carry_the_desired_state_and_a_constant_heading(reference):
    t = sample_times(10.0, 0.0025)
    samples = reference(t)
    assert t.shape == (4001,)
    state = samples["state"]
    assert state.shape == (4001, 18)
    assert torch.equal(state[:, :3], samples["p_d"])
    assert torch.equal(state[:, 3:6], samples["v_d"])
    assert torch.all(state[:, 6:9] == 0)
    assert torch.equal(state[:, 9:], torch.eye(3).flatten().expand(4001, 9))
    assert torch.equal(samples["b1d"], torch.tensor([1.0, 0.0, 0.0]).expand(4001, 3))
    assert torch.all(samples["b1d_dot"] == 0) and torch.all(samples["b1d_ddot"] == 0)
    assert set(samples) == {"state", *POSITION_KEYS, *HEADING_KEYS}


def test_speed_and_acceleration_ranges_quoted_by_the_paper():
    t = sample_times(10.0, 0.0025)
    c = Circle3D()(t)
    speed, acc = c["v_d"].norm(dim=-1), c["a_d"].norm(dim=-1)
    assert 2.0 - 1e-9 <= speed.min() and speed.max() <= 2.0025
    assert 2.0 - 1e-9 <= acc.min() and acc.max() <= 2.0025
    f = Figure8()(t)
    speed, acc = f["v_d"].norm(dim=-1), f["a_d"].norm(dim=-1)
    assert speed.min() == pytest.approx(1.45, abs=0.01) and speed.max() == pytest.approx(4.58, abs=0.01)
    # the paper quotes [0.21, 16.28]; at t = 0 the acceleration of (sin 2t, sin 4t, sin t) is exactly 0
    assert acc.min() <= 0.21 and acc.max() == pytest.approx(16.28, abs=0.01)


def test_function_reference_reproduces_the_analytic_ones():
    t = torch.linspace(0.0, 10.0, 101)
    for formula, analytic in ((circle, Circle3D()), (figure8, Figure8())):
        got, expected = FunctionReference(formula)(t), analytic(t)
        for key in expected:
            assert torch.allclose(got[key], expected[key], rtol=0, atol=1e-12), key


def test_function_reference_with_a_turning_heading():
    def heading(t):
        return torch.stack([torch.cos(0.5 * t), torch.sin(0.5 * t), torch.zeros_like(t)])

    ref = FunctionReference(lambda t: torch.stack([t, t**2, torch.exp(-t)]), heading=heading)
    t = torch.tensor([0.0, 1.0, 2.0])
    s = ref(t)
    assert torch.allclose(s["v_d"], torch.stack([torch.ones(3), 2 * t, -torch.exp(-t)], -1))
    assert torch.allclose(s["a_d"], torch.stack([torch.zeros(3), 2 * torch.ones(3), torch.exp(-t)], -1))
    assert torch.allclose(s["s_d"][:, 2], torch.exp(-t))
    assert torch.allclose(s["b1d_dot"], 0.5 * torch.stack([-torch.sin(0.5 * t), torch.cos(0.5 * t), 0 * t], -1))
    assert torch.allclose(s["b1d_ddot"], -0.25 * s["b1d"])


def test_circle_parameters():
    ref = Circle3D(radius=1.0, rate=2.0, height=0.0)
    t = torch.tensor([math.pi / 4])
    assert torch.allclose(ref(t)["p_d"], torch.tensor([[1.0, 1.0, 0.0]]))
    with pytest.raises(ValueError):
        Circle3D(radius=0.0)
