"""Conformance suite: every least-squares optimizer, same contract."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from difftune_torch.optim import (
    BFGS,
    LS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    GaussNewton,
    LeastSquaresOptimizer,
    LevenbergMarquardt,
    LineSearch,
    NonFiniteLossError,
    QuadraticModel,
    StepInfo,
)
from tests.optim.helpers import DT, OPTIMIZERS, exp_fit_data, exp_model, exp_residuals

ALL = list(OPTIMIZERS)


def _fit_params(batch=None):
    shape = (batch,) if batch else ()
    ab = torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT).expand(*shape, 2).clone())
    c = torch.nn.Parameter(torch.zeros(*shape, 1, dtype=DT))
    return ab, c


def _run(opt, ab, c, t, y, steps, batched=False):
    if batched:
        closure = lambda: exp_model(ab.detach(), c.detach(), t, y)  # noqa: E731
    else:
        closure = lambda: exp_residuals(ab, c, t, y)  # noqa: E731
    losses = [opt.step(closure) for _ in range(steps)]
    return losses


@pytest.mark.parametrize("name", ALL)
def test_is_a_torch_optimizer(name):
    ab, c = _fit_params()
    opt = OPTIMIZERS[name]([ab, c])
    assert isinstance(opt, torch.optim.Optimizer)
    assert isinstance(opt, LeastSquaresOptimizer)
    assert opt.last_step_info() is None


@pytest.mark.parametrize("name", ALL)
def test_step_returns_start_loss_and_info(name):
    t, y = exp_fit_data()
    ab, c = _fit_params()
    opt = OPTIMIZERS[name]([ab, c])
    start = (exp_residuals(ab, c, t, y) ** 2).sum().detach()
    loss = opt.step(lambda: exp_residuals(ab, c, t, y))
    assert isinstance(loss, torch.Tensor) and loss.shape == ()
    torch.testing.assert_close(loss, start)
    info = opt.last_step_info()
    assert isinstance(info, StepInfo)
    assert info.decision in ("accepted", "rejected", "converged")
    assert info.n_steps == 1 and info.n_evals >= 1
    assert info.n_accepted + info.n_rejected <= 1
    assert isinstance(info.predicted_reduction, float) and info.predicted_reduction >= 0
    assert isinstance(info.accepted, bool)
    if info.actual_reduction is not None:
        assert isinstance(info.actual_reduction, float)


@pytest.mark.parametrize("name", ALL)
def test_state_dict_round_trip_resumes_identically(name):
    t, y = exp_fit_data(batch=3)
    ab, c = _fit_params(batch=3)
    opt = OPTIMIZERS[name]([{"params": [ab], "lower": 0.2}, {"params": [c]}])
    _run(opt, ab, c, t, y, 3, batched=True)
    saved = copy.deepcopy(opt.state_dict())
    ab2, c2 = (torch.nn.Parameter(p.detach().clone()) for p in (ab, c))
    _run(opt, ab, c, t, y, 4, batched=True)

    fresh = OPTIMIZERS[name]([{"params": [ab2], "lower": 0.2}, {"params": [c2]}])
    fresh.load_state_dict(saved)
    _run(fresh, ab2, c2, t, y, 4, batched=True)
    torch.testing.assert_close(ab2, ab, rtol=0, atol=1e-12)
    torch.testing.assert_close(c2, c, rtol=0, atol=1e-12)
    a, b = opt.last_step_info(), fresh.last_step_info()
    assert a.decision == b.decision and a.n_steps == b.n_steps
    torch.testing.assert_close(a.n_accepted, b.n_accepted)


@pytest.mark.parametrize("name", ALL)
def test_bounds_hold_after_every_step(name):
    # the unconstrained optimum (a ≈ 2.5, b ≈ 1.5, c ≈ 0.5) lies outside this box
    t, y = exp_fit_data()
    ab, c = _fit_params()
    lower_ab, upper_ab = torch.tensor([0.5, 0.2], dtype=DT), torch.tensor([2.0, 1.2], dtype=DT)
    opt = OPTIMIZERS[name](
        [{"params": [ab], "lower": lower_ab, "upper": upper_ab}, {"params": [c], "lower": -1.0, "upper": 0.3}]
    )
    for _ in range(15):
        opt.step(lambda: exp_residuals(ab, c, t, y))
        assert (ab >= lower_ab).all() and (ab <= upper_ab).all()
        assert (c >= -1.0).all() and (c <= 0.3).all()
        assert torch.isfinite(ab).all() and torch.isfinite(c).all()


@pytest.mark.parametrize("name", ALL)
def test_pinned_component_stays_and_others_move(name):
    # minimise (x0 + 1)² + (x1 − 2)²: x0 is pinned at its lower bound 0, x1 free
    x = torch.nn.Parameter(torch.tensor([0.0, 0.0], dtype=DT))
    opt = OPTIMIZERS[name]([{"params": [x], "lower": 0.0}])
    opt.step(lambda: torch.stack([x[0] + 1.0, x[1] - 2.0]))
    assert x[0].item() == 0.0
    if name in ("LM", "ALM-damping"):  # the damping shortens the step a little
        assert 1.9 < x[1].item() <= 2.0
    elif name == "ALM-TR":  # Δ₀ = 1 where θ₀ = 0 (D = 1 here): the step ends within 10 % of the radius
        assert 0.9 <= x[1].item() <= 1.1
    elif name == "ALM":  # scipy trf's rules: Δ₀ = 1 where θ₀ = 0, the damped step rescaled onto the radius
        assert x[1].item() == pytest.approx(1.0, abs=1e-12)
    else:  # the whole step length goes to the free component: exact on this model
        assert x[1].item() == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize("name", ALL)
def test_nonfinite_loss_at_current_point_raises_and_leaves_params(name):
    ab, c = _fit_params()
    before = ab.detach().clone()
    opt = OPTIMIZERS[name]([ab, c])
    with pytest.raises(NonFiniteLossError, match="not finite"):
        opt.step(lambda: torch.cat([ab * float("nan"), c]))
    torch.testing.assert_close(ab.detach(), before)
    # batched model: the message names the problem
    abb, cb = _fit_params(batch=3)
    opt = OPTIMIZERS[name]([abb, cb])
    loss = torch.tensor([1.0, math.inf, 2.0], dtype=DT)
    model = QuadraticModel(loss, torch.ones(3, 3, dtype=DT), torch.eye(3, dtype=DT).expand(3, 3, 3))
    with pytest.raises(NonFiniteLossError, match=r"problem\(s\) \[1\]") as err:
        opt.step(lambda: model)
    assert err.value.problems == [1]
    assert isinstance(err.value, ValueError)
    assert (abb == 1.0).sum() == 3


@pytest.mark.parametrize("name", ALL)
def test_zero_gradient_takes_no_step(name):
    x = torch.nn.Parameter(torch.tensor([1.0, 2.0], dtype=DT))
    opt = OPTIMIZERS[name]([x])
    calls = []

    def closure():
        calls.append(1)
        return QuadraticModel(torch.tensor(3.0, dtype=DT), torch.zeros(2, dtype=DT), torch.eye(2, dtype=DT))

    for _ in range(2):
        opt.step(closure)
        info = opt.last_step_info()
        assert info.decision == "converged" and info.step_norm == 0.0 and not info.accepted
    assert x.tolist() == [1.0, 2.0]
    assert len(calls) == 2  # no trial evaluations


@pytest.mark.parametrize("name", ALL)
def test_batched_model_equals_separate_optimizers(name):
    batch = 3
    t, y = exp_fit_data(batch=batch, seed=3)
    ab, c = _fit_params(batch=batch)
    opt = OPTIMIZERS[name]([{"params": [ab], "lower": 0.3}, {"params": [c]}])
    _run(opt, ab, c, t, y, 6, batched=True)
    info = opt.last_step_info()
    assert info.predicted_reduction.shape == (batch,) and len(info.decision) == batch
    for b in range(batch):
        abs_, cs = _fit_params()
        single = OPTIMIZERS[name]([{"params": [abs_], "lower": 0.3}, {"params": [cs]}])
        for _ in range(6):
            single.step(
                lambda: exp_model(abs_.detach()[None], cs.detach()[None], t, y[b : b + 1]).__class__(
                    *(
                        v[0]
                        for v in (
                            exp_model(abs_.detach()[None], cs.detach()[None], t, y[b : b + 1]).loss,
                            exp_model(abs_.detach()[None], cs.detach()[None], t, y[b : b + 1]).grad,
                            exp_model(abs_.detach()[None], cs.detach()[None], t, y[b : b + 1]).gram,
                        )
                    )
                )
            )
        torch.testing.assert_close(ab[b].detach(), abs_.detach(), rtol=0, atol=1e-12)
        torch.testing.assert_close(c[b].detach(), cs.detach(), rtol=0, atol=1e-12)
        assert single.last_step_info().decision == info.decision[b]


@pytest.mark.parametrize("name", ALL)
def test_residual_and_model_closures_agree(name):
    t, y = exp_fit_data()
    ab, c = _fit_params()
    ab2, c2 = _fit_params()
    o1 = OPTIMIZERS[name]([ab, c])
    o2 = OPTIMIZERS[name]([ab2, c2])

    def model():  # the square-root model a residual closure gives: the same solve, to round-off
        m = exp_model(ab2.detach()[None], c2.detach()[None], t, y[None], square_root=True)
        return QuadraticModel(m.loss[0], m.grad[0], factor=m.factor[0], qtr=m.qtr[0])

    # the paper's GN has no acceptance test and leaves for cond(G) ~ 1e29 at the third step, where
    # autograd's and the analytic J's round-off give different steps: compared over its first two steps
    for _ in range(2 if name == "GN-paper" else 4):
        o1.step(lambda: exp_residuals(ab, c, t, y))
        o2.step(model)
    torch.testing.assert_close(ab.detach(), ab2.detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(c.detach(), c2.detach(), rtol=1e-10, atol=1e-12)


def _invalid_cases():
    x = lambda: [torch.nn.Parameter(torch.zeros(2, dtype=DT))]  # noqa: E731
    return [
        lambda: LineSearch(x(), max_backtracks=-1),
        lambda: LineSearch(x(), safeguard="yes"),
        lambda: LineSearch(x(), lower=1.0, upper=0.0),
        lambda: LineSearch(x(), lower=float("nan")),
        lambda: LineSearch([{"params": x(), "lower": torch.zeros(3)}]),
        lambda: LineSearch([{"params": x(), "max_backtracks": 3}]),  # method options are global
        lambda: GaussNewton(x(), rcond=-1.0),
        lambda: LevenbergMarquardt(x(), damping=0.0),
        lambda: LevenbergMarquardt(x(), damping=float("inf")),
        lambda: AdaptiveLevenbergMarquardt(x(), tau=0.0),
        lambda: AdaptiveLevenbergMarquardt(x(), eta=1.0),
        lambda: AdaptiveLevenbergMarquardt(x(), max_trials=0),
        lambda: BFGS(x(), max_backtracks=1.5),
        lambda: DampedBFGS(x(), lower="low"),
        lambda: LineSearch([torch.nn.Parameter(torch.zeros(2, dtype=torch.long), requires_grad=False)]),
    ]


@pytest.mark.parametrize("case", range(len(_invalid_cases())))
def test_invalid_arguments_raise_value_error(case):
    with pytest.raises(ValueError):
        _invalid_cases()[case]()


@pytest.mark.parametrize("name", ALL)
def test_bad_closures(name):
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = OPTIMIZERS[name]([x])
    with pytest.raises(ValueError):
        opt.step()
    with pytest.raises(ValueError):
        opt.step(lambda: torch.zeros(2, 2, dtype=DT) + x)  # residuals must be 1-D
    with pytest.raises(ValueError):  # wrong number of parameters
        opt.step(lambda: QuadraticModel(torch.tensor(1.0, dtype=DT), torch.ones(3, dtype=DT), torch.eye(3, dtype=DT)))
    with pytest.raises(TypeError):
        opt.step(lambda: 1.0)


def test_extra_group_keys_are_kept():
    x = torch.nn.Parameter(torch.ones(1, dtype=DT))
    opt = LS([{"params": [x], "lower": 0.1, "name": "k_p"}])
    assert opt.param_groups[0]["name"] == "k_p"
    assert opt.param_groups[0]["lower"] == 0.1
