"""Small batched linear-algebra helpers shared by the update rules (private)."""

from __future__ import annotations

import torch
from torch import Tensor


def bdot(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise dot product of two ``(B, p)`` tensors -> ``(B,)``."""
    return (a * b).sum(-1)


def bmv(m: Tensor, v: Tensor) -> Tensor:
    """Batched matrix-vector product ``(B, p, p) @ (B, p) -> (B, p)``."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def quad(m: Tensor, v: Tensor) -> Tensor:
    """``vᵀ M v`` row-wise -> ``(B,)``."""
    return bdot(v, bmv(m, v))


def symmetrize(m: Tensor) -> Tensor:
    return 0.5 * (m + m.transpose(-1, -2))


def default_rcond(p: int, dtype: torch.dtype) -> float:
    return max(p, 1) * torch.finfo(dtype).eps


def pinv_solve(gram: Tensor, rhs: Tensor, rcond: float) -> Tensor:
    """``G⁺ rhs`` for symmetric positive semi-definite ``G (B, p, p)``.

    Eigenvalues at or below ``rcond * λ_max`` (and all non-positive ones) are
    treated as zero, so a singular or ill-conditioned ``G`` gives the
    minimum-norm least-squares solution instead of an error or a NaN.
    """
    evals, evecs = torch.linalg.eigh(symmetrize(gram))
    lam_max = evals.amax(-1, keepdim=True)
    keep = (evals > rcond * lam_max) & (evals > 0)
    inv = torch.where(keep, 1.0 / torch.where(keep, evals, torch.ones_like(evals)), torch.zeros_like(evals))
    coeff = (evecs.transpose(-1, -2) @ rhs.unsqueeze(-1)).squeeze(-1) * inv
    return bmv(evecs, coeff)


def damped_solve(gram: Tensor, damping: Tensor, rhs: Tensor) -> Tensor:
    """``(G + μ I)⁻¹ rhs`` with ``damping μ (B,)`` (``μ > 0``).

    Cholesky first; if a factorisation fails (``μ`` lost in round-off against a
    huge ``G``) that problem falls back to the eigen-decomposition with the
    damping added to the clipped eigenvalues, which cannot fail.
    """
    p = gram.shape[-1]
    eye = torch.eye(p, dtype=gram.dtype, device=gram.device)
    a = symmetrize(gram) + damping[:, None, None] * eye
    chol, info = torch.linalg.cholesky_ex(a)
    out = torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
    bad = (info != 0) | ~torch.isfinite(out).all(-1)
    if bad.any():
        evals, evecs = torch.linalg.eigh(symmetrize(gram[bad]))
        evals = evals.clamp_min(0.0) + damping[bad, None]
        coeff = (evecs.transpose(-1, -2) @ rhs[bad].unsqueeze(-1)).squeeze(-1) / evals
        out = out.clone()
        out[bad] = bmv(evecs, coeff)
    return out
