"""Inverted pendulum with a PD controller: the smallest complete model (docs/tutorials/your-own-system.md)."""

import torch

from difftune_torch import Controller, Reference, System


class Pendulum(System):
    """θ̈ = (g/l) sin θ − b θ̇ + u/I; state (θ, ω) with θ = 0 upright, control the torque u."""

    state_dim, control_dim = 2, 1

    def __init__(self, g_over_l: float = 9.81, damping: float = 0.1, inertia: float = 1.0):
        super().__init__()
        self.g_over_l, self.damping, self.inertia = g_over_l, damping, inertia

    def rhs(self, x, u):  # last-dimension ops only: works on (2,) and (B, 2) alike
        theta, omega = x[..., 0], x[..., 1]
        accel = self.g_over_l * torch.sin(theta) - self.damping * omega + u[..., 0] / self.inertia
        return torch.stack([omega, accel], dim=-1)


class PendulumPD(Controller):
    """u = k_p (θ_d − θ) + k_d (ω_d − ω). Upright is stable for k_p > I g/l: hence lower=10."""

    def __init__(self, k_p: float = 12.0, k_d: float = 1.0):
        super().__init__()
        self.add_gain("k_p", k_p, lower=10.0, upper=200.0)  # bounds per gain, from what each does
        self.add_gain("k_d", k_d, lower=0.1, upper=20.0)

    def forward(self, x, ref):  # gains are scalars, or (B,) with per-trial gains: elementwise
        error = ref["state"] - x
        return (self.k_p * error[..., 0] + self.k_d * error[..., 1]).unsqueeze(-1)


class Swing(Reference):  # θ_d = a sin(w t), ω_d = a w cos(w t)
    def __init__(self, amplitude: float = 0.5, rate: float = 2.0):
        self.amplitude, self.rate = amplitude, rate

    def sample(self, t):  # -> {"state": (N, 2)}; add keys for feed-forward terms a controller reads
        a, w = self.amplitude, self.rate
        return {"state": torch.stack([a * torch.sin(w * t), a * w * torch.cos(w * t)], dim=-1)}
