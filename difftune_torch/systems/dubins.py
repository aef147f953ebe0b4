"""The Dubins car of the paper's appendix A."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import System


class DubinsCar(System):
    """State ``(x, y, ψ, v, ω)``, control ``(F, M)``:
    ``ẋ = v cos ψ``, ``ẏ = v sin ψ``, ``ψ̇ = ω``, ``v̇ = F/m``, ``ω̇ = M/J``."""

    state_dim = 5
    control_dim = 2
    state_names = ("x", "y", "psi", "v", "omega")
    state_units = ("m", "m", "rad", "m/s", "rad/s")

    def __init__(self, mass: float = 1.0, inertia: float = 1.0) -> None:
        super().__init__()
        if mass <= 0 or inertia <= 0:
            raise ValueError(f"mass and inertia must be positive, got mass={mass}, inertia={inertia}")
        self.mass = float(mass)
        self.inertia = float(inertia)

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        psi, v, omega = x[..., 2], x[..., 3], x[..., 4]
        return torch.stack(
            [v * torch.cos(psi), v * torch.sin(psi), omega, u[..., 0] / self.mass, u[..., 1] / self.inertia],
            dim=-1,
        )
