"""Planar reference for the Dubins car: a circle driven at constant speed."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import Reference, ReferenceSamples


class PlanarCircle(Reference):
    """``x_d = r sin(ω t)``, ``y_d = r (1 − cos(ω t))``, ``ψ_d = ω t``, ``v_d = r ω``, ``ω_d = ω``.

    With the defaults (radius 1, angular rate 1) this is the unit circle of the
    paper's Dubins-car study, started at the origin heading along +x.
    """

    def __init__(self, radius: float = 1.0, rate: float = 1.0) -> None:
        if radius <= 0:
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.rate = float(rate)

    def sample(self, t: Tensor) -> ReferenceSamples:
        phase = self.rate * t
        speed = torch.full_like(t, self.radius * self.rate)
        state = torch.stack(
            [
                self.radius * torch.sin(phase),
                self.radius * (1.0 - torch.cos(phase)),
                phase,
                speed,
                torch.full_like(t, self.rate),
            ],
            dim=-1,
        )
        zeros = torch.zeros_like(t)
        return {"state": state, "dv": zeros, "domega": zeros}
