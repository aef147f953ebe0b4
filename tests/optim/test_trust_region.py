"""Trust-region Levenberg-Marquardt: the secular-equation steps (MINPACK's and scipy trf's) and the ALM
options that use them (``trust_region="auto"``, the default, is the trf rules on a dense model)."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import (
    ALM,
    ModelClosure,
    QuadraticModel,
    solve_damped,
    solve_least_squares,
    trf_trust_region_step,
    trust_region_lm_step,
)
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


def _check_gauss_newton_where_it_fits(secular_step, start):
    """A radius 1.05× the first problem's Gauss-Newton step (it fits) and 0.5× the second's (it does not):
    the first gets that step and λ = 0, the second a damped one; the SVD and eigen paths agree."""
    sqrt, gram = _models()
    gn = solve_least_squares(sqrt)
    radius = torch.stack([1.05 * gn[0].norm(), 0.5 * gn[1].norm()])
    steps = []
    for model in (sqrt, gram):
        step, lam = secular_step(model, radius, start * torch.ones_like(radius))
        assert lam[0].item() == 0.0 and lam[1].item() > 0
        torch.testing.assert_close(step[0], gn[0], rtol=1e-9, atol=1e-12)
        steps.append(step)
    torch.testing.assert_close(steps[0], steps[1], rtol=1e-7, atol=1e-10)


def test_the_gauss_newton_step_is_taken_where_it_fits_and_both_paths_agree():
    _check_gauss_newton_where_it_fits(trust_region_lm_step, 1.0)  # fits within 10 %


def _run(problem, steps=400, **options):
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], **{"trust_region": "minpack", "scaling": "auto", **options})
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
    opt = ALM([x], trust_region="minpack", scaling="auto")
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
    opt = ALM([x], trust_region="minpack", scaling="auto")
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    y = torch.nn.Parameter(x.detach().clone())
    other = ALM([y], trust_region="minpack", scaling="auto")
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
    for bad in (1, "jac", None):
        with pytest.raises(ValueError, match="'trust_region' must be 'auto', 'trf', 'minpack'"):
            ALM([x], trust_region=bad)
    for rule in (True, "minpack", "trf"):
        with pytest.raises(ValueError, match="set at most one of them"):
            ALM([x], trust_region=rule, dogleg=True)
    assert ALM([x], dogleg=True).defaults["trust_region"] == "auto"  # the dogleg is then the step
    assert ALM([x], trust_region=True).defaults["trust_region"] == "minpack"
    for rule in ("minpack", "trf"):
        opt = ALM([x], trust_region=rule)
        opt.jacobian_limit = 0
        with pytest.raises(ValueError, match=f"trust_region='{rule}' needs a dense model"):
            opt.step(lambda: torch.sin(x) - 0.5)


# ---------------------------------------------------------------- scipy trf's rules (the default)
@pytest.mark.parametrize("path", [0, 1], ids=["svd", "eigh"])
def test_the_trf_step_is_the_damped_step_of_its_lambda_rescaled_onto_the_radius(path):
    model = _models()[path]
    gn = solve_least_squares(model).norm(dim=-1)
    radius = torch.stack([0.3 * gn[0], 0.01 * gn[1]])
    for start in (torch.zeros_like(radius), torch.full_like(radius, 1e3)):
        step, lam = trf_trust_region_step(model, radius, start)
        assert bool((lam > 0).all())
        torch.testing.assert_close(step.norm(dim=-1), radius, rtol=1e-12, atol=0)  # exactly on the boundary
        damped = solve_damped(model, lam)
        # the secular equation to 1 %: the rescaling changes ε(λ) by less than that
        assert bool(((damped.norm(dim=-1) - radius).abs() < 0.01 * radius).all())
        torch.testing.assert_close(step, damped * (radius / damped.norm(dim=-1))[:, None], rtol=1e-12, atol=1e-15)


def test_the_trf_step_takes_gauss_newton_only_inside_the_radius_and_at_full_rank():
    _check_gauss_newton_where_it_fits(trf_trust_region_step, 0.0)
    # two residuals, three parameters: G is singular, and the minimum-norm Gauss-Newton step fits in
    # the radius: the model's minimum lies inside the region
    g = torch.Generator().manual_seed(4)
    jac, r = torch.randn(1, 2, 3, generator=g, dtype=DT), torch.randn(1, 2, generator=g, dtype=DT)
    wide = QuadraticModel.from_residuals(r, jac, square_root=True)
    radius = 2.0 * solve_least_squares(wide).norm(dim=-1)
    gn = solve_least_squares(wide)
    step, lam = trf_trust_region_step(wide, radius, torch.zeros_like(radius))
    # φ(λ) < 0 for every λ ≥ 0 here, so Newton's λ ends at 0: the minimum-norm step as it is (stretched
    # to Δ = 2‖ε‖ it would land where the model is back at L, and beyond that above it)
    assert lam.item() == 0.0
    torch.testing.assert_close(step, gn, rtol=1e-12, atol=1e-15)
    assert (wide.loss - wide.predicted_loss(step)).item() > 0


def test_the_trf_step_refuses_a_radius_that_is_not_positive():
    with pytest.raises(ValueError, match="every radius must be positive and finite"):
        trf_trust_region_step(_models()[1], torch.tensor([1.0, math.inf], dtype=DT), torch.zeros(2, dtype=DT))


def _judged(length, radius, predicted, actual, lam=0.5):
    """The default ALM's judgement of one trial of scaled length ``length`` (no scaling: ‖ε‖)."""
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = ALM([x])
    state = {
        "step_rule": ALM.STEP_RULES.index("trf"),
        "radius": torch.tensor([radius], dtype=DT),
        "damping": torch.tensor([lam], dtype=DT),
        "step": torch.tensor([[length, 0.0]], dtype=DT),
    }
    ok = opt.judge(state, torch.tensor([predicted], dtype=DT), torch.tensor([actual], dtype=DT), torch.tensor([True]))
    return bool(ok), float(state["radius"]), float(state["damping"])


def test_the_trf_radius_and_acceptance_rules():
    # ρ < ¼: Δ ← ¼ℓ, yet accepted because the loss fell; λ warm-started as λ·Δ/Δ_new
    assert _judged(2.0, 2.0, 1.0, 0.1) == (True, 0.5, 0.5 * 2.0 / 0.5)
    # the loss rose: rejected, Δ ← ¼ℓ
    assert _judged(2.0, 2.0, 1.0, -0.1) == (False, 0.5, 2.0)
    # ρ > ¾ on the boundary (ℓ > 0.95Δ): Δ doubles, λ halves; inside it Δ is kept
    assert _judged(1.96, 2.0, 1.0, 0.9) == (True, 4.0, 0.25)
    assert _judged(1.0, 2.0, 1.0, 0.9) == (True, 2.0, 0.5)
    # ¼ ≤ ρ ≤ ¾: Δ kept
    assert _judged(2.0, 2.0, 1.0, 0.5) == (True, 2.0, 0.5)
    # a non-finite trial: Δ ← ¼ℓ, λ unchanged, rejected
    assert _judged(2.0, 2.0, 1.0, -math.inf) == (False, 0.5, 0.5)
    # no predicted reduction: ρ = 1 when nothing changed either (Δ kept), else 0
    assert _judged(1.0, 2.0, 0.0, 0.0) == (False, 2.0, 0.5)
    assert _judged(1.0, 2.0, 0.0, 0.1) == (True, 0.25, 4.0)


class _Counted(ModelClosure):
    """A residual closure that evaluates the residual once per new θ, and counts those evaluations (the
    benchmark's budget counts them so)."""

    def __init__(self, problem, x):
        self.problem, self.x, self.nfev, self._cache = problem, x, 0, None

    def _residual(self):
        if self._cache is None or not torch.equal(self._cache[0], self.x.detach()):
            self.nfev += 1
            self._cache = (self.x.detach().clone(), self.problem.residual(self.x))
        return self._cache[1]

    def model(self):
        return self._residual()

    def loss(self):
        return (self._residual().detach() ** 2).sum()


def _default_run(name):
    problem = nist_problems((name,))[0]
    assert problem.start == "start 1"
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt, closure = ALM([x]), _Counted(problem, x)
    budget = 100 * (problem.n + 1)
    while closure.nfev < budget:
        opt.step(closure)
        if opt.last_step_info().status != "running":
            break
    f = float((problem.residual(x.detach()) ** 2).sum())
    return f, closure.nfev, budget, opt, problem


@pytest.mark.parametrize("name", ["BoxBOD", "MGH10", "Bennett5"])
def test_the_default_solves_the_hard_nist_starts_within_the_budget(name):
    # BoxBOD start 1: the gain-ratio damping with Moré's scaling stops on the plateau F = 9771.5; MGH10
    # start 1: it is at 9e7 after the budget; Bennett5 start 1: MINPACK's radius rules creep to the budget
    f, nfev, budget, opt, problem = _default_run(name)
    assert opt.state[opt.param_groups[0]["params"][0]]["step_rule"] == ALM.STEP_RULES.index("trf")
    assert opt.last_step_info().status == "converged", (f, nfev)
    assert is_solved(f, problem.f_min), f
    assert nfev <= budget


def test_the_default_takes_scipy_trfs_radii_trial_by_trial_on_bennett5(monkeypatch):
    # scipy's trf (unscaled, its default x_scale=1) and ALM's default on Bennett5 from start 1: the radius
    # each trial is judged in, recorded where each method updates it, agrees over all of scipy's trials
    np = pytest.importorskip("numpy")
    trf = pytest.importorskip("scipy.optimize._lsq.trf")
    from scipy.optimize import least_squares

    if not hasattr(trf, "update_tr_radius"):
        pytest.skip("this scipy's trf has no update_tr_radius to trace")
    problem = nist_problems(("Bennett5",))[0]
    scipy_radii, our_radii = [], []
    update = trf.update_tr_radius

    def traced_update(radius, *args):
        scipy_radii.append(radius)
        return update(radius, *args)

    monkeypatch.setattr(trf, "update_tr_radius", traced_update)

    def fun(v):
        with torch.no_grad():
            return problem.residual(torch.from_numpy(np.array(v, dtype=np.float64))).numpy()

    def jac(v):
        return torch.func.jacrev(problem.residual)(torch.from_numpy(np.array(v, dtype=np.float64))).numpy()

    least_squares(fun, np.array(problem.x0), jac=jac, method="trf", max_nfev=100 * (problem.n + 1))
    judge = ALM._judge_trf

    def traced_judge(self, state, *args):
        our_radii.extend(state["radius"].tolist())
        return judge(self, state, *args)

    monkeypatch.setattr(ALM, "_judge_trf", traced_judge)
    _default_run("Bennett5")
    assert len(scipy_radii) > 300 and len(our_radii) >= len(scipy_radii)
    ours = torch.tensor(our_radii[: len(scipy_radii)], dtype=DT)
    torch.testing.assert_close(ours, torch.tensor(scipy_radii, dtype=DT), rtol=1e-3, atol=0)


def test_the_default_trust_region_state_round_trips():
    problem = nist_problems(("Rat43",))[0]
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x])
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    st = opt.state[x]
    assert {"radius", "damping"} <= set(st) and "nu" not in st
    y = torch.nn.Parameter(x.detach().clone())
    other = ALM([y])
    other.load_state_dict(opt.state_dict())
    assert other.state[y]["step_rule"] == st["step_rule"]
    torch.testing.assert_close(other.state[y]["radius"], st["radius"], rtol=0, atol=0)
    for _ in range(4):
        opt.step(lambda: problem.residual(x))
        other.step(lambda: problem.residual(y))
    torch.testing.assert_close(y.detach(), x.detach(), rtol=0, atol=0)


def test_auto_takes_the_gain_ratio_damping_on_a_matrix_free_model_and_switches_cleanly():
    problem = nist_problems(("Rat43",))[0]
    runs = []
    for option in ("auto", False):
        x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
        opt = ALM([x], trust_region=option)
        opt.jacobian_limit = 0  # J matrix-free: "auto" cannot solve the trust-region subproblem
        losses = [float(opt.step(lambda x=x: problem.residual(x))) for _ in range(4)]
        assert opt.state[x]["step_rule"] == ALM.STEP_RULES.index("damping")
        runs.append((x.detach().clone(), losses))
    torch.testing.assert_close(runs[0][0], runs[1][0], rtol=0, atol=0)
    # dense for a few steps (the trust region), then matrix-free: the damping starts afresh
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x])
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    assert "radius" in opt.state[x]
    opt.jacobian_limit = 0
    before = float((problem.residual(x.detach()) ** 2).sum())
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    st = opt.state[x]
    assert st["step_rule"] == ALM.STEP_RULES.index("damping") and "radius" not in st and "nu" in st
    assert float((problem.residual(x.detach()) ** 2).sum()) < before
