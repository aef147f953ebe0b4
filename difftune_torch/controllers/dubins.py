"""The PD tracking controller of the paper's appendix A, for the Dubins car."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from .base import Controller


class DubinsTrackingController(Controller):
    """``F = m[k_p((x_d−x)cos ψ + (y_d−y) sin ψ) + k_v(v_d cos(ψ_d−ψ) − v) + v̇_d cos(ψ_d−ψ) − v_d ω_d sin(ψ_d−ψ)]``,
    ``M = J[k_ψ(ψ_d−ψ) + k_ω(ω_d−ω) + ω̇_d]``; no angle wrapping, no clipping.

    Reads ``ref["state"] = (x_d, y_d, ψ_d, v_d, ω_d)``, ``ref["dv"]`` and ``ref["domega"]``.
    """

    def __init__(
        self,
        k_p: float = 5.0,
        k_v: float = 5.0,
        k_psi: float = 5.0,
        k_omega: float = 5.0,
        lower: float = 0.1,
        mass: float = 1.0,
        inertia: float = 1.0,
    ) -> None:
        super().__init__()
        for name, value in (("k_p", k_p), ("k_v", k_v), ("k_psi", k_psi), ("k_omega", k_omega)):
            self.add_gain(name, value, lower=lower)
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
