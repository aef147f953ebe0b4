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

    def rhs_jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``∂(ẋ, ẏ)/∂ψ = v(−sin ψ, cos ψ)``, ``∂(ẋ, ẏ)/∂v = (cos ψ, sin ψ)``, ``∂ψ̇/∂ω = 1``,
        ``∂v̇/∂F = 1/m``, ``∂ω̇/∂M = 1/J``; the rest 0. One sample or a batch."""
        psi, v = x[..., 2], x[..., 3]
        cos_psi, sin_psi = torch.cos(psi), torch.sin(psi)
        zero, one = torch.zeros_like(psi), torch.ones_like(psi)
        df_dx = torch.stack(
            [
                torch.stack([zero, zero, -v * sin_psi, cos_psi, zero], dim=-1),
                torch.stack([zero, zero, v * cos_psi, sin_psi, zero], dim=-1),
                torch.stack([zero, zero, zero, zero, one], dim=-1),
                torch.stack([zero] * 5, dim=-1),
                torch.stack([zero] * 5, dim=-1),
            ],
            dim=-2,
        )
        df_du = torch.stack(
            [
                torch.stack([zero, zero], dim=-1),
                torch.stack([zero, zero], dim=-1),
                torch.stack([zero, zero], dim=-1),
                torch.stack([one / self.mass, zero], dim=-1),
                torch.stack([zero, one / self.inertia], dim=-1),
            ],
            dim=-2,
        )
        return df_dx, df_du
