"""Fixed-grid integration of ``ẋ = rhs(x, u)`` with ``u`` held: torchdiffeq's formulas, term for term.

One place for the step that ``ODEPlant(compile=True)`` and ``Plant.step_function()``
run and that :class:`~difftune_torch.systems.IntegratedSystem` differentiates.
"""

from __future__ import annotations

from collections.abc import Callable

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
