"""The quadrotor of the paper's appendix B: rigid body on SE(3), NED frame (z down)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..lie import cross, exp_so3, hat, right_jacobian_so3
from .base import System


def rigid_body_inertia(mass: float, inertia: Sequence[float]) -> Tensor:
    """The diagonal of J as a tensor, after checking that it and the mass are physical."""
    diagonal = torch.as_tensor(inertia, dtype=torch.get_default_dtype()).flatten()
    if diagonal.numel() != 3:
        raise ValueError(f"inertia must be the 3 diagonal entries of J, got {diagonal.tolist()}")
    if mass <= 0 or (diagonal <= 0).any():
        raise ValueError(f"mass and inertia must be positive, got mass={mass}, inertia={diagonal.tolist()}")
    return diagonal


#: Slices of the 18-number state ``(p, v, Ω, R)``; ``R`` is stored row-major.
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
ANGULAR_VELOCITY = slice(6, 9)
ROTATION = slice(9, 18)


def split_state(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(p, v, Ω, R)`` of a state ``(..., 18)``: three ``(..., 3)`` vectors and ``R (..., 3, 3)``."""
    return x[..., POSITION], x[..., VELOCITY], x[..., ANGULAR_VELOCITY], x[..., ROTATION].unflatten(-1, (3, 3))


def join_state(p: Tensor, v: Tensor, omega: Tensor, R: Tensor) -> Tensor:
    """The inverse of :func:`split_state`."""
    return torch.cat([p, v, omega, R.flatten(-2)], dim=-1)


class Quadrotor(System):
    """``ṗ = v``, ``v̇ = g e3 − (f/m) R e3``, ``Ṙ = R Ω^``, ``Ω̇ = J⁻¹(M − Ω × JΩ)``.

    State ``(p, v, Ω, R)`` (18 numbers, ``R`` row-major), control ``u = (f, M)``
    (thrust and body moment, 4 numbers). ``J`` is diagonal.

    :meth:`step` is the discrete model of the sensitivities: forward Euler on
    ``p, v, Ω`` and ``R_{k+1} = R_k exp(dt Ω_k^)``, which keeps ``R`` on SO(3).

    :meth:`rhs` is the continuous model the plant integrates (``Ṙ = R Ω^`` as
    is), so an explicit integrator lets ``R`` drift off SO(3) by its local
    error per step; ``substeps`` or :class:`SO3ProjectedPlant` bound the drift
    (measured drifts: docs/lab-notes/quadrotor-setting.md). No stabilising term is
    added to ``Ṙ``: the RK4 stage points leave SO(3) by ``O(dt²)``, where a
    Baumgarte term ``−(k/2) R (RᵀR − I)`` is not zero.
    """

    state_dim = 18
    control_dim = 4
    state_names = ("x", "y", "z", "vx", "vy", "vz", "Omega_x", "Omega_y", "Omega_z") + tuple(
        f"R{i}{j}" for i in range(1, 4) for j in range(1, 4)
    )
    state_units = ("m",) * 3 + ("m/s",) * 3 + ("rad/s",) * 3 + ("",) * 9

    def __init__(
        self,
        mass: float = 4.34,
        inertia: Sequence[float] = (0.0820, 0.0845, 0.1377),
        gravity: float = 9.81,
    ) -> None:
        super().__init__()
        self.mass, self.gravity = float(mass), float(gravity)
        self.register_buffer("inertia", rigid_body_inertia(mass, inertia))

    def _accelerations(self, x: Tensor, u: Tensor) -> tuple[Tensor, ...]:
        p, v, omega, R = split_state(x)
        f, moment = u[..., 0], u[..., 1:4]
        J = self.inertia.to(x)
        gravity = torch.tensor([0.0, 0.0, self.gravity], dtype=x.dtype, device=x.device)
        dv = gravity - (f / self.mass)[..., None] * R[..., :, 2]
        domega = (moment - cross(omega, J * omega)) / J
        return p, v, omega, R, dv, domega

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        p, v, omega, R, dv, domega = self._accelerations(x, u)
        return join_state(v, dv, domega, R @ hat(omega))

    def step(self, x: Tensor, u: Tensor, dt) -> Tensor:
        p, v, omega, R, dv, domega = self._accelerations(x, u)
        dt = torch.as_tensor(dt, dtype=x.dtype, device=x.device)
        dt_v = dt[..., None] if dt.ndim else dt
        R_next = R @ exp_so3(dt_v * omega)
        return join_state(p + dt_v * v, v + dt_v * dv, omega + dt_v * domega, R_next)

    def step_jacobians(self, x: Tensor, u: Tensor, dt) -> tuple[Tensor, Tensor]:
        """:meth:`step`'s Jacobians by hand, for one sample or a batch ``(..., 18)``.

        Faster than ``jacfwd`` per sample (``python -m benchmarks.step_jacobians``).

        With ``E = exp(dt Ω^)`` and ``R' = R E``: ``∂p'/∂v = dt I``;
        ``∂v'/∂R_{i2} = −dt f/m``, ``∂v'/∂f = −(dt/m) R e3``;
        ``∂Ω'/∂Ω = I − dt J⁻¹(Ω^ J − (JΩ)^)``, ``∂Ω'/∂M = dt J⁻¹``;
        ``∂R'_{ij}/∂R_{ab} = δ_ia E_bj`` and ``∂R'/∂Ω_l = dt R' (J_r(dt Ω) e_l)^``
        (:func:`~difftune_torch.lie.right_jacobian_so3`); the rest is ``I`` or 0.
        """
        p, v, omega, R = split_state(x)
        f = u[..., 0]
        J = self.inertia.to(x)
        dt = torch.as_tensor(dt, dtype=x.dtype, device=x.device)
        dt_v = dt[..., None] if dt.ndim else dt  # against (..., 3)
        dt_m = dt_v[..., None] if dt.ndim else dt  # against (..., 3, 3)
        lead = x.shape[:-1]
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(*lead, 3, 3)
        zero = x.new_zeros(*lead, 3, 3)
        E = exp_so3(dt_v * omega)
        R_next = R @ E
        # v' reads the third column of R: entries 3a + 2 of the flattened R
        pull = -(dt_v * f[..., None] / self.mass).expand(*lead, 3)
        no_pull = x.new_zeros(*lead, 3)
        dv_dR = torch.stack([c for a in range(3) for c in (no_pull, no_pull, pull * eye[..., :, a])], dim=-1)
        dw_dw = eye - dt_m * (hat(omega) * J - hat(J * omega)) / J[..., :, None]
        E_t = E.transpose(-1, -2)
        dR_dR = torch.cat([torch.cat([E_t if a == i else zero for a in range(3)], dim=-1) for i in range(3)], dim=-2)
        Jr = right_jacobian_so3(dt_v * omega)
        dR_dw = dt_m * torch.stack([(R_next @ hat(Jr[..., :, l])).flatten(-2) for l in range(3)], dim=-1)
        none_R = x.new_zeros(*lead, 3, 9)
        none_9 = x.new_zeros(*lead, 9, 3)
        df_dx = torch.cat(
            [
                torch.cat([eye, dt_m * eye, zero, none_R], dim=-1),
                torch.cat([zero, eye, zero, dv_dR], dim=-1),
                torch.cat([zero, zero, dw_dw, none_R], dim=-1),
                torch.cat([none_9, none_9, dR_dw, dR_dR], dim=-1),
            ],
            dim=-2,
        )
        thrust = x.new_zeros(*lead, 3, 1)
        df_du = torch.cat(
            [
                torch.cat([thrust, zero], dim=-1),
                torch.cat([(-(dt_v / self.mass) * R[..., :, 2])[..., None], zero], dim=-1),
                torch.cat([thrust, dt_m * torch.diag_embed(1.0 / J).expand(*lead, 3, 3)], dim=-1),
                x.new_zeros(*lead, 9, 4),
            ],
            dim=-2,
        )
        return df_dx, df_du

    def rhs_jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`rhs`'s Jacobians by hand, for one sample or a batch ``(..., 18)``.

        ``∂ṗ/∂v = I``; ``∂v̇/∂R_{i2} = −f/m``, ``∂v̇/∂f = −R e3/m``;
        ``∂Ω̇/∂Ω = −J⁻¹(Ω^ J − (JΩ)^)``, ``∂Ω̇/∂M = J⁻¹``; ``∂Ṙ_{ij}/∂R_{ab} = δ_ia (Ω^)_bj`` and
        ``∂Ṙ/∂Ω_l = R e_l^``; the rest 0.
        """
        p, v, omega, R = split_state(x)
        f = u[..., 0]
        J = self.inertia.to(x)
        lead = x.shape[:-1]
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(*lead, 3, 3)
        zero = x.new_zeros(*lead, 3, 3)
        pull = -(f[..., None] / self.mass).expand(*lead, 3)
        no_pull = x.new_zeros(*lead, 3)
        dv_dR = torch.stack([c for a in range(3) for c in (no_pull, no_pull, pull * eye[..., :, a])], dim=-1)
        dw_dw = -(hat(omega) * J - hat(J * omega)) / J[..., :, None]
        W_t = hat(omega).transpose(-1, -2)
        dR_dR = torch.cat([torch.cat([W_t if a == i else zero for a in range(3)], dim=-1) for i in range(3)], dim=-2)
        dR_dw = torch.stack([(R @ hat(eye[..., :, l])).flatten(-2) for l in range(3)], dim=-1)
        none_R = x.new_zeros(*lead, 3, 9)
        none_9 = x.new_zeros(*lead, 9, 3)
        df_dx = torch.cat(
            [
                torch.cat([zero, eye, zero, none_R], dim=-1),
                torch.cat([zero, zero, zero, dv_dR], dim=-1),
                torch.cat([zero, zero, dw_dw, none_R], dim=-1),
                torch.cat([none_9, none_9, dR_dw, dR_dR], dim=-1),
            ],
            dim=-2,
        )
        thrust = x.new_zeros(*lead, 3, 1)
        df_du = torch.cat(
            [
                torch.cat([thrust, zero], dim=-1),
                torch.cat([(-R[..., :, 2] / self.mass)[..., None], zero], dim=-1),
                torch.cat([thrust, torch.diag_embed(1.0 / J).expand(*lead, 3, 3)], dim=-1),
                x.new_zeros(*lead, 9, 4),
            ],
            dim=-2,
        )
        return df_dx, df_du

    @staticmethod
    def hover_state(
        position: Sequence[float] = (0.0, 0.0, 0.0),
        angular_velocity: Sequence[float] = (0.0, 0.0, 0.001),
        dtype: torch.dtype | None = None,
    ) -> Tensor:
        """``p`` given, ``v = 0``, ``Ω`` given, ``R = I``: by default the paper's initial state."""
        dtype = dtype or torch.get_default_dtype()
        return torch.cat(
            [
                torch.as_tensor(position, dtype=dtype),
                torch.zeros(3, dtype=dtype),
                torch.as_tensor(angular_velocity, dtype=dtype),
                torch.eye(3, dtype=dtype).flatten(),
            ]
        )


def orthonormalize_rotation(x: Tensor, iterations: int = 1) -> Tensor:
    """``x (..., 18)`` with ``R`` pulled back onto SO(3) by Newton–Schulz steps ``R ← R (3I − RᵀR)/2``.

    Each step squares the orthogonality error (it converges to the polar factor
    of ``R``), so one step takes a drift of 1e-7 to round-off.
    """
    p, v, omega, R = split_state(x)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    for _ in range(iterations):
        R = 0.5 * R @ (3.0 * eye - R.transpose(-1, -2) @ R)
    return join_state(p, v, omega, R)


class SO3ProjectedPlant:
    """Wraps a quadrotor plant (an ``ODEPlant`` say) and re-orthonormalises ``R`` after every sample.

    The drift ``‖RᵀR − I‖`` of an explicit integrator grows with the attitude
    loop's speed, so at large tuned gains it can exceed what the tracking error
    tolerates; one Newton–Schulz step per sample, two 3×3 products, keeps it at
    round-off. A :class:`~difftune_torch.rollout.Plant`.
    """

    def __init__(self, plant, iterations: int = 1) -> None:
        from ..rollout import Plant  # late import: rollout imports the controllers, which import this module

        if not issubclass(SO3ProjectedPlant, Plant):
            Plant.register(SO3ProjectedPlant)
        self._plant_base = Plant
        self.plant = plant
        self.iterations = int(iterations)

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        return orthonormalize_rotation(self.plant.advance(x, u, t0, t1), self.iterations)

    def step_function(self):
        """The wrapped plant's step, projected; ``None`` when the wrapped plant has none."""
        inner = self.plant.step_function()
        if inner is None:
            return None
        return lambda x, u, dt: orthonormalize_rotation(inner(x, u, dt), self.iterations)

    def run_closed_loop(self, controller, reference, x: Tensor, times: Tensor):
        """The default per-sample loop of :class:`~difftune_torch.rollout.Plant`, through :meth:`advance`."""
        return self._plant_base.run_closed_loop(self, controller, reference, x, times)
