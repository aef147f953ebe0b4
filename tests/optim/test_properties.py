"""Property tests on random well- and ill-conditioned problems: no NaN, bounds hold, predicted reduction ≥ 0."""

from __future__ import annotations

import math

import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from difftune_torch.optim import QuadraticModel
from tests.optim.helpers import DT, OPTIMIZERS

SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _problem(seed, m, p, log_cond):
    g = torch.Generator().manual_seed(seed)
    u, _ = torch.linalg.qr(torch.randn(m, m, generator=g, dtype=DT))
    v, _ = torch.linalg.qr(torch.randn(p, p, generator=g, dtype=DT))
    k = min(m, p)
    sv = torch.logspace(0, -log_cond, k, dtype=DT)
    A = u[:, :k] @ torch.diag(sv) @ v[:, :k].T * 10.0
    b = torch.randn(m, generator=g, dtype=DT) * 10.0
    x0 = torch.randn(p, generator=g, dtype=DT)
    lower = x0 - torch.rand(p, generator=g, dtype=DT)  # a box around the start
    upper = x0 + torch.rand(p, generator=g, dtype=DT)
    return A, b, x0, lower, upper


def _check(opt, x, lower, upper, closure, steps, closure_at):
    for _ in range(steps):
        before = x.detach().clone()
        r = closure().detach()
        J = torch.autograd.functional.jacobian(lambda v: closure_at(v), before)
        opt.step(closure)
        info = opt.last_step_info()
        assert torch.isfinite(x).all()
        assert (x >= lower).all() and (x <= upper).all()
        # ≥ 0 up to the round-off of −(gᵀs + sᵀGs) for the step s taken
        s = x.detach() - before
        scale = (2 * (J.T @ r) @ s).abs() + ((J @ s) ** 2).sum() + info.loss
        # plus the round-off in g itself (residuals that cancel to ~eps of their terms)
        scale = scale + 1e-2 * s.norm() * J.norm() * (J.norm() * before.norm() + r.norm() + 1.0)
        assert info.predicted_reduction >= -1e-10 * scale
        assert not math.isnan(info.predicted_reduction)
        if info.actual_reduction is not None and info.accepted:
            assert info.actual_reduction >= 0


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    m=st.integers(1, 8),
    p=st.integers(1, 5),
    log_cond=st.sampled_from([0, 4, 9, 14]),
    name=st.sampled_from(sorted(OPTIMIZERS)),
    bounded=st.booleans(),
)
def test_linear_problems(seed, m, p, log_cond, name, bounded):
    A, b, x0, lower, upper = _problem(seed, m, p, log_cond)
    x = torch.nn.Parameter(x0.clone())
    lo, up = (lower, upper) if bounded else (torch.full_like(lower, -math.inf), torch.full_like(upper, math.inf))
    opt = OPTIMIZERS[name]([{"params": [x], "lower": lo, "upper": up}])
    _check(opt, x, lo, up, lambda: A @ x - b, 5, lambda v: A @ v - b)


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    m=st.integers(2, 8),
    p=st.integers(1, 4),
    log_cond=st.sampled_from([0, 6, 12]),
    name=st.sampled_from(sorted(OPTIMIZERS)),
    bounded=st.booleans(),
)
# a bound pins one of two parameters: the masked model is singular and its minimum-norm step fits the region
@example(seed=250, m=6, p=2, log_cond=6, name="ALM", bounded=True)
def test_nonlinear_problems(seed, m, p, log_cond, name, bounded):
    A, b, x0, lower, upper = _problem(seed, m, p, log_cond)
    x = torch.nn.Parameter(x0.clone())
    lo, up = (lower, upper) if bounded else (torch.full_like(lower, -math.inf), torch.full_like(upper, math.inf))
    opt = OPTIMIZERS[name]([{"params": [x], "lower": lo, "upper": up}])
    f = lambda v: torch.tanh(A @ v) * 3.0 + 0.1 * (A @ v) ** 2 - b  # noqa: E731
    _check(opt, x, lo, up, lambda: f(x), 6, f)


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    p=st.integers(1, 4),
    batch=st.integers(1, 4),
    name=st.sampled_from(sorted(OPTIMIZERS)),
    singular=st.booleans(),
)
def test_random_models_batched(seed, p, batch, name, singular):
    """Random PSD (possibly singular) models, inconsistent with any residual: still no NaN, bounds hold."""
    g = torch.Generator().manual_seed(seed)
    x = torch.nn.Parameter(torch.rand(batch, p, generator=g, dtype=DT))
    opt = OPTIMIZERS[name]([{"params": [x], "lower": 0.0, "upper": 1.0}])
    for _ in range(4):
        J = torch.randn(batch, 1 if singular else p + 1, p, generator=g, dtype=DT)
        model = QuadraticModel(
            torch.rand(batch, generator=g, dtype=DT) * 5,
            torch.randn(batch, p, generator=g, dtype=DT),
            J.transpose(-1, -2) @ J,
        )
        opt.step(lambda: model)
        info = opt.last_step_info()
        assert torch.isfinite(x).all() and (x >= 0).all() and (x <= 1).all()
        assert (info.predicted_reduction >= -1e-12).all()
