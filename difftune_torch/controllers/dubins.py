"""The PD tracking controller of the paper's appendix A, for the Dubins car."""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from .base import Controller


class DubinsTrackingController(Controller):
    """``F = m[k_p((x_d−x)cos ψ + (y_d−y) sin ψ) + k_v(v_d cos(ψ_d−ψ) − v) + v̇_d cos(ψ_d−ψ) − v_d ω_d sin(ψ_d−ψ)]``,
    ``M = J[k_ψ(ψ_d−ψ) + k_ω(ω_d−ω) + ω̇_d]``; no angle wrapping, no clipping.

    Reads ``ref["state"] = (x_d, y_d, ψ_d, v_d, ω_d)``, ``ref["dv"]`` and ``ref["domega"]``.

    ``lower`` and ``upper`` bound the gains: one number for all four, or a mapping from
    gain name to its bound (``upper={"k_p": 50.0}``; a gain left out keeps the default,
    ``0.1`` below and no bound above).
    """

    GAINS = ("k_p", "k_v", "k_psi", "k_omega")

    def __init__(
        self,
        k_p: float = 5.0,
        k_v: float = 5.0,
        k_psi: float = 5.0,
        k_omega: float = 5.0,
        lower: float | Mapping[str, float] = 0.1,
        upper: float | Mapping[str, float] = math.inf,
        mass: float = 1.0,
        inertia: float = 1.0,
    ) -> None:
        super().__init__()
        lowers, uppers = _per_gain(lower, 0.1, "lower"), _per_gain(upper, math.inf, "upper")
        for name, value in zip(self.GAINS, (k_p, k_v, k_psi, k_omega), strict=True):
            self.add_gain(name, value, lower=lowers[name], upper=uppers[name])
        self.mass = float(mass)
        self.inertia = float(inertia)

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        desired = ref["state"]
        px, py, psi, v, omega = (x[..., i] for i in range(5))
        xd, yd, psid, vd, omegad = (desired[..., i] for i in range(5))
        heading_error = psid - psi
        along_track = (xd - px) * torch.cos(psi) + (yd - py) * torch.sin(psi)
        force = self.mass * (
            self.k_p * along_track
            + self.k_v * (vd * torch.cos(heading_error) - v)
            + ref["dv"] * torch.cos(heading_error)
            - vd * omegad * torch.sin(heading_error)
        )
        moment = self.inertia * (self.k_psi * heading_error + self.k_omega * (omegad - omega) + ref["domega"])
        return torch.stack([force, moment], dim=-1)

    def control_jacobians(self, x: Tensor, ref: Mapping[str, Tensor], theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(u, ∂u/∂x, ∂u/∂θ)`` by hand, for one sample or a batch (leading dimensions of ``x``).

        With ``e = ψ_d − ψ`` and the along-track error ``a = (x_d−x)cos ψ + (y_d−y)sin ψ``::

            ∂F/∂(x, y) = −m k_p (cos ψ, sin ψ),  ∂F/∂v = −m k_v,
            ∂F/∂ψ = m[k_p ((y_d−y)cos ψ − (x_d−x)sin ψ) + (k_v v_d + v̇_d) sin e + v_d ω_d cos e],
            ∂M/∂ψ = −J k_ψ,  ∂M/∂ω = −J k_ω,
            ∂F/∂θ = m (a, v_d cos e − v, 0, 0),  ∂M/∂θ = J (0, 0, e, ω_d − ω).
        """
        desired = ref["state"]
        px, py, psi, v, omega = (x[..., i] for i in range(5))
        xd, yd, psid, vd, omegad = (desired[..., i] for i in range(5))
        k_p, k_v, k_psi, k_omega = (theta[..., i] for i in range(4))
        m, J = self.mass, self.inertia
        e = psid - psi
        cos_psi, sin_psi, cos_e, sin_e = torch.cos(psi), torch.sin(psi), torch.cos(e), torch.sin(e)
        along = (xd - px) * cos_psi + (yd - py) * sin_psi
        speed_term = vd * cos_e - v
        force = m * (k_p * along + k_v * speed_term + ref["dv"] * cos_e - vd * omegad * sin_e)
        moment = J * (k_psi * e + k_omega * (omegad - omega) + ref["domega"])
        zero = torch.zeros_like(px)
        dF_dpsi = m * (k_p * ((yd - py) * cos_psi - (xd - px) * sin_psi) + (k_v * vd + ref["dv"]) * sin_e)
        dF_dpsi = dF_dpsi + m * vd * omegad * cos_e
        dF_dx = torch.stack([-m * k_p * cos_psi, -m * k_p * sin_psi, dF_dpsi, -m * k_v, zero], dim=-1)
        dM_dx = torch.stack([zero, zero, -J * k_psi, zero, -J * k_omega], dim=-1)
        dF_dtheta = torch.stack([m * along, m * speed_term, zero, zero], dim=-1)
        dM_dtheta = torch.stack([zero, zero, J * e, J * (omegad - omega)], dim=-1)
        u = torch.stack([force, moment], dim=-1)
        return u, torch.stack([dF_dx, dM_dx], dim=-2), torch.stack([dF_dtheta, dM_dtheta], dim=-2)


def _per_gain(bound: float | Mapping[str, float], default: float, what: str) -> dict[str, float]:
    """``bound`` for every gain of :class:`DubinsTrackingController`, by name."""
    if not isinstance(bound, Mapping):
        return dict.fromkeys(DubinsTrackingController.GAINS, float(bound))
    unknown = sorted(set(bound) - set(DubinsTrackingController.GAINS))
    if unknown:
        raise ValueError(
            f"DubinsTrackingController: {what} names unknown gains {unknown} "
            f"(the gains are {list(DubinsTrackingController.GAINS)})"
        )
    return {name: float(bound.get(name, default)) for name in DubinsTrackingController.GAINS}
