"""Actuation delay as part of the model: the pending controls become states.

With a delay of ``d`` whole samples the control computed at sample ``k`` acts from sample
``k + d``: the plant steps with ``a_k = u_{max(k − d, 0)}`` (before the first delayed control
arrives the first one is held; zeros would drop a quadrotor). As a Markov model of the
state ``z = (y, d, s, q_1 … q_D)``:

- ``y`` the wrapped system's state, ``d`` the delay (a constant state, so that members of one
  batch may have different delays up to ``D``), ``s`` 0 before the first step and 1 after,
  ``q_j = u_{k−j}`` the pending controls (``D·m`` numbers, newest first);
- ``F_0 = u_k``, ``F_j = q_j`` (``j ≥ 1``; all ``F_j = u_k`` while ``s = 0``), ``a_k = F_d``;
- ``y' = f(y, a_k)``, ``q' = (F_0 … F_{D−1})``, ``s' = 1``, ``d' = d``.

``z_0 = (y_0, d, 0, 0 … 0)`` does not depend on the gains, so the sensitivities start at
``S_0 = 0`` as :func:`~difftune_torch.sensitivity.propagate_sensitivities` assumes, and the
sensitivities of ``q`` are those of the pending controls: a delayed loop is no model mismatch.
:class:`~difftune_torch.delayed_plant.DelayedPlant` is the same recursion around a plant.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from .base import System


def check_delay(delay: int, what: str = "delay") -> int:
    """``delay`` as a whole number of samples ``>= 0``, else a ``ValueError`` naming ``what``."""
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise ValueError(f"{what} must be a whole number of samples >= 0, got {delay!r}")
    return delay


def delayed_step(
    z: Tensor, u: Tensor, inner_dim: int, max_delay: int, step: Callable[[Tensor, Tensor], Tensor]
) -> Tensor:
    """One sample of the delayed loop on ``z (..., inner_dim + 2 + max_delay·m)`` (module docstring);
    ``step(y, a)`` advances the wrapped state with the applied control ``a``."""
    m = u.shape[-1]
    y = z[..., :inner_dim]
    delay = z[..., inner_dim]
    started = z[..., inner_dim + 1]
    pending = z[..., inner_dim + 2 :].unflatten(-1, (max_delay, m))
    current = u.unsqueeze(-2)
    held = torch.where(started[..., None, None] > 0.5, pending, current.expand_as(pending))
    full = torch.cat([current, held], dim=-2)  # (..., D + 1, m): u_k, u_{k-1}, ..., u_{k-D}
    lags = torch.arange(max_delay + 1, device=z.device, dtype=z.dtype)
    pick = (delay.round()[..., None] == lags)[..., None]
    applied = torch.where(pick, full, torch.zeros_like(full)).sum(-2)
    y_next = step(y, applied)
    rest = torch.stack([delay, torch.ones_like(started)], dim=-1)
    return torch.cat([y_next, rest, full[..., :max_delay, :].flatten(-2)], dim=-1)


def delayed_initial_state(x0: Tensor, delays: Tensor | Sequence[int] | int, max_delay: int, control_dim: int) -> Tensor:
    """``z_0 = (x0, d, 0, 0 … 0)`` for each trial: ``x0 (n,)`` or ``(B, n)``, ``delays`` one or ``(B,)``."""
    delays = torch.as_tensor(delays, dtype=x0.dtype, device=x0.device).reshape(-1)
    if (delays < 0).any() or (delays > max_delay).any() or (delays != delays.round()).any():
        raise ValueError(f"delays must be whole numbers in [0, {max_delay}], got {delays.tolist()}")
    batch = max(delays.shape[0], x0.shape[0] if x0.ndim == 2 else 1)
    x = x0.expand(batch, x0.shape[-1]) if x0.ndim == 1 or x0.shape[0] != batch else x0
    d = delays.expand(batch) if delays.shape[0] == 1 else delays
    zeros = x.new_zeros(batch, 1 + max_delay * control_dim)
    return torch.cat([x, d[:, None], zeros], dim=-1)


class DelayedSystem(System):
    """``system`` with its control applied up to ``max_delay`` samples late; the pending controls are state.

    The state is ``z = (y, d, s, q_1 … q_D)`` of the module docstring (``D = max_delay``): the
    delay ``d`` of each trial is a state, so that one model serves trials with different delays;
    :meth:`initial_state` builds ``z_0``. :meth:`step` is the recursion above around
    ``system.step``; the model is discrete-time only (:meth:`rhs` raises).
    """

    def __init__(self, system: System, max_delay: int) -> None:
        super().__init__()
        if not isinstance(system, System):
            raise TypeError(f"DelayedSystem: system must be a System, got {type(system).__name__}")
        self.max_delay = check_delay(max_delay, "DelayedSystem: max_delay")
        if self.max_delay == 0:
            raise ValueError("DelayedSystem: max_delay must be >= 1 (without a delay use the system itself)")
        self.system = system
        self.control_dim = system.control_dim
        self.state_dim = system.state_dim + 2 + self.max_delay * system.control_dim
        pending = tuple(f"u{j}[{i}]" for j in range(1, self.max_delay + 1) for i in range(system.control_dim))
        if system.state_names:
            self.state_names = (*system.state_names, "delay", "started", *pending)
        if system.state_units:
            self.state_units = (*system.state_units, "", "", *("",) * len(pending))
        self.is_plant_step = bool(getattr(system, "is_plant_step", False))

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        raise TypeError(
            "DelayedSystem is a discrete-time model (the pending controls change once per sample): "
            "use step(); simulate it with DelayedPlant(plant, max_delay)"
        )

    def step(self, x: Tensor, u: Tensor, dt) -> Tensor:
        return delayed_step(x, u, self.system.state_dim, self.max_delay, lambda y, a: self.system.step(y, a, dt))

    def initial_state(self, x0: Tensor, delays: Tensor | Sequence[int] | int) -> Tensor:
        """``z_0`` of the trials: ``x0 (n,)`` or ``(B, n)`` of the wrapped system, ``delays`` in ``[0, max_delay]``."""
        return delayed_initial_state(x0, delays, self.max_delay, self.control_dim)
