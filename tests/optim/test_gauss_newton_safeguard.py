"""GaussNewton(safeguard=True), the default: an Armijo line search along the Gauss-Newton direction with a
bound on the step and a fallback to fewer singular directions; honest stalls."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import GN, NonFiniteLossError, QuadraticModel, gauss_newton_spectrum, solve_least_squares
from difftune_torch.optim.problem_sets import mgh_problems, nist_problems
from tests.optim.helpers import DT


def _run(problem, budget=None, **options):
    """GN on a test problem until it stops or the budget of ``100·(n+1)`` closure calls is spent."""
    x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
    opt = GN([x], **options)
    budget = budget or 100 * (problem.n + 1)
    calls = 0
    while calls < budget:
        opt.step(lambda: problem.residual(x))
        info = opt.last_step_info()
        calls += info.n_evals
        if info.status != "running":
            break
    with torch.no_grad():
        return float((problem.residual(x) ** 2).sum()), info, calls


def test_the_spectrum_recombines_to_the_gauss_newton_step_and_its_truncations():
    g = torch.Generator().manual_seed(3)
    J = torch.randn(1, 7, 3, generator=g, dtype=DT) * torch.tensor([1.0, 1e-2, 1e-4], dtype=DT)
    r = torch.randn(1, 7, generator=g, dtype=DT)
    factor = QuadraticModel((r * r).sum(-1), 2.0 * torch.einsum("bm,bmp->bp", r, J), factor=J, qtr=r)
    gram = QuadraticModel(factor.loss, factor.grad, J.transpose(-1, -2) @ J)
    for model in (factor, gram):
        basis, coeff, rank = gauss_newton_spectrum(model)
        assert rank.tolist() == [3]
        torch.testing.assert_close(-(basis @ coeff[..., None])[..., 0], solve_least_squares(model), rtol=1e-8, atol=0)
    # ε₁ minimises ‖J ε + r‖ over the dominant right singular direction v₁: −(u₁ᵀr/σ₁) v₁
    u, s, vh = torch.linalg.svd(J[0], full_matrices=False)
    basis, coeff, _ = gauss_newton_spectrum(factor)
    torch.testing.assert_close(-basis[0, :, 0] * coeff[0, 0], -(u[:, 0] @ r[0]) / s[0] * vh[0], rtol=1e-12, atol=0)


def test_a_rising_step_is_shrunk_by_the_interpolated_factor():
    # r = atan(x) from x = 2: the full step −atan(2)(1 + 2²) lands at x ≈ −3.54, where |atan| is larger; the
    # parabola through L(2), the slope gᵀs and the trial loss puts the second trial at its minimiser
    full = -5.0 * math.atan(2.0)
    loss0 = math.atan(2.0) ** 2
    slope = -2.0 * loss0  # gᵀs = 2 r J s along the full step
    actual = loss0 - math.atan(2.0 + full) ** 2
    t = slope / (2.0 * (slope + actual))
    assert 0.1 < t < 0.5  # inside the safeguard interval
    x = torch.nn.Parameter(torch.tensor([2.0], dtype=DT))
    opt = GN([x], max_step=None)
    opt.step(lambda: torch.atan(x))
    info = opt.last_step_info()
    assert info.decision == "accepted" and info.n_evals == 3  # start point, full step (rejected), t
    assert x.item() == pytest.approx(2.0 + t * full, rel=1e-12)
    assert opt.state[x]["next_fraction"].item() == pytest.approx(min(1.0, 2.0 * t), rel=1e-12)

    plain = torch.nn.Parameter(torch.tensor([2.0], dtype=DT))
    paper = GN([plain], safeguard=False)
    paper.step(lambda: torch.atan(plain))
    assert plain.item() == pytest.approx(2.0 + full, rel=1e-12)  # the paper's variant takes the full step
    assert paper.last_step_info().n_evals == 1


def test_a_decrease_below_the_armijo_fraction_of_the_prediction_is_rejected():
    # the model at x = 0 is L = 1, g = −2, G = 1 (step 1, predicted reduction 1); the true loss falls by only
    # 1e-5 at x = 1 (rejected: below c₁ = 1e-4 of the prediction) and follows the model up to x = 0.6
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = GN([x], max_step=None)

    def closure():
        v = float(x.detach())
        loss = (1.0 - v) ** 2 if v <= 0.6 else 1.0 - 1e-5 * v
        return QuadraticModel(torch.tensor(loss, dtype=DT), torch.tensor([-2.0], dtype=DT), torch.eye(1, dtype=DT))

    opt.step(closure)
    info = opt.last_step_info()
    assert info.decision == "accepted" and info.n_evals == 3
    assert x.item() == 0.5  # the decrease at 1 was too small; half the step meets the test
    assert info.actual_reduction == pytest.approx(0.75) and info.predicted_reduction == pytest.approx(0.75)


def test_the_step_is_bounded_relative_to_the_scaled_parameters():
    # r = atan(x) from x = 2: D = |J| = 1/5, ‖Dθ‖ = 0.4, so the step is at most 0.2·0.4 in the scaled norm,
    # 0.4 in θ
    x = torch.nn.Parameter(torch.tensor([2.0], dtype=DT))
    opt = GN([x], max_step=0.2)
    opt.step(lambda: torch.atan(x))
    info = opt.last_step_info()
    assert info.decision == "accepted" and info.n_evals == 2
    assert x.item() == pytest.approx(1.6, rel=1e-12)


def test_the_subspace_fallback_drops_a_direction_the_loss_does_not_follow():
    # J = diag(1, 1e-3) at 0: the Gauss-Newton step (1, −1) is dominated by the small singular value, and the
    # x₁² term makes every fraction of it above 1e-4 raise the loss; along the dominant direction alone the
    # step lands on x₀ = 1 at once
    def residual(x):
        return torch.stack([x[0] - 1.0, 1e-3 * x[1] + 1e-3 + 1e6 * x[1] ** 2])

    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = GN([x], max_step=None)
    opt.step(lambda: residual(x))
    info = opt.last_step_info()
    assert info.decision == "accepted"
    torch.testing.assert_close(x.detach(), torch.tensor([1.0, 0.0], dtype=DT), rtol=0, atol=1e-15)

    y = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    without = GN([y], max_step=None, subspace=False)
    without.step(lambda: residual(y))
    assert without.last_step_info().decision == "accepted"
    assert y[0].item() < 1e-3  # the full direction only allows a sliver of the step


def test_after_the_last_subspace_direction_fails_the_full_direction_is_shrunk_on():
    # J = diag(1, 1e-3) at 0 and r = (1e-6, 1e-3): the full direction (−1e-6, −1) lowers the loss only below
    # t ≈ 1e-4, the dominant direction (−1e-6, 0) only below t ≈ 1e-6 (the 1e12·x₀² term); after both fell
    # below 1e-3 the full direction is taken up again where it was left and accepted near t = 5e-5
    def residual(x):
        return torch.stack([x[0] + 1e-6 + 1e12 * x[0] ** 2, 1e-3 * x[1] + 1e-3 + 10.0 * x[1] ** 2])

    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = GN([x], max_step=None)
    opt.step(lambda: residual(x))
    info = opt.last_step_info()
    assert info.decision == "accepted"
    assert -1e-4 < x[1].item() < -1e-5  # along the full direction (the dominant one leaves x₁ at 0)
    assert info.actual_reduction > 1e-11  # the dominant direction's best gain is below 1e-18


def test_the_safeguarded_step_never_raises_the_loss_where_the_full_step_leaves_the_finite_region():
    """BoxBOD from NIST's first start: the full Gauss-Newton step overflows the exponential."""
    problem = next(p for p in nist_problems(("BoxBOD",)) if p.start == "start 1")

    def run(**options):
        x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
        opt = GN([x], **options)
        losses = []
        for _ in range(20):
            losses.append(float(opt.step(lambda: problem.residual(x))))
            if opt.last_step_info().status != "running":
                break
        return losses, opt.last_step_info()

    with pytest.raises(NonFiniteLossError):
        run(safeguard=False)
    losses, info = run()
    assert all(b <= a for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < losses[0] and math.isfinite(losses[-1])


@pytest.mark.parametrize(("name", "start"), [("Rat43", "start 1"), ("MGH09", "start 1"), ("Eckerle4", "start 1")])
def test_solves_the_nist_cases_the_halving_safeguard_missed(name, start):
    problem = next(p for p in nist_problems((name,)) if p.start == start)
    f, info, _ = _run(problem)
    assert f <= problem.f_min * (1 + 1e-6), (f, info.message)  # the certified RSS, as the benchmark counts it
    assert info.status == "converged"


def test_every_trial_failing_keeps_theta_and_reports_rejected():
    # a model whose predicted descent direction raises the true loss at every scale
    x = torch.nn.Parameter(torch.tensor([1.0], dtype=DT))
    opt = GN([x], max_backtracks=3, max_step=None)

    def closure():
        loss = (x.detach() ** 2).sum()
        return QuadraticModel(loss, torch.tensor([-2.0], dtype=DT), torch.tensor([[1.0]], dtype=DT))

    opt.step(closure)
    info = opt.last_step_info()
    assert info.decision == "rejected" and info.n_evals == 1 + 4
    assert x.item() == 1.0
    # every trial rose; each shrink is the parabola's minimiser, 1/(4 + t) for the loss (1 + t)² against the
    # claimed slope −2t, and the next step goes on at half the last fraction tried
    t = 1.0
    for _ in range(3):
        t = t / (4.0 + t)
    assert opt.state[x]["next_fraction"].item() == pytest.approx(0.5 * t, rel=1e-12)


def test_accepted_steps_that_stop_moving_theta_end_as_a_collapse_not_at_the_budget():
    # Chebyquad (n = 8): the accepted steps shrink below max(xtol, eps)·‖Dθ‖ while the Gauss-Newton step does
    # not (xtol cannot fire); three in a row end the run with the cause, long before the budget of 900 calls
    problem = next(p for p in mgh_problems() if p.name.startswith("Chebyquad"))
    _, info, calls = _run(problem)
    assert (info.status, info.stop_test) == ("stalled", "step_collapse")
    assert "accepted steps in a row" in info.message and calls < 300


def test_the_paper_variant_reports_an_asymptote_as_degenerate_not_converged():
    # MGH10 (Meyer) from NIST's first start: the full steps run to b₂, b₃ ~ 1e56, where the model is the
    # constant b₁ and J has lost rank; the cosine test holds there, but no minimum is attained
    problem = next(p for p in nist_problems(("MGH10",)) if p.start == "start 1")
    f, info, _ = _run(problem, safeguard=False)
    assert f > 1e9
    assert (info.status, info.stop_test) == ("stalled", "degenerate"), info.message


def test_state_dict_round_trips_mid_run():
    problem = next(p for p in nist_problems(("Rat43",)) if p.start == "start 1")
    x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
    opt = GN([x])
    for _ in range(3):
        opt.step(lambda: problem.residual(x))
    saved, theta = opt.state_dict(), x.detach().clone()
    y = theta.clone().requires_grad_(True)
    other = GN([y])
    other.load_state_dict(saved)
    for _ in range(2):
        opt.step(lambda: problem.residual(x))
        other.step(lambda: problem.residual(y))
    assert torch.equal(x.detach(), y.detach())
    assert torch.equal(opt.state[x]["next_fraction"], other.state[y]["next_fraction"])


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"safeguard": 1}, "'safeguard' must be a bool"),
        ({"subspace": "yes"}, "'subspace' must be a bool"),
        ({"max_backtracks": -1}, "'max_backtracks'"),
        ({"max_step": 0.0}, "'max_step' must be a positive"),
        ({"max_step": -1.0}, "'max_step' must be a positive"),
        ({"max_step": "big"}, "'max_step' must be a number"),
    ],
)
def test_options_are_validated(options, match):
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    with pytest.raises(ValueError, match=match):
        GN([x], **options)


def test_batched_problems_keep_their_own_fractions():
    # two batched 1-D problems r = atan(x): from x = 2 the full step fails and the interpolated one is taken;
    # from x = 0.5 the full step is taken at once. Each problem's next step starts from twice its own fraction.
    x = torch.nn.Parameter(torch.tensor([[2.0], [0.5]], dtype=DT))
    opt = GN([x], max_step=None)

    def closure():
        with torch.enable_grad():
            r = torch.atan(x[:, 0])
        d = 1.0 / (1.0 + x.detach()[:, 0] ** 2)
        return QuadraticModel(r.detach() ** 2, (2.0 * r.detach() * d)[:, None], (d * d)[:, None, None])

    opt.step(closure)
    assert opt.last_step_info().decision == ("accepted", "accepted")
    full = -5.0 * math.atan(2.0)
    slope, actual = -2.0 * math.atan(2.0) ** 2, math.atan(2.0) ** 2 - math.atan(2.0 + full) ** 2
    t = slope / (2.0 * (slope + actual))
    assert opt.state[x]["next_fraction"].tolist() == pytest.approx([2.0 * t, 1.0])
    assert x[0, 0].item() == pytest.approx(2.0 + t * full, rel=1e-12)
    assert x[1, 0].item() == pytest.approx(0.5 - 1.25 * math.atan(0.5), rel=1e-12)
