"""Jacobian of a residual vector with respect to a list of parameters (private)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def _flat(grads: Sequence[Tensor | None], params: Sequence[Tensor], lead: int) -> Tensor:
    cols = []
    for g, p in zip(grads, params):
        if g is None:
            cols.append(torch.zeros(lead, p.numel(), dtype=p.dtype, device=p.device))
        else:
            cols.append(g.reshape(lead, -1))
    return torch.cat(cols, dim=1)


def _rows(r: Tensor, params: Sequence[Tensor]) -> Tensor:
    """Reverse mode, one vector-Jacobian product per residual, vectorised."""
    m = r.numel()
    eye = torch.eye(m, dtype=r.dtype, device=r.device)
    try:
        grads = torch.autograd.grad(
            r, params, grad_outputs=eye, is_grads_batched=True, retain_graph=True, allow_unused=True
        )
        return _flat(grads, params, m)
    except RuntimeError:  # an op without a batching rule: plain loop
        rows = []
        for i in range(m):
            grads = torch.autograd.grad(r[i], params, retain_graph=True, allow_unused=True)
            rows.append(_flat(grads, params, 1))
        return torch.cat(rows, dim=0)


def _cols(r: Tensor, params: Sequence[Tensor]) -> Tensor:
    """Forward products by the double-vjp trick, one per parameter, vectorised.

    ``a(u) = Jᵀ u`` is linear in a dummy ``u``; the vjp of ``a`` with ``e_i``
    is ``J e_i``, the i-th column.  Costs ``p`` products instead of ``M``.
    """
    u = torch.zeros_like(r, requires_grad=True)
    grads = torch.autograd.grad(r, params, grad_outputs=u, create_graph=True, allow_unused=True)
    a = _flat(grads, params, 1).reshape(-1)
    p = a.numel()
    if not a.requires_grad:
        return torch.zeros(r.numel(), p, dtype=r.dtype, device=r.device)
    eye = torch.eye(p, dtype=r.dtype, device=r.device)
    try:
        (cols,) = torch.autograd.grad(a, u, grad_outputs=eye, is_grads_batched=True, allow_unused=True)
    except RuntimeError:
        cols = torch.stack(
            [torch.autograd.grad(a[i], u, retain_graph=True, allow_unused=True)[0] for i in range(p)]
        )
    if cols is None:
        return torch.zeros(r.numel(), p, dtype=r.dtype, device=r.device)
    return cols.reshape(p, -1).transpose(0, 1)


def jacobian(r: Tensor, params: Sequence[Tensor]) -> Tensor:
    """``J = ∂r/∂θ`` of shape ``(M, p)``, θ = the flattened ``params`` in order."""
    p = sum(q.numel() for q in params)
    m = r.numel()
    if not r.requires_grad:
        return torch.zeros(m, p, dtype=r.dtype, device=r.device)
    if m <= p:
        return _rows(r, params)
    try:
        return _cols(r, params)
    except RuntimeError:  # not twice differentiable: fall back to rows
        return _rows(r, params)
