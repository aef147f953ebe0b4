"""SO(3) helpers: hat, vee, cross product and the exponential map, safe under ``torch.func``.

Everything acts on the trailing dimensions (``(..., 3)`` vectors, ``(..., 3, 3)``
matrices), so single samples (as ``vmap`` sees them) and batches work alike.
The exponential map switches to its Taylor series near zero rotation through
``torch.where`` with a safe denominator, so its value *and* its Jacobians are
finite at ``ω = 0`` (no ``0/0`` in either branch).
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Below this squared angle the exponential map uses its Taylor series.
_TAYLOR_THRESHOLD = 1e-6


def hat(w: Tensor) -> Tensor:
    """The skew-symmetric matrix ``w^`` of ``w (..., 3)``, so that ``w^ v = w × v``; ``(..., 3, 3)``."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([o, -z, y], dim=-1),
            torch.stack([z, o, -x], dim=-1),
            torch.stack([-y, x, o], dim=-1),
        ],
        dim=-2,
    )


def vee(m: Tensor) -> Tensor:
    """The inverse of :func:`hat`: ``(m[2,1], m[0,2], m[1,0])`` of ``m (..., 3, 3)``."""
    return torch.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], dim=-1)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """``a × b`` over the last dimension, broadcasting the leading ones."""
    if a.shape != b.shape:
        a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=-1)


def dot(a: Tensor, b: Tensor) -> Tensor:
    """``a · b`` over the last dimension."""
    return (a * b).sum(-1)


def exp_coefficients(theta_sq: Tensor) -> tuple[Tensor, Tensor]:
    """``(sin θ / θ, (1 − cos θ) / θ²)`` as functions of ``θ²``, finite with finite derivatives at 0."""
    small = theta_sq < _TAYLOR_THRESHOLD
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = torch.sqrt(safe_sq)
    a_exact = torch.sin(theta) / theta
    b_exact = (1.0 - torch.cos(theta)) / safe_sq
    t2 = theta_sq
    a_taylor = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
    b_taylor = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    return torch.where(small, a_taylor, a_exact), torch.where(small, b_taylor, b_exact)


def exp_so3(w: Tensor) -> Tensor:
    """Rodrigues' formula ``exp(w^) = I + a w^ + b (w^)²`` for ``w (..., 3)``; ``(..., 3, 3)``."""
    a, b = exp_coefficients(dot(w, w))
    W = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def right_jacobian_so3(w: Tensor) -> Tensor:
    """``J_r(w) = I − c w^ + d (w^)²`` with ``c = (1 − cos θ)/θ²``, ``d = (θ − sin θ)/θ³``, ``θ = ‖w‖``:
    ``exp((w + δ)^) = exp(w^) exp((J_r(w) δ)^) + O(δ²)``; ``(..., 3, 3)``, Taylor series near 0."""
    theta_sq = dot(w, w)
    small = theta_sq < _TAYLOR_THRESHOLD
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = torch.sqrt(safe_sq)
    c = torch.where(small, 0.5 - theta_sq / 24.0 + theta_sq * theta_sq / 720.0, (1.0 - torch.cos(theta)) / safe_sq)
    d = torch.where(
        small,
        1.0 / 6.0 - theta_sq / 120.0 + theta_sq * theta_sq / 5040.0,
        (theta - torch.sin(theta)) / (safe_sq * theta),
    )
    W = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye - c[..., None, None] * W + d[..., None, None] * (W @ W)


def orthogonality_error(R: Tensor) -> Tensor:
    """``‖RᵀR − I‖_F`` of ``R (..., 3, 3)``."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    return torch.linalg.matrix_norm(R.transpose(-1, -2) @ R - eye)
