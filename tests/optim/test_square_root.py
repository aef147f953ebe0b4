"""Square-root solves: on J (or R) instead of G = JᵀJ, the residual space, and the matrix-free path."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import (
    ALM,
    GN,
    LM,
    LS,
    LeastSquaresOptimizer,
    QuadraticModel,
    solve_damped,
    solve_least_squares,
)
from tests.optim.helpers import DT, exp_fit_data, exp_residuals


def _matrix(m, p, cond, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(m, p, generator=g, dtype=DT)
    u, _, vh = torch.linalg.svd(a, full_matrices=False)
    k = min(m, p)
    a = u @ torch.diag(torch.logspace(0, -math.log10(cond), k, dtype=DT)) @ vh
    return a, torch.randn(m, generator=g, dtype=DT)


def test_gauss_newton_solves_on_j_where_the_gram_matrix_loses_a_direction():
    # cond(J) = 1e10, cond(G) = 1e20 > 1/eps: the eigen pseudo-inverse of G drops the smallest direction,
    # the SVD of J keeps it. Reference: the normal-equation-free lstsq of (A, b), exact for a linear problem.
    A, b = _matrix(12, 4, 1e10)
    expected = torch.linalg.lstsq(A, b, driver="gelsd").solution
    x = torch.nn.Parameter(torch.zeros(4, dtype=DT))
    GN([x]).step(lambda: A @ x - b)
    x_gram = torch.nn.Parameter(torch.zeros(4, dtype=DT))
    GN([x_gram]).step(lambda: QuadraticModel((b * b).sum(), -2.0 * A.T @ b, A.T @ A))
    err = (x.detach() - expected).norm() / expected.norm()
    err_gram = (x_gram.detach() - expected).norm() / expected.norm()
    assert err < 1e-5
    assert err_gram > 1e-2  # the squared form cannot resolve it


@pytest.mark.parametrize("m,p", [(9, 4), (3, 7)])
@pytest.mark.parametrize("with_qtr", [True, False])
def test_solves_on_the_factor_equal_the_gram_solves_where_g_is_well_conditioned(m, p, with_qtr):
    J, r = _matrix(m, p, 10.0, seed=1)
    grad = 2.0 * J.T @ r
    G = J.T @ J
    base = {"loss": (r * r).sum()[None], "grad": grad[None]}
    sq = QuadraticModel(**base, factor=J[None], qtr=r[None] if with_qtr else None)
    dense = QuadraticModel(**base, gram=G[None])
    mu = torch.tensor([0.3], dtype=DT)
    lm = -0.5 * torch.linalg.solve(G + 0.3 * torch.eye(p, dtype=DT), grad)
    torch.testing.assert_close(solve_damped(sq, mu)[0], lm, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(solve_damped(dense, mu)[0], lm, rtol=1e-12, atol=1e-13)
    gn = -0.5 * torch.linalg.pinv(G, hermitian=True) @ grad  # minimum norm when p > m
    torch.testing.assert_close(solve_least_squares(sq)[0], gn, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(solve_least_squares(dense)[0], gn, rtol=1e-10, atol=1e-12)


class _Recorder(LS):
    def compute_step(self, model, state):
        self.seen = model
        return super().compute_step(model, state)


def test_a_residual_closure_never_forms_the_gram_matrix():
    t, y = exp_fit_data()
    ab = torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT))
    c = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = _Recorder([ab, c])
    opt.step(lambda: exp_residuals(ab, c, t, y))
    assert opt.seen._gram is None and opt.seen.factor.shape == (1, 20, 3)
    assert opt.last_step_info().accepted


@pytest.mark.parametrize("name", ["LS", "GN", "LM"])
def test_matrix_free_path_gives_the_dense_steps(name):
    # more parameters than residuals (the residual space) and a J forced matrix-free (jacobian_limit = 0)
    g = torch.Generator().manual_seed(5)
    W = torch.randn(6, 10, generator=g, dtype=DT) / 3
    target = torch.randn(6, generator=g, dtype=DT)

    def residual(x):
        return torch.tanh(W @ x) + 0.1 * (W @ x) ** 2 - 0.3 * target

    cls = {"LS": LS, "GN": GN, "LM": LM, "ALM": ALM}[name]
    options = {"safeguard": False} if name == "GN" else {}  # matrix-free GN has no subspace fallback
    runs = []
    for limit in (LeastSquaresOptimizer.jacobian_limit, 0):
        x = torch.nn.Parameter(torch.full((10,), 0.1, dtype=DT))
        opt = cls([x], **options)
        opt.jacobian_limit = limit
        losses = [float(opt.step(lambda x=x: residual(x))) for _ in range(3)]
        runs.append((x.detach().clone(), losses))
    torch.testing.assert_close(runs[1][0], runs[0][0], rtol=1e-6, atol=1e-8)
    assert runs[1][1] == pytest.approx(runs[0][1], rel=1e-8)
    assert runs[1][1][-1] < runs[1][1][0]


def test_matrix_free_alm_solves_a_curve_fit_like_the_dense_one():
    # its initial damping differs (τ·σ_max², by power iteration, instead of τ·max Gⱼⱼ): same end point
    t, y = exp_fit_data()
    ab = torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT))
    c = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    dense_ab = torch.nn.Parameter(ab.detach().clone())
    dense_c = torch.nn.Parameter(c.detach().clone())
    opt, dense = ALM([ab, c]), ALM([dense_ab, dense_c])
    opt.jacobian_limit = 0
    for _ in range(40):
        opt.step(lambda: exp_residuals(ab, c, t, y))
        dense.step(lambda: exp_residuals(dense_ab, dense_c, t, y))
    torch.testing.assert_close(ab.detach(), dense_ab.detach(), rtol=1e-6, atol=1e-8)
    assert opt.last_step_info().status == "converged"


def test_a_hook_reading_gram_of_a_matrix_free_model_gets_a_clear_error():
    class ReadsGram(LS):
        def compute_step(self, model, state):
            return model.gram @ model.grad[0]

    x = torch.nn.Parameter(torch.ones(3, dtype=DT))
    opt = ReadsGram([x])
    opt.jacobian_limit = 0
    with pytest.raises(ValueError, match="matrix-free.*jacobian_limit"):
        opt.step(lambda: torch.sin(x) - 0.5)
