"""How a least-squares step meets the bounds: pinned components and the projection (private module).

The rules are :class:`~difftune_torch.optim.LeastSquaresOptimizer`'s (its docstring, "Bounds").
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from . import _linalg as la
from .quadratic_model import QuadraticModel


def pinned_step(
    compute_step: Callable[[QuadraticModel, dict], Tensor],
    model: QuadraticModel,
    cache: dict,
    st: dict,
    theta0: Tensor,
    lower: Tensor,
    upper: Tensor,
    pinned: Tensor,
    lr: Tensor,
) -> tuple[Tensor, Tensor]:
    """The leaf's step for one trial, scaled by the groups' ``lr``; :meth:`compute_step` runs once.

    A second-order step can push a component on a bound outward even where the gradient points
    inward; clamping it would bend the step (often into a predicted rise, whose feasible fraction
    is zero).  Such components are pinned (removed from the model) for the later trials of this
    step and, while they stay on that bound, for the next steps (``state["bound_pins"]``); this
    trial's step has them zeroed and is rescaled along what is left to the model's minimiser
    (at most its own length; zero if what is left is no descent direction).  A pin held over from
    an earlier step is released when the model's gradient at the new point, ``g + 2Gε``, no longer
    pushes the component outward.  Returns the step and the pinned mask.
    """
    on_lower, on_upper = theta0 <= lower, theta0 >= upper
    held = torch.zeros_like(pinned)
    carried = st.get("bound_pins")
    if carried is not None and carried.shape == pinned.shape:
        held = carried.to(pinned.device) & (on_lower | on_upper) & ~pinned
    pinned = pinned | held
    key = pinned.cpu().numpy().tobytes()
    free = (~pinned).to(model.grad.dtype)
    if key not in cache:
        cache[key] = la.masked(model, free)
    raw = compute_step(cache[key], st) * free * lr
    raw = torch.where(torch.isfinite(raw), raw, torch.zeros_like(raw))
    outward = (on_lower & (raw < 0)) | (on_upper & (raw > 0))
    bent = outward.any(-1)
    if bent.any():
        d = raw.masked_fill(outward, 0.0)
        slope, curv = la.bdot(model.grad, d), model.curvature(d)
        descent = (slope < 0) & (curv > 0)
        alpha = torch.where(descent, -slope / (2.0 * torch.where(descent, curv, torch.ones_like(curv))), 0.0)
        raw = torch.where(bent[:, None], alpha.clamp(max=1.0)[:, None] * d, raw)
    if held.any():  # a held pin is released once the model at the new point pulls the component inward
        pull = model.grad + 2.0 * la.gram_times(model, raw)
        held = held & ((on_lower & (pull > 0)) | (on_upper & (pull < 0)))
    st["bound_pins"] = held | outward
    return raw, pinned | outward


def project(theta: Tensor, step: Tensor, lower: Tensor, upper: Tensor, model: QuadraticModel) -> Tensor:
    s = torch.minimum(torch.maximum(theta + step, lower), upper) - theta
    bent = la.reduction(model, s) < 0
    if bent.any():
        # largest t in [0, 1] keeping theta + t*step in the box
        room = torch.where(
            step > 0, upper - theta, torch.where(step < 0, lower - theta, torch.full_like(step, math.inf))
        )
        ratio = torch.where(step != 0, room / step, torch.full_like(step, math.inf)).clamp_min(0.0)
        t = ratio.amin(-1).clamp(max=1.0)
        t = torch.where(torch.isfinite(t), t, torch.ones_like(t))
        s2 = torch.minimum(torch.maximum(theta + t[:, None] * step, lower), upper) - theta
        s = torch.where(bent[:, None], s2, s)
    return s


# --------------------------------------------------------------- logging
