"""Shared fixtures-as-functions for the optimizer tests."""

from __future__ import annotations

import torch

from difftune_torch.optim import (
    BFGS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    GaussNewton,
    LevenbergMarquardt,
    LineSearch,
    QuadraticModel,
)

DT = torch.float64

#: every optimizer, with the options the conformance suite builds it with
OPTIMIZERS = {
    "LS": lambda params, **kw: LineSearch(params, **kw),
    "LS-paper": lambda params, **kw: LineSearch(params, safeguard=False, **kw),
    "GN": lambda params, **kw: GaussNewton(params, **kw),
    "GN-paper": lambda params, **kw: GaussNewton(params, safeguard=False, **kw),
    "LM": lambda params, **kw: LevenbergMarquardt(params, damping=0.01, **kw),
    "ALM": lambda params, **kw: AdaptiveLevenbergMarquardt(params, **kw),
    "ALM-damping": lambda params, **kw: AdaptiveLevenbergMarquardt(params, trust_region=False, scaling="auto", **kw),
    "ALM-TR": lambda params, **kw: AdaptiveLevenbergMarquardt(params, trust_region="minpack", **kw),
    "BFGS": lambda params, **kw: BFGS(params, **kw),
    "DampedBFGS": lambda params, **kw: DampedBFGS(params, **kw),
}


def exp_fit_data(batch: int | None = None, seed: int = 0):
    """Noisy data of y = a·exp(−b t) + c: a small nonlinear problem with residual at the optimum."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.0, 3.0, 20, dtype=DT)
    shape = (batch, 1) if batch else (1,)
    a = 2.0 + torch.rand(shape, generator=g, dtype=DT)
    b = 1.0 + torch.rand(shape, generator=g, dtype=DT)
    y = a * torch.exp(-b * t) + 0.5 + 0.01 * torch.randn((batch or 1, 20), generator=g, dtype=DT)
    return t, (y if batch else y[0])


def exp_residuals(ab: torch.Tensor, c: torch.Tensor, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ab[..., :1] * torch.exp(-ab[..., 1:2] * t) + c - y


def exp_model(ab: torch.Tensor, c: torch.Tensor, t, y, square_root: bool = False) -> QuadraticModel:
    """Batched QuadraticModel of the exponential fit, θ = (a, b, c) per problem (ab (B,2), c (B,1)).

    ``square_root=True``: the model carries ``factor = J`` and ``qtr = r`` (what a residual closure gives)."""
    a, b = ab[:, :1], ab[:, 1:2]
    e = torch.exp(-b * t)
    r = a * e + c - y
    jac = torch.stack([e, -a * t * e, torch.ones_like(e)], dim=-1)  # (B, M, 3)
    model = QuadraticModel.from_residuals(r, jac)
    if square_root:
        model = QuadraticModel(model.loss, model.grad, model.gram, factor=jac, qtr=r)
    return model
