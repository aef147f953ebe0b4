"""The paper's plain projection (``projection="clip"``): the step from the whole model, then clipped."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import BFGS, GN, LM, LS, QuadraticModel
from tests.optim.helpers import DT

# A model whose gradient pushes the first component out through its lower bound 0.
G = torch.tensor([[2.0, 0.6, 0.1], [0.6, 1.5, 0.3], [0.1, 0.3, 1.0]], dtype=DT)
g = torch.tensor([1.0, -2.0, 0.5], dtype=DT)


def _step(cls, theta0, **options):
    x = torch.nn.Parameter(theta0.clone())
    opt = cls([{"params": [x], "lower": 0.0}], **options)
    opt.step(lambda: QuadraticModel(torch.tensor(10.0, dtype=DT), g, G))
    return x.detach()


def test_line_search_clip_uses_alpha_from_the_full_gradient_then_clips():
    theta0 = torch.tensor([0.0, 1.0, 1.0], dtype=DT)
    alpha = 0.5 * (g @ g) / (g @ G @ g)
    expected = torch.clamp(theta0 - alpha * g, min=0.0)
    torch.testing.assert_close(_step(LS, theta0, safeguard=False, projection="clip"), expected)
    # the default pins the first component and takes alpha from the other two
    free = torch.tensor([0.0, 1.0, 1.0], dtype=DT)
    gf, Gf = g * free, G * free[:, None] * free[None, :]
    alpha_pinned = 0.5 * (gf @ gf) / (gf @ Gf @ gf)
    torch.testing.assert_close(_step(LS, theta0, safeguard=False), theta0 - alpha_pinned * gf)
    assert not torch.allclose(alpha, alpha_pinned)


@pytest.mark.parametrize(
    "cls, options, solve",
    [
        (GN, {"safeguard": False}, lambda: torch.linalg.solve(G, g)),
        (LM, {"damping": 0.7}, lambda: torch.linalg.solve(G + 0.7 * torch.eye(3, dtype=DT), g)),
    ],
)
def test_second_order_clip_is_the_clipped_unconstrained_step(cls, options, solve):
    theta0 = torch.tensor([0.0, 1.0, 1.0], dtype=DT)
    expected = torch.clamp(theta0 - 0.5 * solve(), min=0.0)
    torch.testing.assert_close(_step(cls, theta0, projection="clip", **options), expected)


def test_bfgs_first_clip_step_is_the_line_search_clip_step():
    theta0 = torch.tensor([0.0, 1.0, 1.0], dtype=DT)
    torch.testing.assert_close(
        _step(BFGS, theta0, projection="clip"), _step(LS, theta0, safeguard=False, projection="clip")
    )


def test_clip_without_active_bounds_equals_the_default():
    theta0 = torch.tensor([5.0, 5.0, 5.0], dtype=DT)
    for cls, options in ((LS, {"safeguard": False}), (GN, {"safeguard": False}), (LM, {"damping": 0.3}), (BFGS, {})):
        torch.testing.assert_close(_step(cls, theta0, projection="clip", **options), _step(cls, theta0, **options))


def test_unknown_projection_is_rejected():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="projection"):
        GN([x], projection="bent")
