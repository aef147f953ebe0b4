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
