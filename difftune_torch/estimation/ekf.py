"""An extended Kalman filter in torch, batched over trials, generic over systems and state manifolds.

The filter estimates the state of a :class:`~difftune_torch.systems.base.System`
whose discrete model ``x_{k+1} = f(x_k, u_k, dt)`` is ``system.step`` (the same
model the sensitivities use) from a :class:`~.sensors.Sensor`'s measurements
``y = h(x, u) + ν``. It is an *error-state* filter: the covariance ``P`` lives on
a local error ``δ`` of dimension ``d`` (a :class:`Manifold`), and the state is
corrected by a retraction ``x ⊞ δ``. On a vector space ``⊞`` is ``+`` and this is
the ordinary EKF; for the quadrotor the attitude error is a rotation vector,
``R ⊞ δθ = R exp(δθ^)``, so ``R`` stays on SO(3) and ``P`` is ``12 × 12``.

The Jacobians come from :mod:`torch.func` (``jacfwd`` in the error ``δ``, shared by the trials),
as the sensitivities' do::

    F = ∂/∂δ [ f(x̂ ⊞ δ, u) ⊟ f(x̂, u) ]|δ=0,        H = ∂/∂δ h(x̂⁻ ⊞ δ, u)|δ=0

Predict: ``x̂⁻ = f(x̂, u)``, ``P⁻ = F P Fᵀ + Q``. Update: ``S = H P⁻ Hᵀ + R``,
``K = P⁻ Hᵀ S⁻¹``, ``x̂ = x̂⁻ ⊞ K (y ⊖ h(x̂⁻, u))``, ``P = (I − KH) P⁻ (I − KH)ᵀ + K R Kᵀ``
(Joseph form). The covariance is not transported through the reset of the
error-state (a second-order effect at these step sizes).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.func import jacfwd

from ..lie import exp_so3, vee
from ..systems.base import System
from ..systems.quadrotor import join_state, split_state
from .sensors import Sensor


class Manifold:
    """The state space's local chart: ``retract(x, δ) = x ⊞ δ`` and ``local(x0, x1) = x1 ⊟ x0``.

    The default is the vector space ``R^n`` (``d = n``). ``local`` need only be a
    chart that is exact to first order at ``x1 = x0``: the filter differentiates it
    there, and reports estimation errors with :meth:`error`.
    """

    def __init__(self, state_dim: int) -> None:
        self.state_dim = int(state_dim)

    @property
    def dim(self) -> int:
        return self.state_dim

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        return x + delta

    def local(self, x0: Tensor, x1: Tensor) -> Tensor:
        return x1 - x0

    def error(self, estimate: Tensor, truth: Tensor) -> Tensor:
        """The error of ``estimate`` against ``truth`` in the local coordinates ``(..., d)``."""
        return self.local(truth, estimate)


VectorSpace = Manifold


class QuadrotorManifold(Manifold):
    """``(p, v, Ω, R)`` with the error ``δ = (δp, δv, δΩ, δθ)`` (12 numbers), ``R ⊞ δθ = R exp(δθ^)``.

    ``local`` uses ``vee(skew(R0ᵀ R1))`` for the attitude (equal to ``log`` to first
    order, which is all the Jacobians need); :meth:`error` uses the exact
    rotation angle-axis from the geodesic so that attitude errors are in radians.
    """

    def __init__(self) -> None:
        super().__init__(18)

    @property
    def dim(self) -> int:
        return 12

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        p, v, omega, R = split_state(x)
        return join_state(
            p + delta[..., 0:3], v + delta[..., 3:6], omega + delta[..., 6:9], R @ exp_so3(delta[..., 9:12])
        )

    def local(self, x0: Tensor, x1: Tensor) -> Tensor:
        p0, v0, w0, R0 = split_state(x0)
        p1, v1, w1, R1 = split_state(x1)
        M = R0.transpose(-1, -2) @ R1
        return torch.cat([p1 - p0, v1 - v0, w1 - w0, vee(0.5 * (M - M.transpose(-1, -2)))], dim=-1)

    def error(self, estimate: Tensor, truth: Tensor) -> Tensor:
        p0, v0, w0, R0 = split_state(truth)
        p1, v1, w1, R1 = split_state(estimate)
        M = R0.transpose(-1, -2) @ R1
        trace = M.diagonal(dim1=-2, dim2=-1).sum(-1)
        angle = torch.arccos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))
        axis_sin = vee(0.5 * (M - M.transpose(-1, -2)))  # axis * sin(angle)
        s = torch.sin(angle)
        scale = torch.where(s.abs() > 1e-12, angle / s.clamp_min(1e-12), torch.ones_like(s))
        return torch.cat([p1 - p0, v1 - v0, w1 - w0, axis_sin * scale[..., None]], dim=-1)


def _as_covariance(value: Sequence[float] | float | Tensor, dim: int, name: str) -> Tensor:
    """A ``(d, d)`` covariance from standard deviations (scalar or ``(d,)``) or a full matrix."""
    if not isinstance(value, (Tensor, int, float)):
        value = [
            [float(v) for v in row] if isinstance(row, Sequence) or hasattr(row, "__iter__") else float(row)
            for row in value
        ]  # lists, tuples, OmegaConf ListConfig
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.ndim == 0:
        t = t.expand(dim)
    if t.ndim == 1:
        if t.numel() != dim:
            raise ValueError(f"{name}: {t.numel()} standard deviations for an error of dimension {dim}")
        if (t < 0).any() or not torch.isfinite(t).all():
            raise ValueError(f"{name}: standard deviations must be finite and >= 0, got {t.tolist()}")
        return torch.diag(t**2)
    if t.shape != (dim, dim):
        raise ValueError(f"{name}: expected ({dim}, {dim}), got {tuple(t.shape)}")
    return t


class ExtendedKalmanFilter:
    """Error-state EKF on ``system.step`` and ``sensor.measure``, batched over ``B`` trials.

    ``process_std``: per-step standard deviations of the error (``(d,)`` or a
    scalar; or a ``(d, d)`` covariance) — the model error per step ``dt``.
    ``initial_std``: the initial covariance's standard deviations (same forms).
    ``manifold``: the state's chart (default the vector space of ``system.state_dim``).
    """

    def __init__(
        self,
        system: System,
        sensor: Sensor,
        process_std: Sequence[float] | float | Tensor,
        initial_std: Sequence[float] | float | Tensor = 1e-3,
        manifold: Manifold | None = None,
    ) -> None:
        self.system = system
        self.sensor = sensor
        self.manifold = manifold if manifold is not None else Manifold(system.state_dim)
        if self.manifold.state_dim != system.state_dim:
            raise ValueError(
                f"ExtendedKalmanFilter: the manifold is for {self.manifold.state_dim} states, "
                f"{type(system).__name__} has {system.state_dim}"
            )
        d = self.manifold.dim
        self.Q = _as_covariance(process_std, d, "process_std")
        self.P0 = _as_covariance(initial_std, d, "initial_std")
        manifold_ = self.manifold

        def propagated_error(delta, x, u, dt, x_next):
            return manifold_.local(x_next, system.step(manifold_.retract(x, delta), u, dt))

        def measured(delta, x, u):
            return sensor.measure(manifold_.retract(x, delta), u)

        # One δ (d,) broadcast against all B trials: each trial's output depends on δ
        # through its own computation only, so jacfwd gives the (B, ·, d) per-trial
        # Jacobians in one forward-mode pass without an outer vmap over trials.
        self._F = jacfwd(propagated_error)
        self._H = jacfwd(measured)

    def initial_covariance(self, batch: int, like: Tensor) -> Tensor:
        return self.P0.to(like).expand(batch, -1, -1).clone()

    def transition_jacobian(self, x: Tensor, u: Tensor, dt: Tensor, x_next: Tensor | None = None) -> Tensor:
        """``F (B, d, d)`` of the discrete model in the error coordinates at ``x (B, n)``."""
        if x_next is None:
            x_next = self.system.step(x, u, dt)
        return self._F(x.new_zeros(self.manifold.dim), x, u, dt, x_next)

    def measurement_jacobian(self, x: Tensor, u: Tensor) -> Tensor:
        """``H (B, q, d)`` of the sensor in the error coordinates at ``x (B, n)``."""
        return self._H(x.new_zeros(self.manifold.dim), x, u)

    def predict(
        self, x: Tensor, P: Tensor, u: Tensor, dt: Tensor, F: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``x̂⁻ = f(x̂, u)``, ``P⁻ = F P Fᵀ + Q`` for ``x (B, n)``, ``P (B, d, d)``, ``u (B, m)``.

        Returns ``(x̂⁻, P⁻, F)``; pass ``F`` to reuse a Jacobian computed earlier.
        """
        x_next = self.system.step(x, u, dt)
        if F is None:
            F = self.transition_jacobian(x, u, dt, x_next)
        P_next = F @ P @ F.transpose(-1, -2) + self.Q.to(x)
        return x_next, P_next, F

    def update(
        self, x: Tensor, P: Tensor, y: Tensor, u: Tensor, H: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Correct ``x (B, n)``, ``P (B, d, d)`` with the measurement ``y (B, q)`` taken under ``u``.

        Returns ``(x̂, P, H)``; pass ``H`` to reuse a Jacobian computed earlier.
        """
        if H is None:
            H = self.measurement_jacobian(x, u)  # (B, q, d)
        R = self.sensor.covariance(x)
        HP = H @ P
        S = HP @ H.transpose(-1, -2) + R
        K = torch.linalg.solve(S, HP).transpose(-1, -2)  # P Hᵀ S⁻¹, S symmetric
        innovation = self.sensor.residual(y, self.sensor.measure(x, u))
        x_new = self.manifold.retract(x, (K @ innovation.unsqueeze(-1)).squeeze(-1))
        I_KH = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device) - K @ H
        P_new = I_KH @ P @ I_KH.transpose(-1, -2) + K @ R @ K.transpose(-1, -2)
        return x_new, 0.5 * (P_new + P_new.transpose(-1, -2)), H
