"""Jacobian of a residual vector with respect to a list of parameters (private)."""

from __future__ import annotations

from collections.abc import Sequence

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
        cols = torch.stack([torch.autograd.grad(a[i], u, retain_graph=True, allow_unused=True)[0] for i in range(p)])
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


class JacobianOperator:
    """``J̃ = diag(c) ∂r/∂θ`` as a matrix-free operator on the residual's autograd graph (unbatched, B = 1).

    ``mv(v)`` computes ``J̃ v`` ``(1, M)`` from ``v (1, p)`` by the double-vjp trick (the vjp of the
    linear map ``u ↦ Jᵀu``), ``rmv(u)`` computes ``J̃ᵀ u`` ``(1, p)`` by one vjp.  ``masked(free)``
    removes the columns where ``free == 0``.  The graph must stay valid while the operator is used:
    the parameters must hold the values the residual was computed at.
    """

    def __init__(
        self,
        r: Tensor,
        params: Sequence[Tensor],
        row_scale: Tensor | None = None,
        free: Tensor | None = None,
        _dual: Tensor | None = None,
        _dummy: Tensor | None = None,
    ):
        self.r = r
        self.params = list(params)
        self.row_scale = None if row_scale is None else row_scale.detach().to(r.dtype)
        self.free = free
        self.dtype = r.dtype
        p = sum(q.numel() for q in self.params)
        self.shape = (1, r.numel(), p)
        self.ndim = 3
        self._dual = _dual
        self._dummy = _dummy

    def masked(self, free: Tensor) -> JacobianOperator:
        mask = free if self.free is None else self.free * free
        self._ensure_dual()
        return JacobianOperator(self.r, self.params, self.row_scale, mask, self._dual, self._dummy)

    def _ensure_dual(self) -> None:
        if self._dual is None:
            with torch.enable_grad():
                self._dummy = torch.zeros_like(self.r, requires_grad=True)
                grads = torch.autograd.grad(
                    self.r, self.params, grad_outputs=self._dummy, create_graph=True, allow_unused=True
                )
                self._dual = _flat(grads, self.params, 1).reshape(-1)

    def rmv(self, u: Tensor) -> Tensor:
        """``J̃ᵀ u`` for ``u (1, M)`` -> ``(1, p)``."""
        w = u.reshape(-1).to(self.dtype)
        if self.row_scale is not None:
            w = w * self.row_scale
        with torch.enable_grad():
            grads = torch.autograd.grad(
                self.r, self.params, grad_outputs=w.reshape(self.r.shape), retain_graph=True, allow_unused=True
            )
        out = _flat(grads, self.params, 1).detach()
        return out if self.free is None else out * self.free

    def mv(self, v: Tensor) -> Tensor:
        """``J̃ v`` for ``v (1, p)`` -> ``(1, M)``."""
        self._ensure_dual()
        v = v.reshape(1, -1).to(self.dtype)
        if self.free is not None:
            v = v * self.free
        if not self._dual.requires_grad:
            return torch.zeros(1, self.shape[1], dtype=self.dtype, device=self.r.device)
        with torch.enable_grad():
            (jv,) = torch.autograd.grad(
                self._dual, self._dummy, grad_outputs=v.reshape(-1), retain_graph=True, allow_unused=True
            )
        if jv is None:
            return torch.zeros(1, self.shape[1], dtype=self.dtype, device=self.r.device)
        jv = jv.detach().reshape(1, -1)
        return jv if self.row_scale is None else jv * self.row_scale
