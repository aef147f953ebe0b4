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
