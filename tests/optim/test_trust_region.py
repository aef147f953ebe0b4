"""Moré's trust-region Levenberg-Marquardt: the secular-equation step and the ALM option that uses it."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import ALM, QuadraticModel, solve_damped, solve_least_squares, trust_region_lm_step
from difftune_torch.optim.problem_sets import is_solved, nist_problems
from tests.optim.helpers import DT


def _models():
    g = torch.Generator().manual_seed(3)
    jac = torch.randn(2, 6, 3, generator=g, dtype=DT) * torch.tensor([1.0, 10.0, 0.1], dtype=DT)
    r = torch.randn(2, 6, generator=g, dtype=DT)
    sqrt = QuadraticModel.from_residuals(r, jac, square_root=True)  # the SVD path (factor and qtr)
    gram = QuadraticModel.from_residuals(r, jac)  # the eigen-decomposition path (G only)
    return sqrt, gram


@pytest.mark.parametrize("path", [0, 1], ids=["svd", "eigh"])
def test_the_step_solves_the_secular_equation_to_a_tenth_of_the_radius(path):
    model = _models()[path]
    gn = solve_least_squares(model).norm(dim=-1)
    radius = torch.stack([0.3 * gn[0], 0.01 * gn[1]])
    step, lam = trust_region_lm_step(model, radius, torch.zeros_like(radius))
    assert bool((lam > 0).all())
    assert bool(((step.norm(dim=-1) - radius).abs() <= 0.1 * radius).all())
    # it is the Levenberg-Marquardt step of the λ it returns: −½ (G + λI)⁻¹ g
    torch.testing.assert_close(step, solve_damped(model, lam), rtol=1e-9, atol=1e-12)


def test_the_gauss_newton_step_is_taken_where_it_fits_and_both_paths_agree():
    sqrt, gram = _models()
    gn = solve_least_squares(sqrt)
    radius = torch.stack([1.05 * gn[0].norm(), 0.5 * gn[1].norm()])  # fits within 10 %; does not
    steps = []
    for model in (sqrt, gram):
        step, lam = trust_region_lm_step(model, radius, torch.ones_like(radius))
        assert lam[0].item() == 0.0 and lam[1].item() > 0
        torch.testing.assert_close(step[0], gn[0], rtol=1e-9, atol=1e-12)
        steps.append(step)
    torch.testing.assert_close(steps[0], steps[1], rtol=1e-7, atol=1e-10)


def _run(problem, steps=400, **options):
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], trust_region=True, **options)
    for _ in range(steps):
        opt.step(lambda: problem.residual(x))
        if opt.last_step_info().status != "running":
            break
    return float((problem.residual(x.detach()) ** 2).sum()), opt


def test_trust_region_solves_boxbod_from_nist_start_1():
    # the plateau F = 9771.5 (b₁ so large that the model is the constant b₀) stops the gain-ratio
    # damping with Moré's scaling and MINPACK; the trust region from Δ₀ = ‖D θ₀‖ goes past it
    problem = nist_problems(("BoxBOD",))[0]
    assert problem.start == "start 1"
    f, opt = _run(problem)
    assert opt.last_step_info().status == "converged"
    assert is_solved(f, problem.f_min), f
    assert f == pytest.approx(1168.0088766, rel=1e-8)  # NIST's certified RSS


def test_trust_region_solves_mgh10_from_nist_start_1():
    problem = nist_problems(("MGH10",))[0]
    assert problem.start == "start 1"
    f, opt = _run(problem)
    assert opt.last_step_info().status == "converged"
    assert f == pytest.approx(problem.f_min, rel=1e-8)  # certified 87.945855171


def test_steps_stay_in_the_scaled_radius_and_the_radius_adapts():
    problem = nist_problems(("Rat43",))[0]
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], trust_region=True)
    radii, checked = [], 0
    for _ in range(12):
        before = x.detach().clone()
        radius = float(opt.state[x]["radius"][0]) if "radius" in opt.state.get(x, {}) else None
        opt.step(lambda: problem.residual(x))
        st, info = opt.state[x], opt.last_step_info()
        if radius is not None and info.accepted and info.n_evals == 2:  # the first trial, at that radius
            length = float(((x.detach() - before) * st["scale_diag"][0].sqrt()).norm())
            assert length <= 1.1 * radius * (1 + 1e-12)
            if info.damping > 0:  # λ > 0: on the boundary, to 10 %
                assert length >= 0.9 * radius * (1 - 1e-12)
            checked += 1
        radii.append(float(st["radius"][0]))
    assert checked >= 5
    assert len(set(radii)) > 2


def test_state_dict_round_trips_mid_run():
    problem = nist_problems(("Rat43",))[0]
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], trust_region=True)
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    y = torch.nn.Parameter(x.detach().clone())
    other = ALM([y], trust_region=True)
    other.load_state_dict(opt.state_dict())
    for _ in range(4):
        opt.step(lambda: problem.residual(x))
        other.step(lambda: problem.residual(y))
    torch.testing.assert_close(y.detach(), x.detach(), rtol=0, atol=0)


def test_a_radius_that_is_not_positive_is_refused():
    model = _models()[0]
    with pytest.raises(ValueError, match="every radius must be positive and finite"):
        trust_region_lm_step(model, torch.tensor([1.0, 0.0], dtype=DT), torch.zeros(2, dtype=DT))


def test_options_are_validated():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="'trust_region' must be a bool"):
        ALM([x], trust_region=1)
    with pytest.raises(ValueError, match="set at most one of them"):
        ALM([x], trust_region=True, dogleg=True)
    opt = ALM([x], trust_region=True)
    opt.jacobian_limit = 0
    with pytest.raises(ValueError, match="trust_region=True needs a dense model"):
        opt.step(lambda: torch.sin(x) - 0.5)
