"""Stopping tests: every status path reached for real, and what a stopped optimizer does next."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import (
    ALM,
    BFGS,
    GN,
    LS,
    DampedBFGS,
    LevenbergMarquardt,
    ModelClosure,
    QuadraticModel,
)
from difftune_torch.optim.problem_sets import mgh_problems
from tests.optim.helpers import DT, OPTIMIZERS, exp_fit_data, exp_residuals


def _linear(m=8, p=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(m, p, generator=g, dtype=DT), torch.randn(m, generator=g, dtype=DT)


def _fit(cls, steps=60, start=(1.0, 0.5), **kw):
    t, y = exp_fit_data()
    ab = torch.nn.Parameter(torch.tensor(start, dtype=DT))
    c = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = cls([ab, c], **kw)
    for _ in range(steps):
        opt.step(lambda: exp_residuals(ab, c, t, y))
        if opt.last_step_info().status != "running":
            break
    return opt, ab, c


def test_gtol_fires_at_the_least_squares_solution():
    A, b = _linear()
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = GN([x])
    opt.step(lambda: A @ x - b)  # exact in one step
    assert opt.last_step_info().status == "running"
    opt.step(lambda: A @ x - b)
    info = opt.last_step_info()
    assert (info.status, info.stop_test, info.decision) == ("converged", "gtol", "converged")
    assert "gtol" in info.message and info.step_norm == 0.0


@pytest.mark.parametrize("cls", [ALM, DampedBFGS])
def test_ftol_fires_on_a_curve_fit_with_residual_at_the_optimum(cls):
    opt, *_ = _fit(cls, 200, xtol=0.0, gtol=0.0)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("converged", "ftol")
    assert info.accepted and 0 <= info.actual_reduction <= 1e-8 * info.loss


def test_ftol_of_a_method_without_trial_evaluations_is_judged_at_the_next_step():
    # from (1, 0.5) the full steps run off to a → 0, b → −11, where J lost rank (a "degenerate" stall);
    # from (2, 1) they reach the minimum
    opt, _ab, _ = _fit(GN, 60, start=(2.0, 1.0), safeguard=False, xtol=0.0, gtol=0.0)
    info = opt.last_step_info()
    assert (info.status, info.stop_test, info.decision) == ("converged", "ftol", "converged")
    assert info.step_norm == 0.0 and info.n_evals == 1


def test_ftol_where_j_lost_rank_on_the_way_is_a_degenerate_stall_not_convergence():
    # from (1, 0.5) the paper's full steps run off to a → 0, b → −11: the model is the constant c, the loss
    # 12.7 (the minimum is 1.4e-3), cond(J) ~ 1e16, and the steps no longer lower the loss
    opt, ab, _ = _fit(GN, 60, safeguard=False, xtol=0.0, gtol=0.0)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("stalled", "degenerate"), info.message
    assert info.loss > 10.0 and abs(ab[0].item()) < 1e-10
    assert "pseudo-rank 2, 3 at the start" in info.message


def test_xtol_fires_when_the_steps_become_negligible():
    opt, *_ = _fit(ALM, 200, ftol=0.0, gtol=0.0, xtol=1e-6)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("converged", "xtol")
    assert "xtol" in info.message


def test_defaults_stop_a_curve_fit_near_its_optimum():
    opt, ab, _c = _fit(ALM, 200)
    tight, ab2, _c2 = _fit(ALM, 200, ftol=1e-15, xtol=1e-15, gtol=1e-15)
    assert opt.last_step_info().status == "converged"
    assert opt.last_step_info().n_steps < tight.last_step_info().n_steps
    torch.testing.assert_close(ab.detach(), ab2.detach(), rtol=1e-4, atol=0)


def test_zero_step_stalls_when_the_model_has_no_curvature():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LS([x])
    opt.step(lambda: QuadraticModel(torch.tensor(1.0, dtype=DT), torch.ones(2, dtype=DT), torch.zeros(2, 2, dtype=DT)))
    info = opt.last_step_info()
    assert (info.status, info.stop_test, info.decision) == ("stalled", "zero_step", "rejected")
    assert "curvature" in info.message


def test_a_plateau_where_j_vanishes_stalls_rather_than_converges():
    # r = exp(−x²) − 1 far out: J underflows to exactly 0 at a loss of about 1
    x = torch.nn.Parameter(torch.tensor([40.0], dtype=DT))
    opt = ALM([x])
    opt.step(lambda: torch.exp(-x * x) - 1.0)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("stalled", "flat") and "plateau" in info.message


def _lying_model(x):
    """The model promises a descent along −g, the true loss rises in every direction by √|x| (far above
    round-off even for the shortest trial)."""
    return QuadraticModel(1.0 + x.detach().abs().sum().sqrt(), torch.ones(2, dtype=DT), torch.eye(2, dtype=DT))


def test_step_collapse_when_every_backtrack_fails():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LS([x], max_backtracks=30)
    opt.step(lambda: _lying_model(x))
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("stalled", "step_collapse")
    assert "finite differences" in info.message and x.tolist() == [0.0, 0.0]


def test_no_progress_after_stall_after_rejected_steps():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LS([x], max_backtracks=0)  # one trial per step, never shorter than the last: no collapse
    statuses = []
    for _ in range(5):
        opt.step(lambda: _lying_model(x))
        statuses.append(opt.last_step_info().status)
    assert statuses[: opt.stall_after - 1] == ["running"] * (opt.stall_after - 1)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("stalled", "no_progress")
    assert f"{opt.stall_after} steps in a row" in info.message


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_a_stopped_optimizer_does_not_move_and_costs_one_loss_only_evaluation(name):
    A, b = _linear(seed=3)
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = OPTIMIZERS[name]([x], ftol=1e-6, xtol=1e-6)
    for _ in range(300):
        opt.step(lambda: A @ x - b)
        if opt.last_step_info().status != "running":
            break
    status = opt.last_step_info().status
    assert status in ("converged", "stalled")
    before = x.detach().clone()
    calls = []

    class Linear(ModelClosure):
        def model(self):
            calls.append("model")
            return A @ x - b

        def loss(self):
            calls.append("loss")
            return ((A @ x.detach() - b) ** 2).sum()

    closure = Linear()
    loss = opt.step(closure)
    assert calls == ["loss"] and torch.equal(x.detach(), before)
    assert float(loss) == pytest.approx(float(((A @ before - b) ** 2).sum()))
    assert opt.last_step_info().status == status and opt.last_step_info().n_evals == 1
    opt.resume()
    opt.step(closure)
    assert len(calls) >= 2 and calls[1] == "model"  # a full evaluation again


def test_stop_state_round_trips_through_state_dict():
    opt, ab, c = _fit(ALM, 200)
    clone = ALM([torch.nn.Parameter(ab.detach().clone()), torch.nn.Parameter(c.detach().clone())])
    clone.load_state_dict(opt.state_dict())
    st = clone.state[clone.param_groups[0]["params"][0]]
    assert st["stop_code"].dtype == torch.long and int(st["stop_code"][0]) != 0


def test_batched_problems_stop_one_by_one():
    # problem 0 is at its solution (zero gradient), problem 1 is not
    x = torch.nn.Parameter(torch.zeros(2, 2, dtype=DT))
    opt = LevenbergMarquardt([x], damping=1.0)
    g = torch.tensor([[0.0, 0.0], [1.0, -1.0]], dtype=DT)
    opt.step(lambda: QuadraticModel(torch.tensor([1.0, 2.0], dtype=DT), g, torch.eye(2, dtype=DT).expand(2, 2, 2)))
    info = opt.last_step_info()
    assert info.status == ("converged", "running") and info.stop_test == ("gtol", None)
    assert x[0].tolist() == [0.0, 0.0] and x[1].abs().sum() > 0


def test_paper_bfgs_on_a_convex_problem_converges_rather_than_stalls():
    A, b = _linear(seed=4)
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = BFGS([x])
    for _ in range(100):
        opt.step(lambda: A @ x - b)
        if opt.last_step_info().status != "running":
            break
    info = opt.last_step_info()
    assert info.status == "converged", info.message
    torch.testing.assert_close(x.detach(), torch.linalg.lstsq(A, b).solution, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad", [-1e-3, 1.0, math.nan, "tight"])
@pytest.mark.parametrize("key", ["ftol", "xtol", "gtol"])
def test_tolerances_are_validated(key, bad):
    with pytest.raises(ValueError, match=key):
        ALM([torch.nn.Parameter(torch.zeros(1, dtype=DT))], **{key: bad})


def test_a_step_kept_short_by_the_damping_is_not_convergence():
    # Meyer's problem (MGH #10; NIST MGH10, start 1): from (2, 4e5, 2.5e4) the damped steps are ~1e-8 of ‖θ‖
    # while the Gauss-Newton step is 1e4 of it; xtol and ftol must not fire there (they once did, at F = 1.4e9)
    y = torch.tensor(
        [34780, 28610, 23650, 19630, 16370, 13720, 11540, 9744, 8261, 7030, 6005, 5147, 4427, 3820, 3307, 2872],
        dtype=DT,
    )
    t = 45.0 + 5.0 * torch.arange(1, 17, dtype=DT)
    b = torch.nn.Parameter(torch.tensor([2.0, 4e5, 2.5e4], dtype=DT))
    opt = ALM([b])
    for _ in range(10):
        opt.step(lambda: b[0] * torch.exp(b[1] / (t + b[2])) - y)
        assert opt.last_step_info().status == "running", opt.last_step_info().message


def test_alm_at_a_local_minimum_lost_in_round_off_reports_a_collapse_with_the_cosine():
    """Moré–Garbow–Hillstrom's trigonometric function from its standard start: ALM reaches the local minimum
    2.79506e-5 (scipy stops there too), where the gradient cosine stalls just above gtol; the damping then
    grows until the step vanishes. That is a collapse of the trial steps, not a rule that gives no step."""

    p = next(q for q in mgh_problems() if q.name.startswith("Trigonometric"))
    x = torch.tensor(p.x0, dtype=DT, requires_grad=True)
    opt = ALM([x])
    for _ in range(100):
        opt.step(lambda: p.residual(x))
        info = opt.last_step_info()
        if info.status != "running":
            break
    assert float((p.residual(x.detach()) ** 2).sum()) == pytest.approx(2.79506e-5, rel=1e-5)
    assert (info.status, info.stop_test) == ("stalled", "step_collapse"), info.message
    assert "gradient cosine at the start point was" in info.message


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_an_optimum_on_a_bound_is_converged_by_gtol_not_a_plateau(name):
    # y = a·t fitted to y = 2t with a <= 1: the optimum is a = 1 on the bound, where the projected
    # gradient is zero (the gradient only pushes a against its bound): gtol, not "flat"
    t = torch.linspace(0.0, 1.0, 11, dtype=DT)
    a = torch.nn.Parameter(torch.tensor([0.5], dtype=DT))
    opt = OPTIMIZERS[name]([{"params": [a], "upper": 1.0}])
    for _ in range(30):
        opt.step(lambda: a * t - 2.0 * t)
        info = opt.last_step_info()
        if info.status != "running":
            break
    assert a.item() == 1.0
    assert (info.status, info.stop_test) == ("converged", "gtol"), info.message
    assert "against their bounds" in info.message


def test_a_loss_at_its_round_off_floor_converges_by_the_roundoff_test():
    # L = 1 + (x − 1)² at x = 1 + 3e-8: the gradient cosine 3e-8 is above gtol, and the Gauss-Newton step
    # removes (x − 1)² = 9e-16 of a loss of 1, below its rounding (10 ulps); the loss as evaluated rises by
    # 8 ulps at every call (round-off noise larger than that reduction), so every trial fails
    x = torch.nn.Parameter(torch.tensor([1.0 + 3e-8], dtype=DT))
    calls = []

    def closure():
        calls.append(None)
        d = x.detach() - 1.0
        loss = 1.0 + (d * d).sum() + 8 * len(calls) * torch.finfo(DT).eps
        return QuadraticModel(loss, 2.0 * d, torch.eye(1, dtype=DT))

    opt = LS([x], max_backtracks=30)
    opt.step(closure)
    info = opt.last_step_info()
    assert (info.status, info.stop_test) == ("converged", "roundoff"), info.message
    assert "rounding of the loss" in info.message and x.item() == 1.0 + 3e-8


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_a_convergence_on_a_model_marked_untrusted_is_a_model_untrusted_stall(name):
    a, b = _linear()
    x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
    opt = OPTIMIZERS[name]([x])

    def closure():
        model = QuadraticModel.from_residuals(a @ x.detach() - b, a)
        model.untrusted = torch.tensor(True)
        return model

    for _ in range(60):
        opt.step(closure)
        info = opt.last_step_info()
        if info.status != "running":
            break
    assert (info.status, info.stop_test) == ("stalled", "model_untrusted"), info.message
    assert "cannot be trusted" in info.message
