"""A gymnasium-style pendulum (Pendulum-v1's constants) under a PD tracking controller.

Its forward-Euler model step goes unstable before the RK4 plant does: the Euler
closed loop's step Jacobian ``[[1, dt], [-dt(g/l cos φ + k_p), 1 - dt k_d]]`` has
determinant ``1 - dt k_d + dt² (g/l cos φ + k_p)``, above 1 (complex eigenvalues
outside the unit circle) once ``dt (g/l cos φ + k_p) > k_d``, where the sampled
RK4 loop is still stable. The semi-implicit (symplectic) Euler step has
determinant ``1 - dt k_d`` instead.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from difftune_torch.controllers.base import Controller
from difftune_torch.loss import TrackingLoss
from difftune_torch.systems.base import System
from difftune_torch.trajectories import sample_times
from difftune_torch.trajectories.base import Reference, ReferenceSamples


class Pendulum(System):
    """State ``(φ, ω)``, control ``τ``: ``φ̇ = ω``, ``ω̇ = −(g/l) sin φ + τ / (m l²)``.

    ``semi_implicit=True`` makes :meth:`step` the symplectic Euler step
    (``ω`` first, then ``φ`` with the new ``ω``); otherwise it is forward Euler.
    """

    state_dim = 2
    control_dim = 1
    state_names = ("phi", "omega")

    def __init__(
        self, gravity: float = 10.0, mass: float = 1.0, length: float = 1.0, semi_implicit: bool = False
    ) -> None:
        super().__init__()
        self.gravity, self.mass, self.length = float(gravity), float(mass), float(length)
        self.semi_implicit = bool(semi_implicit)

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        phi, omega = x[..., 0], x[..., 1]
        accel = -(self.gravity / self.length) * torch.sin(phi) + u[..., 0] / (self.mass * self.length**2)
        return torch.stack([omega, accel], dim=-1)

    def step(self, x: Tensor, u: Tensor, dt: float) -> Tensor:
        if not self.semi_implicit:
            return x + dt * self.rhs(x, u)
        omega = x[..., 1] + dt * self.rhs(x, u)[..., 1]
        return torch.stack([x[..., 0] + dt * omega, omega], dim=-1)


class PDController(Controller):
    """``τ = k_p (φ_d − φ) + k_d (ω_d − ω)``, gains ``≥ 0.1``, ``k_d ≤ k_d_max``."""

    def __init__(self, k_p: float = 5.0, k_d: float = 1.0, k_d_max: float = float("inf")) -> None:
        super().__init__()
        self.add_gain("k_p", k_p, lower=0.1)
        self.add_gain("k_d", k_d, lower=0.1, upper=k_d_max)

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        error = ref["state"] - x
        return (self.k_p * error[..., 0] + self.k_d * error[..., 1]).unsqueeze(-1)


class Swing(Reference):
    """``φ_d = a sin t``, ``ω_d = a cos t``."""

    def __init__(self, amplitude: float = 1.0) -> None:
        self.amplitude = float(amplitude)

    def sample(self, t: Tensor) -> ReferenceSamples:
        return {"state": self.amplitude * torch.stack([torch.sin(t), torch.cos(t)], dim=-1)}


def pendulum_problem(
    duration: float = 10.0,
    dt: float = 0.05,
    control_weight: float = 1e-3,
    semi_implicit: bool = False,
    k_p: float = 5.0,
    k_d: float = 1.0,
    k_d_max: float = 2.0,
):
    model = Pendulum(semi_implicit=semi_implicit)
    controller = PDController(k_p, k_d, k_d_max)
    times = sample_times(duration, dt)
    reference = Swing()(times)
    loss = TrackingLoss([1.0, 0.0], control_weight)
    return model, controller, times, reference, torch.zeros(2), loss
