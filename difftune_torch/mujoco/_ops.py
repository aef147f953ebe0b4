"""MuJoCo's step as torch operators that ``torch.func`` can transform.

Two custom operators run the NumPy engine on tensors of any leading shape:
``difftune_mujoco::step(x, u, dt, handle) -> x⁺`` and
``difftune_mujoco::jacobians(x, u, dt, handle) -> (∂x⁺/∂x, ∂x⁺/∂u)``. Their ``vmap``
rule moves the mapped dimension to the front and calls the operator once on all rows
(the engine loops over them). :class:`MjStep`, an ``autograd.Function`` with
``setup_context`` and ``generate_vmap_rule=True``, differentiates the step by those
Jacobians: ``backward`` is ``(Aᵀ g, Bᵀ g)``, ``jvp`` is ``A ẋ + B u̇``. ``jacrev``,
``jacfwd`` and ``vmap`` of either then work in any nesting (``check_model`` calls
``vmap(jacrev(step))``). ``handle`` names the engine in :data:`ENGINES`.
"""

from __future__ import annotations

import itertools
import weakref

import numpy as np
import torch
from torch import Tensor

from ._engine import Engine

#: The engines the operators run, by handle (an engine lives as long as its system).
ENGINES: weakref.WeakValueDictionary[int, Engine] = weakref.WeakValueDictionary()
_HANDLES = itertools.count(1)


def register(engine: Engine) -> int:
    handle = next(_HANDLES)
    ENGINES[handle] = engine
    return handle


def _rows(engine: Engine, x: Tensor, u: Tensor, dt: Tensor) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    lead = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1], dt.shape)
    if x.shape[-1] != engine.n or u.shape[-1] != engine.nu:
        raise ValueError(
            f"MuJoCoSystem: got a state of {x.shape[-1]} and a control of {u.shape[-1]} numbers, "
            f"the model has {engine.n} states (qpos, qvel, act) and {engine.nu} actuators"
        )
    engine.check_interval(dt.detach().cpu().double().numpy())

    def as_rows(t: Tensor) -> np.ndarray:
        return t.detach().expand(*lead, t.shape[-1]).reshape(-1, t.shape[-1]).cpu().double().numpy()

    return as_rows(x), as_rows(u), lead


@torch.library.custom_op("difftune_mujoco::step", mutates_args=())
def step_op(x: Tensor, u: Tensor, dt: Tensor, handle: int) -> Tensor:
    engine = ENGINES[handle]
    xs, us, lead = _rows(engine, x, u, dt)
    return torch.from_numpy(engine.step(xs, us)).to(x).reshape(*lead, engine.n)


@torch.library.custom_op("difftune_mujoco::jacobians", mutates_args=())
def jacobians_op(x: Tensor, u: Tensor, dt: Tensor, handle: int) -> tuple[Tensor, Tensor]:
    engine = ENGINES[handle]
    xs, us, lead = _rows(engine, x, u, dt)
    A, B = engine.jacobians(xs, us)
    return (
        torch.from_numpy(A).to(x).reshape(*lead, engine.n, engine.n),
        torch.from_numpy(B).to(x).reshape(*lead, engine.n, engine.nu),
    )


def _front(info, in_dims, x: Tensor, u: Tensor, dt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Every input with the mapped dimension in front (expanded where it is not mapped), and the
    leading dimensions of all three aligned after it (``dt`` has no core dimension)."""
    moved = [
        t.unsqueeze(0).expand(info.batch_size, *t.shape) if dim is None else t.movedim(dim, 0)
        for t, dim in zip((x, u, dt), in_dims[:3])
    ]
    cores = (1, 1, 0)
    depth = max(t.ndim - core for t, core in zip(moved, cores))
    aligned = [t.reshape(t.shape[0], *([1] * (depth - t.ndim + core)), *t.shape[1:]) for t, core in zip(moved, cores)]
    x, u, dt = aligned
    lead = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1], dt.shape)
    return x.expand(*lead, x.shape[-1]), u.expand(*lead, u.shape[-1]), dt.expand(lead)


@step_op.register_vmap
def _step_vmap(info, in_dims, x, u, dt, handle):
    x, u, dt = _front(info, in_dims, x, u, dt)
    return step_op(x, u, dt, handle), 0


@jacobians_op.register_vmap
def _jacobians_vmap(info, in_dims, x, u, dt, handle):
    x, u, dt = _front(info, in_dims, x, u, dt)
    return jacobians_op(x, u, dt, handle), (0, 0)


class MjStep(torch.autograd.Function):
    """``x⁺ = mj_step(x, u)``, ``substeps`` times, differentiated by MuJoCo's transition Jacobians."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: Tensor, u: Tensor, dt: Tensor, handle: int) -> Tensor:
        return step_op(x, u, dt, handle)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, u, dt, handle = inputs
        ctx.save_for_backward(x, u, dt)
        ctx.save_for_forward(x, u, dt)
        ctx.handle = handle

    @staticmethod
    def backward(ctx, grad: Tensor):
        x, u, dt = ctx.saved_tensors
        A, B = jacobians_op(x, u, dt, ctx.handle)
        g = grad.unsqueeze(-2)
        return (g @ A).squeeze(-2), (g @ B).squeeze(-2), None, None

    @staticmethod
    def jvp(ctx, dx: Tensor | None, du: Tensor | None, ddt: Tensor | None, dhandle):
        x, u, dt = ctx.saved_tensors
        A, B = jacobians_op(x, u, dt, ctx.handle)
        out = torch.zeros_like(A[..., 0])
        if dx is not None:
            out = out + (A @ dx.unsqueeze(-1)).squeeze(-1)
        if du is not None:
            out = out + (B @ du.unsqueeze(-1)).squeeze(-1)
        return out
