"""Closed-loop rollout with the control held between samples."""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor
from torchdiffeq import odeint

from .controllers.base import Controller
from .systems.base import System
from .trajectories.base import ReferenceSamples

#: A state whose magnitude exceeds this is treated as a blown-up simulation.
DIVERGENCE_THRESHOLD = 1e8


class Plant(abc.ABC):
    """What produces the next state: a simulator, a different model, or a real system.

    ``advance(x, u, t0, t1)`` returns the state at ``t1`` from state ``x`` at
    ``t0`` with control ``u`` held constant in between; ``x`` is ``(B, n)``.
    """

    @abc.abstractmethod
    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        """State at ``t1``."""


class DiscretePlant(Plant):
    """Steps the system's discrete model ``x_{k+1} = f(x_k, u_k)``."""

    def __init__(self, system: System) -> None:
        self.system = system

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        return self.system.step(x, u, t1 - t0)


class ODEPlant(Plant):
    """Integrates the continuous model ``ẋ = rhs(x, u)`` with torchdiffeq, ``u`` held (zero-order hold).

    ``method`` and ``options`` go to :func:`torchdiffeq.odeint`; fixed-grid
    methods (``rk4``, ``euler``, ...) take ``substeps`` equal steps per sample
    interval, adaptive ones use ``rtol``/``atol``.
    """

    _FIXED_GRID = {"euler", "midpoint", "rk4", "explicit_adams", "implicit_adams", "heun3", "heun2", "rk3"}

    def __init__(
        self,
        system: System,
        method: str = "rk4",
        substeps: int = 1,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        options: Mapping | None = None,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"ODEPlant: substeps must be >= 1, got {substeps}")
        self.system = system
        self.method = method
        self.substeps = int(substeps)
        self.rtol = rtol
        self.atol = atol
        self.options = dict(options or {})

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        options = dict(self.options)
        if self.method in self._FIXED_GRID and "step_size" not in options:
            options["step_size"] = (t1 - t0) / self.substeps
        span = torch.stack([t0, t1])
        solution = odeint(
            lambda t, state: self.system.rhs(state, u),
            x,
            span,
            method=self.method,
            rtol=self.rtol,
            atol=self.atol,
            options=options or None,
        )
        return solution[-1]


@dataclass
class ClosedLoopTrajectory:
    """One closed-loop run of ``B`` trials over ``N`` samples.

    ``states`` are the states the controller saw (simulated, estimated or
    logged) and the ones the sensitivities run on; ``true_states`` is set when
    those differ from the truth (an estimator in the loop).
    """

    times: Tensor  # (N,)
    states: Tensor  # (B, N, n)
    controls: Tensor  # (B, N-1, m)
    reference: ReferenceSamples  # each (B, N, ...)
    true_states: Tensor | None = None

    @property
    def diverged(self) -> Tensor:
        """``(B,)``: trials whose states are non-finite or beyond :data:`DIVERGENCE_THRESHOLD`."""
        return diverged_trials(self.states)

    @property
    def num_trials(self) -> int:
        return self.states.shape[0]


def diverged_trials(states: Tensor) -> Tensor:
    """``(B,)`` mask of trials in ``states (B, N, n)`` that blew up."""
    finite = torch.isfinite(states).all(dim=-1).all(dim=-1)
    bounded = states.abs().nan_to_num(nan=0.0, posinf=0.0).amax(dim=(-1, -2)) < DIVERGENCE_THRESHOLD
    return ~(finite & bounded)


def batch_size_of(x0: Tensor, reference: ReferenceSamples, controller: Controller, state_dim: int) -> int:
    """The common trial count implied by ``x0``, the reference and the controller's gains."""
    candidates = {1}
    if x0.ndim == 2:
        candidates.add(x0.shape[0])
    ref_state = reference["state"]
    if ref_state.ndim == 3:
        candidates.add(ref_state.shape[0])
    if controller.num_trials is not None:
        candidates.add(controller.num_trials)
    if len(candidates - {1}) > 1:
        raise ValueError(
            f"inconsistent trial counts: x0 {tuple(x0.shape)}, reference {tuple(ref_state.shape)}, "
            f"controller gains for {controller.num_trials} trials"
        )
    if x0.shape[-1] != state_dim:
        raise ValueError(f"x0 has {x0.shape[-1]} entries, the system has {state_dim} states")
    return max(candidates)


def expand_reference(reference: ReferenceSamples, batch: int) -> ReferenceSamples:
    """View every reference entry as ``(B, N, ...)``.

    A reference is batched when its ``"state"`` entry is ``(B, N, n)``; then every
    entry is ``(B, N, ...)``. Otherwise every entry is ``(N, ...)``, shared by
    all trials.
    """
    if reference["state"].ndim == 3:
        for key, value in reference.items():
            if value.shape[0] != batch:
                raise ValueError(
                    f"reference entry {key!r} has shape {tuple(value.shape)}; a batched reference "
                    f"needs a leading dimension of {batch} trials"
                )
        return dict(reference)
    return {key: value.unsqueeze(0).expand(batch, *value.shape) for key, value in reference.items()}


def rollout(
    plant: Plant,
    controller: Controller,
    reference: ReferenceSamples,
    x0: Tensor,
    times: Tensor,
) -> ClosedLoopTrajectory:
    """Run the closed loop ``u_k = h(x_k, ref_k, θ)``, ``x_{k+1} = plant(x_k, u_k)``.

    ``x0`` is ``(n,)`` or ``(B, n)``; the reference is ``(N, ...)`` per entry or
    ``(B, N, ...)``; the controller's gains are shared or per trial. Runs without
    autograd. Divergence is reported through :attr:`ClosedLoopTrajectory.diverged`,
    not raised, so that one unstable trial doesn't stop a batch.
    """
    num_samples = times.shape[0]
    if reference["state"].shape[-2] != num_samples:
        raise ValueError(
            f"the reference has {reference['state'].shape[-2]} samples, the time grid has {num_samples}"
        )
    state_dim = x0.shape[-1]
    batch = batch_size_of(x0, reference, controller, state_dim)
    reference = expand_reference(reference, batch)
    per_step = [dict(zip(reference.keys(), values)) for values in zip(*(v.unbind(1) for v in reference.values()))]
    x = x0.expand(batch, state_dim).clone() if x0.ndim == 1 or x0.shape[0] != batch else x0.clone()
    states = [x]
    controls = []
    with torch.no_grad():
        for k in range(num_samples - 1):
            u = controller(x, per_step[k])
            x = plant.advance(x, u, times[k], times[k + 1])
            controls.append(u)
            states.append(x)
    return ClosedLoopTrajectory(
        times=times, states=torch.stack(states, dim=1), controls=torch.stack(controls, dim=1), reference=reference
    )
