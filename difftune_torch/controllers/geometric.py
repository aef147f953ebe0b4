"""The geometric tracking controller on SE(3) of Lee, Leok and McClamroch (2010), NED frame."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from ..lie import cross, dot, hat, vee
from ..systems.quadrotor import rigid_body_inertia, split_state
from .base import Controller


def _matvec(M: Tensor, v: Tensor) -> Tensor:
    """``M v`` for ``M (..., 3, 3)``, ``v (..., 3)``."""
    return (M * v.unsqueeze(-2)).sum(-1)


def normalise_with_derivatives(u: Tensor, du: Tensor, ddu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``n = u/‖u‖`` and its first two time derivatives from those of ``u``."""
    inv = torch.rsqrt(dot(u, u))[..., None]  # 1/‖u‖
    n = u * inv
    inv2 = inv * inv
    # with c = (u·u̇)/‖u‖²: ṅ = (u̇ − c u)/‖u‖, n̈ = (ü − 2c u̇ − ((u̇·u̇ + u·ü)/‖u‖² − 3c²) u)/‖u‖
    c = dot(u, du)[..., None] * inv2
    dn = (du - c * u) * inv
    k = (dot(du, du)[..., None] + dot(u, ddu)[..., None]) * inv2 - 3.0 * c * c
    ddn = (ddu - 2.0 * c * du - k * u) * inv
    return n, dn, ddn


# -- forward-mode tangents by hand: a vector's tangent is (..., 3, K), a scalar's (..., K) ----------


def _outer(a: Tensor, t: Tensor) -> Tensor:
    """``a ⊗ t``: a vector ``a (..., 3)`` times a scalar's tangent ``t (..., K)``, ``(..., 3, K)``."""
    return a[..., :, None] * t[..., None, :]


def _dot_tangent(a: Tensor, ta: Tensor | None, b: Tensor, tb: Tensor | None) -> Tensor:
    """The tangent ``(..., K)`` of ``a·b``."""
    out = 0.0
    if ta is not None:
        out = out + (ta * b[..., :, None]).sum(-2)
    if tb is not None:
        out = out + (a[..., :, None] * tb).sum(-2)
    return out


def _cross_columns(a: Tensor, t: Tensor) -> Tensor:
    """``a × t_k`` for every column ``t_k`` of ``t (..., 3, K)``, elementwise (no small matrix products)."""
    a0, a1, a2 = (a[..., i, None] for i in range(3))
    t0, t1, t2 = t[..., 0, :], t[..., 1, :], t[..., 2, :]
    return torch.stack([a1 * t2 - a2 * t1, a2 * t0 - a0 * t2, a0 * t1 - a1 * t0], dim=-2)


def _cross_tangent(a: Tensor, ta: Tensor | None, b: Tensor, tb: Tensor | None) -> Tensor:
    """The tangent of ``a × b``: ``a × tb − b × ta``."""
    out = 0.0
    if tb is not None:
        out = out + _cross_columns(a, tb)
    if ta is not None:
        out = out - _cross_columns(b, ta)
    return out


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` of small matrices as a product and a sum (elementwise work, where batched ``bmm``
    of tiny matrices is slow)."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def _normalise_tangents(
    u: Tensor, tu: Tensor, du: Tensor, tdu: Tensor, ddu: Tensor, tddu: Tensor
) -> tuple[Tensor, ...]:
    """:func:`normalise_with_derivatives` and the tangents of its three outputs: ``(n, tn, ṅ, tṅ, n̈, tn̈)``."""
    inv = torch.rsqrt(dot(u, u))
    t_inv = -(inv**3)[..., None] * _dot_tangent(u, tu, u, None)
    n = u * inv[..., None]
    t_n = tu * inv[..., None, None] + _outer(u, t_inv)
    inv2 = inv * inv
    t_inv2 = 2.0 * inv[..., None] * t_inv
    s1 = dot(u, du)
    c = s1 * inv2
    t_c = _dot_tangent(u, tu, du, tdu) * inv2[..., None] + s1[..., None] * t_inv2
    w = du - c[..., None] * u
    t_w = tdu - _outer(u, t_c) - c[..., None, None] * tu
    dn = w * inv[..., None]
    t_dn = t_w * inv[..., None, None] + _outer(w, t_inv)
    s2 = dot(du, du) + dot(u, ddu)
    t_s2 = 2.0 * _dot_tangent(du, tdu, du, None) + _dot_tangent(u, tu, ddu, tddu)
    k = s2 * inv2 - 3.0 * c * c
    t_k = t_s2 * inv2[..., None] + s2[..., None] * t_inv2 - 6.0 * c[..., None] * t_c
    z = ddu - 2.0 * c[..., None] * du - k[..., None] * u
    t_z = tddu - 2.0 * _outer(du, t_c) - 2.0 * c[..., None, None] * tdu - _outer(u, t_k) - k[..., None, None] * tu
    ddn = z * inv[..., None]
    t_ddn = t_z * inv[..., None, None] + _outer(z, t_inv)
    return n, t_n, dn, t_dn, ddn, t_ddn


def _commanded_attitude_tangents(A: Tensor, dA: Tensor, ddA: Tensor, ref: Mapping[str, Tensor]) -> tuple[Tensor, ...]:
    """``Rc, Ωc, Ω̇c`` of :meth:`GeometricController.evaluate` from ``A, Ȧ, Ä``, each with its tangent in the
    9 directions of ``(A, Ȧ, Ä)``: ``(Rc, tRc (..., 3, 3, 9), Ωc, tΩc (..., 3, 9), Ω̇c, tΩ̇c (..., 3, 9))``."""
    lead = A.shape[:-1]
    unit = torch.eye(9, dtype=A.dtype, device=A.device).expand(*lead, 9, 9)
    b3c, t_b3c, db3c, t_db3c, ddb3c, t_ddb3c = _normalise_tangents(
        -A, -unit[..., 0:3, :], -dA, -unit[..., 3:6, :], -ddA, -unit[..., 6:9, :]
    )
    b1d, db1d, ddb1d = ref["b1d"], ref["b1d_dot"], ref["b1d_ddot"]
    C = cross(b3c, b1d)
    t_C = _cross_tangent(b3c, t_b3c, b1d, None)
    dC = cross(db3c, b1d) + cross(b3c, db1d)
    t_dC = _cross_tangent(db3c, t_db3c, b1d, None) + _cross_tangent(b3c, t_b3c, db1d, None)
    ddC = cross(ddb3c, b1d) + 2.0 * cross(db3c, db1d) + cross(b3c, ddb1d)
    t_ddC = (
        _cross_tangent(ddb3c, t_ddb3c, b1d, None)
        + 2.0 * _cross_tangent(db3c, t_db3c, db1d, None)
        + _cross_tangent(b3c, t_b3c, ddb1d, None)
    )
    b2c, t_b2c, db2c, t_db2c, ddb2c, t_ddb2c = _normalise_tangents(C, t_C, dC, t_dC, ddC, t_ddC)
    b1c = cross(b2c, b3c)
    t_b1c = _cross_tangent(b2c, t_b2c, b3c, t_b3c)
    db1c = cross(db2c, b3c) + cross(b2c, db3c)
    t_db1c = _cross_tangent(db2c, t_db2c, b3c, t_b3c) + _cross_tangent(b2c, t_b2c, db3c, t_db3c)
    ddb1c = cross(ddb2c, b3c) + 2.0 * cross(db2c, db3c) + cross(b2c, ddb3c)
    t_ddb1c = (
        _cross_tangent(ddb2c, t_ddb2c, b3c, t_b3c)
        + 2.0 * _cross_tangent(db2c, t_db2c, db3c, t_db3c)
        + _cross_tangent(b2c, t_b2c, ddb3c, t_ddb3c)
    )
    omega_c = torch.stack([dot(b3c, db2c), dot(b1c, db3c), dot(b2c, db1c)], dim=-1)
    t_omega_c = torch.stack(
        [
            _dot_tangent(b3c, t_b3c, db2c, t_db2c),
            _dot_tangent(b1c, t_b1c, db3c, t_db3c),
            _dot_tangent(b2c, t_b2c, db1c, t_db1c),
        ],
        dim=-2,
    )
    o0, o1, o2 = omega_c[..., 0], omega_c[..., 1], omega_c[..., 2]
    t_o0, t_o1, t_o2 = t_omega_c[..., 0, :], t_omega_c[..., 1, :], t_omega_c[..., 2, :]
    domega_c = torch.stack([dot(b3c, ddb2c) - o1 * o2, dot(b1c, ddb3c) - o0 * o2, dot(b2c, ddb1c) - o0 * o1], dim=-1)
    t_domega_c = torch.stack(
        [
            _dot_tangent(b3c, t_b3c, ddb2c, t_ddb2c) - t_o1 * o2[..., None] - o1[..., None] * t_o2,
            _dot_tangent(b1c, t_b1c, ddb3c, t_ddb3c) - t_o0 * o2[..., None] - o0[..., None] * t_o2,
            _dot_tangent(b2c, t_b2c, ddb1c, t_ddb1c) - t_o0 * o1[..., None] - o0[..., None] * t_o1,
        ],
        dim=-2,
    )
    Rc = torch.stack([b1c, b2c, b3c], dim=-1)
    t_Rc = torch.stack([t_b1c, t_b2c, t_b3c], dim=-2)
    return Rc, t_Rc, omega_c, t_omega_c, domega_c, t_domega_c


class GeometricController(Controller):
    """Lee's geometric controller with per-axis gains ``k_x, k_v, k_R, k_Omega`` (each ``(3,)``).

    With ``e_x = p − p_d``, ``e_v = v − v_d``::

        A   = −k_x∘e_x − k_v∘e_v − m g e3 + m p̈_d,     f = −A·(R e3)
        b3c = −A/‖A‖,  b2c = (b3c × b1d)/‖b3c × b1d‖,  b1c = b2c × b3c,  Rc = [b1c b2c b3c]
        Ωc  = vee(Rcᵀ Ṙc),  Ω̇c = vee(Rcᵀ R̈c − Ωc^ Ωc^)
        e_R = ½ vee(Rcᵀ R − Rᵀ Rc),  e_Ω = Ω − Rᵀ Rc Ωc
        M   = −k_R∘e_R − k_Ω∘e_Ω + Ω × JΩ − J(Ω^ Rᵀ Rc Ωc − Rᵀ Rc Ω̇c)

    ``Ṙc`` and ``R̈c`` come from the analytic derivatives of ``A``: ``Ȧ`` uses the
    acceleration the thrust implies, ``a = g e3 − (f/m) R e3``, and ``Ä`` its
    derivative ``ȧ = −(ḟ R e3 + f R Ω^ e3)/m`` with ``ḟ = −Ȧ·R e3 − A·R Ω^ e3``.

    Reads ``p_d, v_d, a_d, j_d, s_d`` and ``b1d, b1d_dot, b1d_ddot`` from the
    reference (see :mod:`difftune_torch.trajectories.quadrotor`). Returns
    ``u = (f, M)``.
    """

    GAIN_NAMES = ("k_x", "k_v", "k_R", "k_Omega")

    def __init__(
        self,
        k_x: float | Sequence[float] = 16.0,
        k_v: float | Sequence[float] = 5.6,
        k_R: float | Sequence[float] = 8.81,
        k_Omega: float | Sequence[float] = 2.54,
        lower: float = 0.5,
        upper: float = math.inf,
        mass: float = 4.34,
        inertia: Sequence[float] = (0.0820, 0.0845, 0.1377),
        gravity: float = 9.81,
    ) -> None:
        super().__init__()
        for name, value in zip(self.GAIN_NAMES, (k_x, k_v, k_R, k_Omega)):
            self.add_gain(name, value, lower=lower, upper=upper, shape=(3,))
        self.mass, self.gravity = float(mass), float(gravity)
        self.register_buffer("inertia", rigid_body_inertia(mass, inertia))

    @classmethod
    def for_system(cls, system, **gains) -> GeometricController:
        """A controller whose model parameters (mass, inertia, gravity) are those of a ``Quadrotor``."""
        return cls(mass=system.mass, inertia=system.inertia.tolist(), gravity=system.gravity, **gains)

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        out = self.evaluate(x, ref)
        return torch.cat([out["f"][..., None], out["M"]], dim=-1)

    def forward_mode_jacobians(
        self, x: Tensor, ref: Mapping[str, Tensor], theta: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(u (4,), ∂u/∂x (4, 18), ∂u/∂θ (4, 12))`` by hand, for one sample or a batch: the contract of
        :meth:`~difftune_torch.controllers.base.Controller.control_jacobians`, equal to ``jacrev``'s to
        round-off. It is not this controller's ``control_jacobians``: its 30 tangents cost more than
        ``jacrev``'s 4 cotangents, eager and compiled (``python -m benchmarks.controller_jacobians``
        times both); assign ``control_jacobians = GeometricController.forward_mode_jacobians`` in a
        subclass to use it.

        Forward-mode tangents written out with the product rule, in three stages:

        1. ``A, Ȧ, Ä`` (9 numbers) and their derivatives with respect to ``z = (x, θ)`` (30
           directions): short formulas through ``f``, ``a`` and ``ȧ`` of :meth:`evaluate`.
        2. ``b3c, b2c, b1c``, ``Ωc``, ``Ω̇c`` as functions of ``(A, Ȧ, Ä)`` alone: the two
           normalisations with their tangents in those 9 directions, then chained with stage 1's
           ``9 × 30`` Jacobian.
        3. ``Q = RᵀRc``, ``e_R = ½ vee(Qᵀ − Q)``, ``e_Ω = Ω − QΩc`` and the moment, with ``∂R/∂x``
           the identity on the entries of ``R``.

        ``Ωc = (b3c·ḃ2c, b1c·ḃ3c, b2c·ḃ1c)`` and
        ``Ω̇c = (b3c·b̈2c − Ωc₁Ωc₂, b1c·b̈3c − Ωc₀Ωc₂, b2c·b̈1c − Ωc₀Ωc₁)`` are the entries of
        ``vee(RcᵀṘc)`` and ``vee(RcᵀR̈c − Ωc^Ωc^)`` that :meth:`evaluate` takes.
        """
        m, g = self.mass, self.gravity
        J = self.inertia.to(x)
        p, v, omega, R = split_state(x)
        gains = self.unflatten_gains(theta)
        k_x, k_v, k_R, k_Omega = gains["k_x"], gains["k_v"], gains["k_R"], gains["k_Omega"]
        lead = x.shape[:-1]
        n, q = x.shape[-1], theta.shape[-1]
        basis = torch.eye(n + q, dtype=x.dtype, device=x.device).expand(*lead, n + q, n + q)
        t_p, t_v, t_omega = basis[..., 0:3, :], basis[..., 3:6, :], basis[..., 6:9, :]
        t_R = basis[..., 9:18, :].unflatten(-2, (3, 3))
        t_kx, t_kv, t_kR, t_kOmega = (basis[..., n + 3 * i : n + 3 * i + 3, :] for i in range(4))
        e3 = torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype, device=x.device)

        def scaled(k: Tensor, t_k: Tensor, e: Tensor, t_e: Tensor) -> Tensor:  # tangent of k∘e
            return t_k * e[..., :, None] + k[..., :, None] * t_e

        # stage 1: A, Ȧ, Ä and their derivatives in z
        e_x, e_v = p - ref["p_d"], v - ref["v_d"]
        A = -k_x * e_x - k_v * e_v - m * g * e3 + m * ref["a_d"]
        t_A = -scaled(k_x, t_kx, e_x, t_p) - scaled(k_v, t_kv, e_v, t_v)
        b3, t_b3 = R[..., :, 2], t_R[..., :, 2, :]
        f = -dot(A, b3)
        t_f = -_dot_tangent(A, t_A, b3, t_b3)
        e_a = g * e3 - (f / m)[..., None] * b3 - ref["a_d"]
        t_ea = -(_outer(b3, t_f) + f[..., None, None] * t_b3) / m
        dA = -k_x * e_v - k_v * e_a + m * ref["j_d"]
        t_dA = -scaled(k_x, t_kx, e_v, t_v) - scaled(k_v, t_kv, e_a, t_ea)
        w_x, w_y = omega[..., 0], omega[..., 1]
        db3 = R[..., :, 0] * w_y[..., None] - R[..., :, 1] * w_x[..., None]  # R (Ω × e3)
        t_db3 = (
            t_R[..., :, 0, :] * w_y[..., None, None]
            + _outer(R[..., :, 0], t_omega[..., 1, :])
            - t_R[..., :, 1, :] * w_x[..., None, None]
            - _outer(R[..., :, 1], t_omega[..., 0, :])
        )
        df = -dot(dA, b3) - dot(A, db3)
        t_df = -_dot_tangent(dA, t_dA, b3, t_b3) - _dot_tangent(A, t_A, db3, t_db3)
        dacc = -(df[..., None] * b3 + f[..., None] * db3) / m
        t_dacc = -(_outer(b3, t_df) + df[..., None, None] * t_b3 + _outer(db3, t_f) + f[..., None, None] * t_db3) / m
        ddA = -k_x * e_a - k_v * (dacc - ref["j_d"]) + m * ref["s_d"]
        t_ddA = -scaled(k_x, t_kx, e_a, t_ea) - scaled(k_v, t_kv, dacc - ref["j_d"], t_dacc)
        dA_dz = torch.cat([t_A, t_dA, t_ddA], dim=-2)  # (..., 9, 30)

        # stage 2: the commanded attitude in the 9 directions of (A, Ȧ, Ä), then in z
        Rc, t_Rc, omega_c, t_omega_c, domega_c, t_domega_c = _commanded_attitude_tangents(A, dA, ddA, ref)
        t_Rc = _mm(t_Rc, dA_dz.unsqueeze(-3))  # (..., 3, 3, 30)
        t_omega_c = _mm(t_omega_c, dA_dz)
        t_domega_c = _mm(t_domega_c, dA_dz)

        # stage 3: the attitude errors and the moment
        Q = _mm(R.transpose(-1, -2), Rc)
        # ∂Q_ij = Σ_a (∂R_ai Rc_aj + R_ai ∂Rc_aj)
        t_Q = (t_R.unsqueeze(-2) * Rc[..., :, None, :, None]).sum(-4) + (
            R[..., :, :, None, None] * t_Rc.unsqueeze(-3)
        ).sum(-4)
        e_R = 0.5 * torch.stack(
            [Q[..., 1, 2] - Q[..., 2, 1], Q[..., 2, 0] - Q[..., 0, 2], Q[..., 0, 1] - Q[..., 1, 0]], -1
        )
        t_eR = 0.5 * torch.stack(
            [
                t_Q[..., 1, 2, :] - t_Q[..., 2, 1, :],
                t_Q[..., 2, 0, :] - t_Q[..., 0, 2, :],
                t_Q[..., 0, 1, :] - t_Q[..., 1, 0, :],
            ],
            dim=-2,
        )
        omega_b = _matvec(Q, omega_c)
        t_omega_b = (t_Q * omega_c[..., None, :, None]).sum(-2) + _mm(Q, t_omega_c)
        e_Omega = omega - omega_b
        t_eOmega = t_omega - t_omega_b
        Q_domega_c = _matvec(Q, domega_c)
        t_Q_domega_c = (t_Q * domega_c[..., None, :, None]).sum(-2) + _mm(Q, t_domega_c)
        J_omega = J * omega
        moment = -k_R * e_R - k_Omega * e_Omega + cross(omega, J_omega) - J * (cross(omega, omega_b) - Q_domega_c)
        t_moment = (
            -scaled(k_R, t_kR, e_R, t_eR)
            - scaled(k_Omega, t_kOmega, e_Omega, t_eOmega)
            + _cross_tangent(omega, t_omega, J_omega, J[..., :, None] * t_omega)
            - J[..., :, None] * (_cross_tangent(omega, t_omega, omega_b, t_omega_b) - t_Q_domega_c)
        )
        u = torch.cat([f[..., None], moment], dim=-1)
        t_u = torch.cat([t_f[..., None, :], t_moment], dim=-2)
        return u, t_u[..., :n], t_u[..., n:]

    def evaluate(self, x: Tensor, ref: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The control and its intermediates: ``f, M, A, dA, ddA, Rc, dRc, ddRc, Omega_c, dOmega_c, e_R, e_Omega``."""
        m, g = self.mass, self.gravity
        J = self.inertia.to(x)
        p, v, omega, R = split_state(x)
        e3 = torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype, device=x.device)
        k_x, k_v, k_R, k_Omega = self.k_x, self.k_v, self.k_R, self.k_Omega

        # translational loop and the thrust
        e_x = p - ref["p_d"]
        e_v = v - ref["v_d"]
        A = -k_x * e_x - k_v * e_v - m * g * e3 + m * ref["a_d"]
        b3 = R[..., :, 2]
        f = -dot(A, b3)

        # derivatives of A through the acceleration the thrust implies
        acc = g * e3 - (f / m)[..., None] * b3
        e_a = acc - ref["a_d"]
        dA = -k_x * e_v - k_v * e_a + m * ref["j_d"]
        db3 = _matvec(R, cross(omega, e3.expand_as(omega)))
        df = -dot(dA, b3) - dot(A, db3)
        dacc = -(df[..., None] * b3 + f[..., None] * db3) / m
        ddA = -k_x * e_a - k_v * (dacc - ref["j_d"]) + m * ref["s_d"]

        # the commanded attitude and its derivatives
        b3c, db3c, ddb3c = normalise_with_derivatives(-A, -dA, -ddA)
        b1d, db1d, ddb1d = ref["b1d"], ref["b1d_dot"], ref["b1d_ddot"]
        C = cross(b3c, b1d)
        dC = cross(db3c, b1d) + cross(b3c, db1d)
        ddC = cross(ddb3c, b1d) + 2.0 * cross(db3c, db1d) + cross(b3c, ddb1d)
        b2c, db2c, ddb2c = normalise_with_derivatives(C, dC, ddC)
        b1c = cross(b2c, b3c)
        db1c = cross(db2c, b3c) + cross(b2c, db3c)
        ddb1c = cross(ddb2c, b3c) + 2.0 * cross(db2c, db3c) + cross(b2c, ddb3c)
        Rc = torch.stack([b1c, b2c, b3c], dim=-1)
        dRc = torch.stack([db1c, db2c, db3c], dim=-1)
        ddRc = torch.stack([ddb1c, ddb2c, ddb3c], dim=-1)
        Rc_T = Rc.transpose(-1, -2)
        omega_c = vee(Rc_T @ dRc)
        W_c = hat(omega_c)
        domega_c = vee(Rc_T @ ddRc - W_c @ W_c)

        # attitude loop and the moment
        R_T_Rc = R.transpose(-1, -2) @ Rc
        e_R = 0.5 * vee(Rc_T @ R - R_T_Rc)
        omega_c_body = _matvec(R_T_Rc, omega_c)
        e_Omega = omega - omega_c_body
        moment = (
            -k_R * e_R
            - k_Omega * e_Omega
            + cross(omega, J * omega)
            - J * (cross(omega, omega_c_body) - _matvec(R_T_Rc, domega_c))
        )
        return {
            "f": f,
            "M": moment,
            "A": A,
            "dA": dA,
            "ddA": ddA,
            "Rc": Rc,
            "dRc": dRc,
            "ddRc": ddRc,
            "Omega_c": omega_c,
            "dOmega_c": domega_c,
            "e_R": e_R,
            "e_Omega": e_Omega,
        }
