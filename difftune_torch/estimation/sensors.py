"""Sensor models: what a real system measures, with additive Gaussian noise drawn per trial.

A :class:`Sensor` maps the true state (and the held control, for quantities such
as acceleration that depend on it) to the noise-free measurement ``h(x, u)``;
its ``std`` holds one standard deviation per measured number. The noise itself
comes from a :class:`NoiseStream`, which gives every Monte Carlo trial a stream
of its own: trial ``i``'s noise depends only on ``(seed, i, draw number)``, not
on how many trials share the batch, so a trial reproduces alone or in any batch.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ..systems.quadrotor import split_state


class Sensor(abc.ABC):
    """``y = h(x, u) + ν``, ``ν ~ N(0, diag(std²))``.

    :meth:`measure` must act on the last dimension only (like ``System.rhs``) and
    be written in differentiable torch operations: the EKF differentiates it with
    :mod:`torch.func`.
    """

    #: Names of the measured numbers, for logs and error messages.
    names: tuple[str, ...] = ()

    def __init__(self, std: Sequence[float] | Tensor) -> None:
        std = torch.as_tensor(std, dtype=torch.float64).flatten()
        if not torch.isfinite(std).all() or (std <= 0).any():
            raise ValueError(f"{type(self).__name__}: std must be finite and > 0, got {std.tolist()}")
        self.std = std

    @property
    def dim(self) -> int:
        return self.std.numel()

    @abc.abstractmethod
    def measure(self, x: Tensor, u: Tensor) -> Tensor:
        """Noise-free measurement ``(..., q)`` of state ``x (..., n)`` under control ``u (..., m)``."""

    def residual(self, y: Tensor, y_hat: Tensor) -> Tensor:
        """The innovation ``y − ŷ`` (override to wrap angles)."""
        return y - y_hat

    def noisy(self, x: Tensor, u: Tensor, standard_normal: Tensor) -> Tensor:
        """``h(x, u) + std ∘ ε`` for a standard-normal draw ``ε (..., q)``."""
        return self.measure(x, u) + self.std.to(x) * standard_normal

    def covariance(self, like: Tensor) -> Tensor:
        """``R = diag(std²)`` as ``(q, q)`` in ``like``'s dtype and device."""
        return torch.diag(self.std.to(like) ** 2)


class StateSensor(Sensor):
    """Measures chosen state entries: ``y = x[..., indices] + ν``. ``angle_indices`` (positions
    within ``indices``) are wrapped to ``(−π, π]`` in the innovation."""

    def __init__(
        self,
        indices: Sequence[int],
        std: Sequence[float] | float,
        angle_indices: Sequence[int] = (),
        names: Sequence[str] | None = None,
    ) -> None:
        indices = [int(i) for i in indices]
        if not indices:
            raise ValueError("StateSensor: measure at least one state entry")
        if isinstance(std, (int, float)):
            std = [float(std)] * len(indices)
        if len(std) != len(indices):
            raise ValueError(f"StateSensor: {len(indices)} indices but {len(std)} standard deviations")
        super().__init__(std)
        self.indices = torch.tensor(indices)
        self.angle_indices = [int(i) for i in angle_indices]
        self.names = tuple(names) if names is not None else tuple(f"x[{i}]" for i in indices)

    def measure(self, x: Tensor, u: Tensor) -> Tensor:
        return x[..., self.indices.to(x.device)]

    def residual(self, y: Tensor, y_hat: Tensor) -> Tensor:
        r = y - y_hat
        if self.angle_indices:
            wrapped = wrap_angle(r[..., self.angle_indices])
            r = r.clone()
            r[..., self.angle_indices] = wrapped
        return r


def wrap_angle(a: Tensor) -> Tensor:
    """``a`` wrapped to ``(−π, π]``, differentiably."""
    return torch.atan2(torch.sin(a), torch.cos(a))


class DubinsSensor(StateSensor):
    """Dubins car: position ``(x, y)``, heading ``ψ`` and speeds ``(v, ω)`` (all five states), noisy."""

    def __init__(
        self,
        position_std: float = 0.01,
        heading_std: float = 0.01,
        speed_std: float = 0.01,
        angular_rate_std: float = 0.01,
    ) -> None:
        super().__init__(
            indices=(0, 1, 2, 3, 4),
            std=(position_std, position_std, heading_std, speed_std, angular_rate_std),
            angle_indices=(2,),
            names=("x", "y", "psi", "v", "omega"),
        )


class QuadrotorSensor(Sensor):
    """The sensors of the paper's appendix B: position, acceleration, angular velocity and yaw.

    ``y = (p, a, Ω, ψ)`` (10 numbers) with

    - ``p`` the position (world frame, NED), σ 0.014 m (motion capture / GNSS);
    - ``a = g e3 − (f/m) R e3`` the acceleration in the world frame under the held
      thrust ``f`` (an IMU's specific force rotated to the world frame and
      gravity-compensated), σ 0.02 m/s²; it carries the tilt (``R e3``) because
      the commanded thrust is known;
    - ``Ω`` the body angular velocity (gyroscope), σ 1.4e-3 rad/s;
    - ``ψ = atan2(R21, R11)`` the yaw (ZYX Euler; magnetometer / mocap heading),
      σ 1.7e-3 rad, wrapped in the innovation.

    ``mass`` and ``gravity`` are the model's (what the estimator believes).
    """

    names = ("x", "y", "z", "ax", "ay", "az", "Omega_x", "Omega_y", "Omega_z", "yaw")

    def __init__(
        self,
        position_std: float = 0.014,
        acceleration_std: float = 0.02,
        angular_velocity_std: float = 1.4e-3,
        yaw_std: float = 1.7e-3,
        mass: float = 4.34,
        gravity: float = 9.81,
    ) -> None:
        super().__init__([position_std] * 3 + [acceleration_std] * 3 + [angular_velocity_std] * 3 + [yaw_std])
        self.mass = float(mass)
        self.gravity = float(gravity)

    def measure(self, x: Tensor, u: Tensor) -> Tensor:
        p, _, omega, R = split_state(x)
        b3 = R[..., :, 2]
        e3 = torch.tensor([0.0, 0.0, self.gravity], dtype=x.dtype, device=x.device)
        acc = e3 - (u[..., 0] / self.mass)[..., None] * b3
        yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
        return torch.cat([p, acc, omega, yaw[..., None]], dim=-1)

    def residual(self, y: Tensor, y_hat: Tensor) -> Tensor:
        r = y - y_hat
        return torch.cat([r[..., :9], wrap_angle(r[..., 9:])], dim=-1)


def _mix(*words: int) -> int:
    """A well-mixed 63-bit seed from integers (numpy's SeedSequence hashing)."""
    state = np.random.SeedSequence([int(w) % 2**63 for w in words]).generate_state(2, dtype=np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])


class NoiseStream:
    """Standard-normal noise for ``num_trials`` trials, one independent stream per trial.

    Draw ``d`` of trial ``i`` is generated by a ``torch.Generator`` seeded from
    ``(seed, trial_offset + i, d)``, so it is reproducible, independent of the
    batch size, and fresh for every rollout (each tuning iteration is a new
    experiment with new noise). The whole state is ``draws``: checkpoint it with
    :meth:`state_dict` / :meth:`load_state_dict` (aliases :meth:`get_state`,
    :meth:`set_state`) and a resumed run draws the same noise.
    """

    def __init__(self, seed: int = 0, num_trials: int = 1, trial_offset: int = 0) -> None:
        if num_trials < 1:
            raise ValueError(f"NoiseStream: num_trials must be >= 1, got {num_trials}")
        self.seed = int(seed)
        self.num_trials = int(num_trials)
        self.trial_offset = int(trial_offset)
        self.draws = 0

    def draw(self, shape: Sequence[int], dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """One draw: ``(num_trials, *shape)`` standard-normal numbers; advances the stream."""
        out = torch.empty((self.num_trials, *shape), dtype=dtype)
        generator = torch.Generator()
        for i in range(self.num_trials):
            generator.manual_seed(_mix(self.seed, self.trial_offset + i, self.draws))
            out[i] = torch.randn(tuple(shape), generator=generator, dtype=dtype)
        self.draws += 1
        return out.to(device) if device is not None else out

    def state_dict(self) -> dict:
        return {
            "seed": self.seed,
            "num_trials": self.num_trials,
            "trial_offset": self.trial_offset,
            "draws": self.draws,
        }

    def load_state_dict(self, state: dict) -> None:
        if int(state["seed"]) != self.seed or int(state["num_trials"]) != self.num_trials:
            raise ValueError(
                f"NoiseStream: checkpoint is for seed {state['seed']} and {state['num_trials']} trials, "
                f"this stream has seed {self.seed} and {self.num_trials} trials"
            )
        self.trial_offset = int(state.get("trial_offset", 0))
        self.draws = int(state["draws"])

    get_state = state_dict
    set_state = load_state_dict

    def __repr__(self) -> str:
        return f"NoiseStream(seed={self.seed}, num_trials={self.num_trials}, draws={self.draws})"


__all__ = ["Sensor", "StateSensor", "DubinsSensor", "QuadrotorSensor", "NoiseStream", "wrap_angle"]
