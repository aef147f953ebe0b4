"""Fixed-grid integration of ``ẋ = rhs(x, u)`` with ``u`` held: torchdiffeq's formulas, term for term.

One place for the step that ``ODEPlant(compile=True)`` and ``Plant.step_function()``
run and that :class:`~difftune_torch.systems.IntegratedSystem` differentiates.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def _euler_increment(f: Callable[[Tensor], Tensor], x: Tensor, h: Tensor) -> Tensor:
    return h * f(x)


def _rk4_increment(f: Callable[[Tensor], Tensor], x: Tensor, h: Tensor) -> Tensor:
    """torchdiffeq's ``rk4`` (the 3/8-rule variant, ``rk4_alt_step_func``), term for term."""
    k1 = f(x)
    k2 = f(x + h * k1 * _ONE_THIRD)
    k3 = f(x + h * (k2 - k1 * _ONE_THIRD))
    k4 = f(x + h * (k1 - k2 + k3))
    return (k1 + 3 * (k2 + k3) + k4) * h * 0.125


_ONE_THIRD = 1 / 3

#: The methods :func:`fixed_grid_step` implements, by torchdiffeq name.
INCREMENTS = {"euler": _euler_increment, "rk4": _rk4_increment}


def fixed_grid_step(
    rhs: Callable[[Tensor, Tensor], Tensor], x: Tensor, u: Tensor, dt: Tensor, method: str, substeps: int
) -> Tensor:
    """The state after ``dt``: ``substeps`` equal steps of ``method`` on ``rhs(·, u)``."""
    increment = INCREMENTS[method]
    h = dt / substeps
    for _ in range(substeps):
        x = x + increment(lambda y: rhs(y, u), x, h)
    return x


#: ``(∂rhs/∂x (n, n), ∂rhs/∂u (n, m))`` at ``(x, u)``: what :func:`fixed_grid_step_jacobians` chains.
RhsJacobians = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]

#: The stages of each method: ``(a, b)`` with stage ``i`` evaluated at ``x + h Σ_j a[i][j] k_j`` and the
#: increment ``h Σ_i b[i] k_i``, the coefficients of :data:`INCREMENTS`' formulas.
_TABLEAUS = {
    "euler": (((),), (1.0,)),
    "rk4": (((), (_ONE_THIRD,), (-_ONE_THIRD, 1.0), (1.0, -1.0, 1.0)), (0.125, 0.375, 0.375, 0.125)),
}


def fixed_grid_step_jacobians(
    rhs: Callable[[Tensor, Tensor], Tensor],
    rhs_jacobians: RhsJacobians,
    x: Tensor,
    u: Tensor,
    dt: Tensor,
    method: str,
    substeps: int,
) -> tuple[Tensor, Tensor]:
    """``(∂x⁺/∂x (n, n), ∂x⁺/∂u (n, m))`` of :func:`fixed_grid_step` at one sample, by the chain rule.

    Stage ``i`` is ``k_i = rhs(y_i, u)`` at ``y_i = x + h Σ_j a_ij k_j``, so with ``F_i``, ``G_i`` the
    Jacobians of ``rhs`` at ``(y_i, u)``::

        ∂k_i/∂x = F_i (I + h Σ_j a_ij ∂k_j/∂x),        ∂k_i/∂u = F_i h Σ_j a_ij ∂k_j/∂u + G_i,
        ∂x⁺/∂x  = I + h Σ_i b_i ∂k_i/∂x,                ∂x⁺/∂u  = h Σ_i b_i ∂k_i/∂u,

    and the substeps multiply (``∂x_{s+1}/∂u = P_s ∂x_s/∂u + Q_s`` with ``P_s, Q_s`` the substep's).
    The same numbers as forward mode through the stages, up to the order of the sums.
    """
    stages, weights = _TABLEAUS[method]
    h = dt / substeps
    eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
    total_x = total_u = None
    for _ in range(substeps):
        ks, dks = [], []  # stage values and their Jacobians in (x, u): (n, n + m)
        for coefficients in stages:
            y, dy = x, torch.cat([eye, u.new_zeros(x.shape[-1], u.shape[-1])], dim=-1)
            for a, k, dk in zip(coefficients, ks, dks):
                y = y + (h * a) * k
                dy = dy + (h * a) * dk
            k = rhs(y, u)
            F, G = rhs_jacobians(y, u)
            dk = F @ dy
            dk = torch.cat([dk[..., : x.shape[-1]], dk[..., x.shape[-1] :] + G], dim=-1)
            ks.append(k)
            dks.append(dk)
        increment = sum(b * k for b, k in zip(weights, ks)) * h
        d_increment = sum(b * dk for b, dk in zip(weights, dks)) * h
        step_x, step_u = eye + d_increment[..., : x.shape[-1]], d_increment[..., x.shape[-1] :]
        x = x + increment
        if total_x is None:
            total_x, total_u = step_x, step_u
        else:
            total_x, total_u = step_x @ total_x, step_x @ total_u + step_u
    return total_x, total_u
