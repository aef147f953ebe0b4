r"""Robust losses for least squares, in ``scipy.optimize.least_squares``' convention.

A robust loss replaces the square of each residual ``rᵢ`` by

.. math::

    \ell(r_i) = s^2\,\rho(z_i), \qquad z_i = (r_i / s)^2,

where ``s > 0`` is the *scale* (the residual size beyond which a residual
counts as an outlier) and ``ρ`` is a function of ``z ≥ 0`` with ``ρ(0) = 0``,
``ρ'(0) = 1`` and ``ρ' > 0`` (so that small residuals are treated exactly as
in least squares, ``ℓ(r) ≈ r²``).  The total loss is ``L = Σᵢ s² ρ(zᵢ)``; with
``ρ(z) = z`` it is ``‖r‖²``, the loss of every optimizer in this package.

Iteratively reweighted least squares (IRLS)
-------------------------------------------
Since ``∂ℓ/∂rᵢ = 2 ρ'(zᵢ) rᵢ``, the gradient of the robust loss is

.. math::

    \nabla L = 2 J^\top W r, \qquad W = \operatorname{diag}(w), \quad w_i = \rho'(z_i).

With the reweighted residual ``r̃ = √w ⊙ r`` and Jacobian ``J̃ = √w ⊙ J`` (rows
scaled, ``w`` held fixed at the current point) this is ``2 J̃ᵀ r̃``, the exact
gradient, and ``J̃ᵀJ̃ = JᵀWJ`` is the IRLS Gram matrix (the Gauss–Newton matrix
of the reweighted problem, which drops the ``ρ''`` curvature term).  Any of
the least-squares optimizers can therefore minimise a robust loss by being
handed ``r̃`` and ``J̃`` in place of ``r`` and ``J`` and recomputing ``w`` at
every evaluation; :func:`irls_weights` returns ``w``.

Leaves (``z ≥ 0``)
------------------
=================  ============================================  ==========================================
name               ``ρ(z)``                                      ``ρ'(z)``
=================  ============================================  ==========================================
``"linear"``       ``z``                                         ``1``
``"huber"``        ``z`` if ``z ≤ 1``, else ``2√z − 1``          ``1`` if ``z ≤ 1``, else ``1/√z``
``"soft_l1"``      ``2(√(1+z) − 1)``                             ``1/√(1+z)``
``"cauchy"``       ``log(1+z)``                                  ``1/(1+z)``
=================  ============================================  ==========================================

A subclass overrides :meth:`RobustLoss.rho` and :meth:`RobustLoss.rho_prime`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "CauchyLoss",
    "HuberLoss",
    "RobustLoss",
    "SoftL1Loss",
    "TrivialLoss",
    "irls_weights",
    "robust_loss",
]


class RobustLoss:
    r"""Base class: a residual ``r`` contributes ``scale² · ρ((r/scale)²)`` to the loss.

    Subclasses implement :meth:`rho` and :meth:`rho_prime`, elementwise
    functions of ``z = (r/scale)² ≥ 0`` with ``ρ(0) = 0`` and ``ρ'(0) = 1``.

    Args:
        scale: the soft threshold ``s > 0`` between inlier and outlier residuals,
            in the units of the residual.
    """

    #: the name :func:`robust_loss` knows this loss by
    name: str = ""

    def __init__(self, scale: float = 1.0) -> None:
        is_number = isinstance(scale, (int, float)) and not isinstance(scale, bool)
        if not (is_number and math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"{type(self).__name__}: scale must be a positive finite number, got {scale!r}")
        self.scale = float(scale)

    def rho(self, z: Tensor) -> Tensor:
        """``ρ(z)``, elementwise, for ``z = (r/scale)² ≥ 0``."""
        raise NotImplementedError(f"{type(self).__name__} must implement rho(z)")

    def rho_prime(self, z: Tensor) -> Tensor:
        """``ρ'(z) = dρ/dz``, elementwise, for ``z = (r/scale)² ≥ 0``."""
        raise NotImplementedError(f"{type(self).__name__} must implement rho_prime(z)")

    def z(self, residuals: Tensor) -> Tensor:
        """``z = (r / scale)²``, elementwise."""
        return (residuals / self.scale) ** 2

    def loss(self, residuals: Tensor) -> Tensor:
        """``Σ scale² · ρ((r/scale)²)`` over all elements of ``residuals`` (a differentiable scalar)."""
        return self.scale**2 * self.rho(self.z(residuals)).sum()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(scale={self.scale!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RobustLoss) and type(other) is type(self) and other.scale == self.scale

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.scale))


class TrivialLoss(RobustLoss):
    """``ρ(z) = z``: ordinary least squares (the scale cancels: ``s²·(r/s)² = r²``)."""

    name = "linear"

    def rho(self, z: Tensor) -> Tensor:
        return z

    def rho_prime(self, z: Tensor) -> Tensor:
        return torch.ones_like(z)


class HuberLoss(RobustLoss):
    """``ρ(z) = z`` for ``z ≤ 1``, ``2√z − 1`` beyond: quadratic inside the scale, linear outside.

    ``ρ'(z) = 1`` for ``z ≤ 1`` and ``1/√z`` beyond; ``ρ`` and ``ρ'`` are continuous at ``z = 1``.
    """

    name = "huber"

    def rho(self, z: Tensor) -> Tensor:
        # the clamp keeps the unused branch's sqrt away from 0, so autograd through where() stays finite
        return torch.where(z <= 1.0, z, 2.0 * torch.sqrt(z.clamp(min=1.0)) - 1.0)

    def rho_prime(self, z: Tensor) -> Tensor:
        return torch.where(z <= 1.0, torch.ones_like(z), torch.rsqrt(z.clamp(min=1.0)))


class SoftL1Loss(RobustLoss):
    """``ρ(z) = 2(√(1+z) − 1)``, ``ρ'(z) = 1/√(1+z)``: a smooth approximation of the absolute value."""

    name = "soft_l1"

    def rho(self, z: Tensor) -> Tensor:
        return 2.0 * (torch.sqrt(1.0 + z) - 1.0)

    def rho_prime(self, z: Tensor) -> Tensor:
        return torch.rsqrt(1.0 + z)


class CauchyLoss(RobustLoss):
    """``ρ(z) = log(1+z)``, ``ρ'(z) = 1/(1+z)``: grows only logarithmically, so outliers barely count."""

    name = "cauchy"

    def rho(self, z: Tensor) -> Tensor:
        return torch.log1p(z)

    def rho_prime(self, z: Tensor) -> Tensor:
        return 1.0 / (1.0 + z)


_BY_NAME: dict[str, type[RobustLoss]] = {cls.name: cls for cls in (TrivialLoss, HuberLoss, SoftL1Loss, CauchyLoss)}


def robust_loss(spec: str | RobustLoss | None, *, scale: float = 1.0) -> RobustLoss:
    """The robust loss named by ``spec``.

    Args:
        spec: ``None`` or ``"linear"`` (ordinary least squares), ``"huber"``,
            ``"soft_l1"``, ``"cauchy"``, or a :class:`RobustLoss` instance, which
            is returned as is.
        scale: the scale of a loss built from a name (ignored, and must be left
            at its default, when ``spec`` is an instance).

    Raises:
        ValueError: for an unknown name, or a ``scale`` given with an instance.
    """
    if isinstance(spec, RobustLoss):
        if scale != 1.0:
            raise ValueError(
                f"robust_loss: scale={scale!r} given together with the instance {spec!r}; "
                "set the scale on the instance instead"
            )
        return spec
    if spec is None:
        return TrivialLoss(scale)
    if isinstance(spec, str):
        cls = _BY_NAME.get(spec.lower())
        if cls is None:
            raise ValueError(
                f"robust_loss: unknown robust loss {spec!r}; expected one of {sorted(_BY_NAME)}, "
                "None, or a RobustLoss instance"
            )
        return cls(scale)
    raise ValueError(f"robust_loss: expected a name, None or a RobustLoss instance, got {type(spec).__name__}")


def irls_weights(residuals: Tensor, robust: str | RobustLoss | None) -> Tensor:
    """The IRLS weights ``w = ρ'((r/scale)²)``, elementwise, of the same shape as ``residuals``.

    ``√w ⊙ r`` and ``√w ⊙ J`` (rows scaled) give the exact gradient ``2 J̃ᵀ r̃``
    of the robust loss and the IRLS Gram matrix ``J̃ᵀJ̃``.  The weights are
    computed without autograd history (IRLS holds them fixed at the current
    point), so differentiating ``√w ⊙ r`` yields ``√w ⊙ J``.
    """
    if not isinstance(residuals, Tensor):
        raise ValueError(f"irls_weights: residuals must be a Tensor, got {type(residuals).__name__}")  # noqa: TRY004
    loss = robust_loss(robust)
    with torch.no_grad():
        return loss.rho_prime(loss.z(residuals.detach()))
