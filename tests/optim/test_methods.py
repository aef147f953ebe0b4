"""Method-specific tests: exactness on linear problems, classic nonlinear problems, each rule's quirks."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import (
    ALM,
    BFGS,
    GN,
    LM,
    LS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    ModelClosure,
    QuadraticModel,
)
from difftune_torch.optim._jacobian import jacobian
from tests.optim.helpers import DT
from tests.optim.problems import PROBLEMS


def _linear(seed=0, m=8, p=3, cond=None):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(m, p, generator=g, dtype=DT)
    if cond is not None:
        u, _, vh = torch.linalg.svd(A, full_matrices=False)
        A = u @ torch.diag(torch.logspace(0, -math.log10(cond), p, dtype=DT)) @ vh
    b = torch.randn(m, generator=g, dtype=DT)
    return A, b


def test_gauss_newton_solves_linear_least_squares_in_one_step():
    A, b = _linear()
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = GN([x])
    opt.step(lambda: A @ x - b)
    expected = torch.linalg.lstsq(A, b).solution
    torch.testing.assert_close(x.detach(), expected, rtol=1e-12, atol=1e-12)
    assert opt.step(lambda: A @ x - b).item() == pytest.approx(((A @ expected - b) ** 2).sum().item(), rel=1e-12)


def test_gauss_newton_singular_gram_gives_minimum_norm_step():
    # x0 and x1 enter only through their sum: G is singular
    A = torch.tensor([[1.0, 1.0], [2.0, 2.0]], dtype=DT)
    b = torch.tensor([1.0, 2.0], dtype=DT)
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    GN([x]).step(lambda: A @ x - b)
    torch.testing.assert_close(x.detach(), torch.tensor([0.5, 0.5], dtype=DT))


@pytest.mark.parametrize("safeguard", [True, False])
def test_line_search_never_increases_loss_on_linear_problems(safeguard):
    A, b = _linear(seed=1, cond=1e4)
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = LS([x], safeguard=safeguard)
    losses = [opt.step(lambda: A @ x - b).item() for _ in range(30)]
    assert all(l1 <= l0 * (1 + 1e-14) for l0, l1 in zip(losses, losses[1:]))
    info = opt.last_step_info()
    assert info.step_length > 0
    assert (info.actual_reduction is None) == (not safeguard)


def test_line_search_step_is_the_paper_formula():
    g = torch.tensor([1.0, -2.0], dtype=DT)
    G = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=DT)
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LS([x], safeguard=False)
    opt.step(lambda: QuadraticModel(torch.tensor(10.0, dtype=DT), g, G))
    alpha = 0.5 * (g @ g) / (g @ G @ g)
    torch.testing.assert_close(x.detach(), -alpha * g)
    assert opt.last_step_info().step_length == pytest.approx(alpha.item())


def test_line_search_backtracks_on_rising_or_infinite_loss():
    # model says "go far", the true loss is inf beyond |x| > 0.3: the safeguard halves α until inside
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = LS([x])
    model = QuadraticModel(torch.tensor(1.0, dtype=DT), torch.tensor([-1.0], dtype=DT), torch.tensor([[0.5]], dtype=DT))

    def closure():
        if x.abs().item() > 0.3:
            return QuadraticModel(torch.tensor(math.inf, dtype=DT), model.grad, model.gram)
        return QuadraticModel(torch.tensor(1.0 - x.item() / 10, dtype=DT), model.grad, model.gram)

    opt.step(closure)
    info = opt.last_step_info()
    assert info.accepted and 0 < x.item() <= 0.3  # α* = 1 → 0.5 → 0.25
    assert x.item() == pytest.approx(0.25) and info.n_evals == 4


def test_line_search_all_trials_fail_keeps_params():
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = LS([x], max_backtracks=3)

    def closure():
        loss = 1.0 if x.item() == 0.0 else 2.0  # every move makes it worse
        return QuadraticModel(
            torch.tensor(loss, dtype=DT), torch.tensor([-1.0], dtype=DT), torch.tensor([[1.0]], dtype=DT)
        )

    opt.step(closure)
    info = opt.last_step_info()
    assert x.item() == 0.0 and info.decision == "rejected" and info.n_evals == 5 and info.n_rejected == 1


def test_fixed_levenberg_marquardt_formula():
    g = torch.tensor([1.0, -2.0], dtype=DT)
    G = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=DT)
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LM([x], damping=0.3)
    opt.step(lambda: QuadraticModel(torch.tensor(10.0, dtype=DT), g, G))
    torch.testing.assert_close(x.detach(), -0.5 * torch.linalg.solve(G + 0.3 * torch.eye(2, dtype=DT), g))
    assert opt.last_step_info().damping == 0.3


def _solve(problem, cls, steps, **tolerances):
    """Run until the optimizer stops (converged or stalled) or ``steps`` steps; tight tolerances by
    default so that the published minimisers are reached to 6 digits."""
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = cls([x], **({"ftol": 1e-15, "xtol": 1e-15, "gtol": 1e-15} | tolerances))
    for _ in range(steps):
        opt.step(lambda: problem.residuals(x))
        if opt.last_step_info().status != "running":
            break
    return x.detach(), float((problem.residuals(x.detach()) ** 2).sum()), opt


# Reference minimisers (computed once with scipy.optimize.least_squares at tolerance 1e-15 from
# the MGH starting points); the published f* (MGH 1981) is checked as well.
_X_STAR = {
    "bard": (0.08241055991910239, 1.1330360975266844, 2.3436951733808242),
    "kowalik_osborne": (0.19280693424194656, 0.1912823355192027, 0.12305650770080191, 0.13606233394719483),
}

# GN (no acceptance test) leaves for another stationary region on Kowalik-Osborne from the
# standard start, so it is not held to that problem; paper BFGS terminates on Rosenbrock (below).
_CASES = [
    (p.name, cls) for p in PROBLEMS for cls in (GN, ALM, DampedBFGS) if not (cls is GN and p.name == "kowalik_osborne")
]
_CASES += [("box3d", BFGS), ("kowalik_osborne", BFGS)]


@pytest.mark.parametrize("name,cls", _CASES, ids=[f"{n}-{c.__name__}" for n, c in _CASES])
def test_classic_problems_converge_to_published_solution(name, cls):
    problem = next(p for p in PROBLEMS if p.name == name)
    x, f, _ = _solve(problem, cls, 120)
    x_star = torch.tensor(problem.x_star or _X_STAR[name], dtype=DT)
    # ≥ 6 significant digits on every component (absolute 1e-6 on components that are 0)
    torch.testing.assert_close(x, x_star, rtol=1e-6, atol=1e-6)
    if problem.f_star == 0:
        assert f < 1e-12
    else:
        assert f == pytest.approx(problem.f_star, rel=1e-5)  # MGH publish 6 digits


def test_paper_bfgs_stalls_on_negative_curvature_and_says_so():
    problem = PROBLEMS[0]  # Rosenbrock: sᵀy turns negative within a few steps
    _, f, opt = _solve(problem, BFGS, 20)
    info = opt.last_step_info()
    # not "converged": the loss is far from the minimum (f* = 0)
    assert info.status == "stalled" and info.stop_test == "curvature" and "sᵀy" in info.message
    assert info.decision == "rejected" and not info.accepted and info.n_steps <= 6 and f > 1.0
    param = opt.param_groups[0]["params"][0]
    assert bool(opt.state[param]["terminated"].all())
    before = param.detach().clone()
    calls = []
    opt.step(lambda: calls.append(1) or problem.residuals(param))  # stays stopped: no more steps
    torch.testing.assert_close(param.detach(), before)
    assert opt.last_step_info().status == "stalled" and len(calls) == 1


def test_bfgs_first_step_is_the_line_search_step_and_h_stays_spd():
    A, b = _linear(seed=2)
    x1 = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    x2 = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    bf, ls = BFGS([x1]), LS([x2], safeguard=False)
    bf.step(lambda: A @ x1 - b)
    ls.step(lambda: A @ x2 - b)
    torch.testing.assert_close(x1.detach(), x2.detach())
    for _ in range(4):
        bf.step(lambda: A @ x1 - b)
        H = bf.state[x1]["inv_hessian"][0]
        torch.testing.assert_close(H, H.T)
        assert torch.linalg.eigvalsh(H).min() > 0
    # on a quadratic with exact line search BFGS ends at the minimiser within p + 1 steps
    torch.testing.assert_close(x1.detach(), torch.linalg.lstsq(A, b).solution, rtol=1e-8, atol=1e-8)


def test_damped_bfgs_keeps_going_where_bfgs_stops():
    problem = PROBLEMS[0]
    x, f, opt = _solve(problem, DampedBFGS, 120)
    assert f < 1e-12 and opt.last_step_info().n_steps > 6


def test_adaptive_lm_rejects_infinite_trial_and_raises_damping():
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = ALM([x])

    def closure():
        loss = math.inf if x.abs().item() > 0.01 else 1.0 - x.item()
        return QuadraticModel(
            torch.tensor(loss, dtype=DT), torch.tensor([-1.0], dtype=DT), torch.tensor([[1.0]], dtype=DT)
        )

    opt.step(closure)
    info = opt.last_step_info()
    mu0 = 1e-3  # τ · max diag G
    assert info.accepted and 0 < x.item() <= 0.01
    assert info.damping > mu0 and info.n_evals > 2  # it had to grow μ (×2, ×4, ...)
    assert info.actual_reduction > 0


def test_adaptive_lm_never_increases_the_loss():
    problem = next(p for p in PROBLEMS if p.name == "bard")
    x = torch.nn.Parameter(torch.tensor([10.0, -3.0, 7.0], dtype=DT))  # a bad start
    opt = ALM([x])
    losses = [opt.step(lambda: problem.residuals(x)).item() for _ in range(40)]
    assert all(b <= a for a, b in zip(losses, losses[1:]))
    assert torch.isfinite(x).all()


class ConstantShrinkLM(AdaptiveLevenbergMarquardt):
    """The subclassing example: a classic ×10 / ÷10 damping rule instead of Nielsen's."""

    def update_damping(self, mu, nu, rho, accepted):
        return torch.where(accepted, mu / 10.0, mu * 10.0), nu


def test_subclass_with_custom_damping_rule():
    problem = next(p for p in PROBLEMS if p.name == "box3d")
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ConstantShrinkLM([x])
    mus = []
    for _ in range(60):
        opt.step(lambda: problem.residuals(x))
        info = opt.last_step_info()
        if info.decision == "converged":
            break
        mus.append((info.damping, info.accepted, info.n_evals))
    # the custom rule is the one in charge: after an accepted step the next single-trial step
    # uses μ/10 (Nielsen's rule would use a factor in [1/3, 1))
    checked = 0
    for (m0, a0, _), (m1, _, n1) in zip(mus, mus[1:]):
        if a0 and n1 == 2:
            assert m1 == pytest.approx(m0 / 10.0, rel=1e-12)
            checked += 1
    assert checked >= 3
    torch.testing.assert_close(x.detach(), torch.tensor([1.0, 10.0, 1.0], dtype=DT), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("m,p", [(5, 2), (2, 5)])
def test_jacobian_rows_and_columns_paths(m, p):
    g = torch.Generator().manual_seed(0)
    W = torch.randn(m, p, generator=g, dtype=DT)
    a = torch.nn.Parameter(torch.randn(p - 1, generator=g, dtype=DT))
    b = torch.nn.Parameter(torch.randn(1, generator=g, dtype=DT))
    unused = torch.nn.Parameter(torch.ones(2, dtype=DT))

    def f(a, b, unused):
        return torch.sin(W @ torch.cat([a, b]))

    r = f(a, b, unused)
    J = jacobian(r, [a, b, unused])
    expected = torch.autograd.functional.jacobian(f, (a, b, unused))
    torch.testing.assert_close(J, torch.cat([e.reshape(m, -1) for e in expected], dim=1))


class Steepest(__import__("difftune_torch.optim", fromlist=["LeastSquaresOptimizer"]).LeastSquaresOptimizer):
    """The docs' minimal leaf: only compute_step."""

    def __init__(self, params, rate=1e-3):
        super().__init__(params, {"rate": rate})

    def compute_step(self, model, state):
        return -self.defaults["rate"] * model.grad


def test_minimal_leaf_gets_bounds_state_and_logging_from_the_base():
    x = torch.nn.Parameter(torch.tensor([3.0, -3.0], dtype=DT))
    opt = Steepest([{"params": [x], "lower": torch.tensor([-10.0, 0.0], dtype=DT)}], rate=0.1)
    for _ in range(60):
        opt.step(lambda: x - 1.0)
    torch.testing.assert_close(x.detach(), torch.tensor([1.0, 1.0], dtype=DT), atol=1e-4, rtol=0)
    info = opt.last_step_info()
    assert info.n_steps == 60 and info.step_length is None and info.actual_reduction is None
    assert Steepest([torch.nn.Parameter(torch.zeros(1))], rate=0.5).defaults["rate"] == 0.5


@pytest.mark.parametrize("cls", [GN, ALM])
def test_second_order_steps_do_not_stall_on_an_active_bound(cls):
    # Start on the lower bound of a coupled linear problem whose unconstrained optimum
    # lies outside the box. Where the gradient points inward for a component but the
    # Newton-type step points outward, that component must be pinned and the step
    # re-solved; clamping alone bends the step and can leave a zero feasible fraction.
    stalled = []
    for seed in range(40):
        A, b = _linear(seed=seed, m=6, p=4, cond=30.0)
        x = torch.nn.Parameter(torch.zeros(4, dtype=DT))
        opt = cls([{"params": [x], "lower": 0.0}])
        closure = lambda: A @ x - b  # noqa: E731
        start = (closure() ** 2).sum().item()
        grad = 2 * A.T @ (A @ x.detach() - b)
        if not (grad < 0).any():  # already optimal on the bound: nothing to gain
            continue
        for _ in range(3):
            opt.step(closure)
        assert (x.detach() >= 0).all()
        if (closure() ** 2).sum().item() >= start * (1 - 1e-9):
            stalled.append(seed)
    assert not stalled, f"no progress from the bound for seeds {stalled}"


def test_a_leaf_without_an_update_rule_is_rejected_at_construction():
    from difftune_torch.optim import LeastSquaresOptimizer

    class NoRule(LeastSquaresOptimizer):
        pass

    with pytest.raises(TypeError, match="NoRule must override compute_step"):
        NoRule([torch.nn.Parameter(torch.zeros(2, dtype=DT))], {})


def _one_dimensional(loss_of, grad, gram, calls=None):
    """A closure on x (1,) whose model is fixed (g, G) and whose true loss is ``loss_of(x)``."""

    def closure():
        if calls is not None:
            calls.append(x.item())
        return QuadraticModel(
            torch.tensor(loss_of(x.item()), dtype=DT), torch.tensor([grad], dtype=DT), torch.tensor([[gram]], dtype=DT)
        )

    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    return x, closure


def test_line_search_backtrack_is_the_parabola_minimiser():
    # true loss 1 − x + 4x² (minimiser 1/8); the model's curvature 1/4 of it: α* = 0.5 (x = 0.5, loss rises).
    # The parabola through L(0) = 1, slope gᵀs = −0.5 and L(0.5) = 1.5 is the true loss: r = 1/4, x = 1/8.
    x, closure = _one_dimensional(lambda v: 1 - v + 4 * v * v, -1.0, 1.0)
    opt = LS([x], warm_start=False)
    opt.step(closure)
    info = opt.last_step_info()
    assert info.accepted and info.n_evals == 3
    assert x.item() == pytest.approx(0.125, rel=1e-12)


def test_line_search_backtrack_factor_is_clamped_to_a_tenth_and_a_half():
    # a tiny rise gives r → 0.5⁻ (halving), a huge one r → 0⁺, clamped at 0.1
    x, closure = _one_dimensional(lambda v: 1 + 1e-9 if v > 0.4 else 1 - v, -1.0, 1.0)
    opt = LS([x], warm_start=False)
    opt.step(closure)
    assert x.item() == pytest.approx(0.25)  # α* = 0.5 rejected, r = 0.5 / (2 (0.5 + 1e-9)), 0.25 accepted
    x, closure = _one_dimensional(lambda v: 1 - v + (1e6 * v * v if v > 0.1 else 0.0), -1.0, 1.0)
    opt = LS([x], warm_start=False)
    opt.step(closure)
    assert x.item() == pytest.approx(0.05)  # 0.5 rejected, r ≈ 2e-6 → 0.1; 0.05 is below the cliff


def test_line_search_warm_start_begins_at_twice_the_last_accepted_fraction():
    # the true curvature is 8 times the model's at every point, so α* overshoots 8-fold every step
    true_curvature = 8.0

    def loss_of(v):
        return 1 - v + true_curvature * v * v

    calls = []
    x, closure = _one_dimensional(loss_of, -1.0, 1.0, calls)
    opt = LS([x])
    opt.step(closure)  # α* = 0.5 rejected, the parabola gives the true minimiser 1/16: fraction 1/8
    first = opt.last_step_info()
    fraction = opt.state[x]["accepted_factor"].item()
    assert first.accepted and fraction < 0.25
    calls.clear()
    x.data.zero_()
    opt.step(closure)
    # the next step's first trial is 2 × fraction × α* (x measured from 0 again)
    assert calls[1] == pytest.approx(2 * fraction * 0.5)
    off = LS([x], warm_start=False)
    calls.clear()
    x.data.zero_()
    off.step(closure)
    assert calls[1] == pytest.approx(0.5)


def test_line_search_after_a_failed_step_starts_below_its_last_trial():
    x, closure = _one_dimensional(lambda v: 1.0 if v == 0.0 else 2.0, -1.0, 1.0)
    opt = LS([x], max_backtracks=2)
    calls = []
    opt.step(lambda: (calls.append(x.item()), closure())[1])
    tried = calls[1:]
    assert opt.last_step_info().decision == "rejected" and len(tried) == 3
    calls.clear()
    opt.step(lambda: (calls.append(x.item()), closure())[1])
    assert 0 < calls[1] < min(tried)  # not the same failing points again


def test_trial_points_are_evaluated_loss_only_through_a_model_closure():
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    asked = []

    def loss():
        return torch.tensor(1 - x.item() + x.item() ** 2, dtype=DT)

    class Parabola(ModelClosure):
        def model(self):
            asked.append("model")
            return QuadraticModel(
                loss(), torch.tensor([-1.0 + 2 * x.item()], dtype=DT), torch.tensor([[1.0]], dtype=DT)
            )

        def loss(self):
            asked.append("loss")
            return loss()

    opt = LS([x])
    opt.step(Parabola())
    assert asked == ["model", "loss"] and opt.last_step_info().accepted

    class ThreeLosses(Parabola):
        def loss(self):
            return torch.zeros(3, dtype=DT)

    x.data.zero_()
    with pytest.raises(ValueError, match=r"ThreeLosses\.loss\(\) at the trial point .* shape \(\)"):
        LS([x]).step(ThreeLosses())
    assert x.item() == 0.0  # restored
