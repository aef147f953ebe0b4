"""The quadratic model's square-root form: shapes, the lazy Gram matrix, QR from residuals."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import QuadraticModel
from tests.optim.helpers import DT


def _jr(m=6, p=3, batch=()):
    g = torch.Generator().manual_seed(3)
    return torch.randn(*batch, m, p, generator=g, dtype=DT), torch.randn(*batch, m, generator=g, dtype=DT)


@pytest.mark.parametrize("m,p,batch", [(6, 3, ()), (2, 5, ()), (6, 3, (4,))])
def test_from_residuals_square_root_fills_factor_and_qtr(m, p, batch):
    J, r = _jr(m, p, batch)
    model = QuadraticModel.from_residuals(r, J, square_root=True)
    k = min(m, p)
    assert model.factor.shape == batch + (k, p) and model.qtr.shape == batch + (k,)
    torch.testing.assert_close(model.factor.transpose(-1, -2) @ model.factor, J.transpose(-1, -2) @ J)
    torch.testing.assert_close(2.0 * (model.factor.transpose(-1, -2) @ model.qtr.unsqueeze(-1)).squeeze(-1), model.grad)


def test_gram_is_formed_from_the_factor_only_when_read():
    J, r = _jr()
    model = QuadraticModel((r * r).sum(), 2.0 * J.T @ r, factor=J, qtr=r)
    s = torch.tensor([0.3, -1.0, 2.0], dtype=DT)
    torch.testing.assert_close(model.curvature(s), (J @ s).square().sum())
    torch.testing.assert_close(model.gram_diagonal(), (J * J).sum(0))
    assert model._gram is None  # curvature and diagonal did not build G
    torch.testing.assert_close(model.gram, J.T @ J)
    torch.testing.assert_close(model.predicted_loss(s), model.loss + model.grad @ s + s @ J.T @ J @ s)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({}, "needs 'gram'"),
        ({"factor": torch.zeros(4, 2, dtype=DT)}, "factor must have shape"),
        ({"factor": torch.zeros(4, 3, dtype=DT), "qtr": torch.zeros(3, dtype=DT)}, "qtr must have shape"),
        ({"gram": torch.eye(3, dtype=DT), "qtr": torch.zeros(3, dtype=DT)}, "needs 'factor'"),
    ],
)
def test_bad_square_root_shapes_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QuadraticModel(torch.tensor(1.0, dtype=DT), torch.zeros(3, dtype=DT), **kwargs)


@pytest.mark.parametrize("name", ["LS", "GN", "GN-paper", "LM", "ALM", "BFGS"])
def test_factor_model_gives_the_gram_model_step(name):
    from tests.optim.helpers import OPTIMIZERS

    J, r = _jr()
    steps = []
    for kw in ({"gram": J.T @ J}, {"factor": J, "qtr": r}, {"factor": J}):
        x = torch.nn.Parameter(torch.zeros(3, dtype=DT))
        opt = OPTIMIZERS[name]([x])
        opt.step(
            lambda kw=kw, opt=opt: (
                QuadraticModel((r * r).sum(), 2.0 * J.T @ r, **kw)
                if not opt.state
                else QuadraticModel(torch.tensor(0.0, dtype=DT), torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT))
            )
        )
        steps.append(x.detach().clone())
        info = opt.last_step_info()
        assert info.status == "running" and info.stop_test is None and isinstance(info.message, str)
    torch.testing.assert_close(steps[1], steps[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(steps[2], steps[0], rtol=1e-10, atol=1e-12)
