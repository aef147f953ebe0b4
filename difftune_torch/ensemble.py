"""Tuning one gain set over an ensemble of plants, and judging it on held-out ones.

``experiment.ensemble`` draws ``members`` plants: member 0 is the nominal plant, the others
have the system's mass and inertia scaled, named parameters set, and actuation delays drawn
from the configured ranges (seeded). The members ride on the trial batch with shared gains:
one plant and one model per member, the members' parameters held per trial
(:mod:`~difftune_torch.systems.parameters`) and their pending controls in the state
(:mod:`~difftune_torch.systems.delayed`), so that each member's sensitivities come from that
member's own model. The loss is the mean of the members' losses (or of the ``worst`` k):
:class:`MemberLoss`. :func:`heldout_summary` measures gains on fresh members.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .controllers.base import Controller
from .controllers.state_slice import StateSliceController
from .delayed_plant import DelayedPlant, padded_reference
from .loss import TrackingLoss
from .margins import shared_copy, tracking_rmse
from .rollout import Plant, _CompiledLoop, rollout
from .run_options import RunOptions
from .systems.base import System
from .systems.delayed import DelayedSystem, delayed_initial_state
from .systems.parameters import ParameterStates, check_member_parameters, parameter_value, with_parameters
from .trajectories.base import ReferenceSamples

__all__ = ["Member", "MemberLoss", "NominalLoop", "draw_members", "heldout_summary", "member_problem"]


@dataclass(frozen=True)
class Member:
    """One plant of an ensemble: parameter scales (relative to each system's own value), absolute
    parameter values, and its actuation delay in samples."""

    scales: dict[str, float] = field(default_factory=dict)
    values: dict[str, float] = field(default_factory=dict)
    delay: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"scales": dict(self.scales), "values": dict(self.values), "delay": self.delay}


def _uniform(generator: torch.Generator, low: float, high: float) -> float:
    return float(low + (high - low) * torch.rand((), generator=generator, dtype=torch.float64))


def draw_members(
    ensemble: Any, count: int, seed: int, nominal_delay: int = 0, nominal_first: bool = True
) -> list[Member]:
    """``count`` members from the ranges of ``ensemble`` (an ``EnsembleConfig``), seeded by ``seed``;
    with ``nominal_first`` member 0 is the nominal plant (scales 1, nominal values, ``nominal_delay``)."""
    generator = torch.Generator().manual_seed(int(seed))
    scaled = {name: getattr(ensemble, key) for key, name in (("mass_scale", "mass"), ("inertia_scale", "inertia"))}
    scaled = {name: value for name, value in scaled.items() if value is not None}
    named = dict(ensemble.parameters or {})
    members = []
    for index in range(count):
        if nominal_first and index == 0:
            members.append(Member({}, {}, nominal_delay))
            continue
        scales = {name: _uniform(generator, float(r[0]), float(r[1])) for name, r in scaled.items()}
        values = {name: _uniform(generator, float(r[0]), float(r[1])) for name, r in named.items()}
        delays = ensemble.delay_samples
        if delays is None:
            delay = nominal_delay
        else:
            low, high = int(delays[0]), int(delays[1])
            delay = int(torch.randint(low, high + 1, (), generator=generator))
        members.append(Member(scales, values, delay))
    return members


def parameter_names(members: list[Member]) -> list[str]:
    """The parameters any member changes, in a fixed order."""
    names: list[str] = []
    for member in members:
        for name in (*member.scales, *member.values):
            if name not in names:
                names.append(name)
    return names


def member_values(system: System, members: list[Member], names: list[str]) -> dict[str, Tensor]:
    """``{name: (B, *shape)}``: each member's value of every parameter in ``names`` on ``system``."""
    out = {}
    for name in names:
        nominal = parameter_value(system, name)
        rows = []
        for member in members:
            if name in member.values:
                if nominal.ndim:
                    raise ValueError(
                        f"config error at 'experiment.ensemble.parameters.{name}': {type(system).__name__}.{name} "
                        f"has shape {tuple(nominal.shape)}; a range of values fits scalar parameters only"
                    )
                rows.append(torch.as_tensor(member.values[name], dtype=nominal.dtype))
            else:
                rows.append(nominal * member.scales.get(name, 1.0))
        out[name] = torch.stack(rows)
    return out


class MemberLoss(TrackingLoss):
    """The tracking loss of an ensemble: trial ``b`` (member ``b``) weighted by ``c_b``, ``L = Σ_b c_b L_b``.

    ``c_b = 1/M`` (the mean over the ``M`` members), or with ``worst = k`` ``1/k`` on the ``k``
    members of largest loss at the evaluated gains and 0 elsewhere (the mean of the worst k: a
    function of the gains whose gradient, where the k are unique, is the mean of their
    gradients). The weights enter as per-sample weights (:meth:`sample_weights`, as a robust
    loss's do), so ``L``, ``g`` and ``G`` are those of the weighted sum; the RMSE stays each
    member's own.
    """

    def __init__(self, *args: Any, members: int = 1, worst: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if members < 1 or (worst is not None and not 1 <= worst <= members):
            raise ValueError(f"MemberLoss: need members >= 1 and worst in [1, members], got {members}, {worst}")
        self.members = int(members)
        self.worst = worst

    def member_weights(self, per_member: Tensor) -> Tensor:
        """``(B,)``: ``c_b`` for the members' own losses ``per_member (B,)``."""
        if per_member.shape[0] != self.members:
            raise ValueError(f"MemberLoss: {per_member.shape[0]} trials, the ensemble has {self.members} members")
        if self.worst is None:
            return torch.full_like(per_member, 1.0 / self.members)
        ranked = torch.nan_to_num(per_member, nan=math.inf)
        chosen = torch.topk(ranked, self.worst).indices
        weights = torch.zeros_like(per_member)
        weights[chosen] = 1.0 / self.worst
        return weights

    def sample_weights(self, errors: Tensor) -> Tensor | None:
        own = super().sample_weights(errors)
        weights = self.member_weights(super().error_loss(errors))[:, None].expand(errors.shape[:-1])
        return weights if own is None else weights * own

    def error_loss(self, errors: Tensor) -> Tensor:
        per_member = super().error_loss(errors)
        return self.member_weights(per_member) * per_member


class _ParameterPlant(Plant):
    """``plant`` (over the physical state, parameters per trial as attributes) on ``(x, p)``: ``p`` carried."""

    def __init__(self, plant: Plant, parameter_dim: int, compile: bool = False) -> None:
        self.plant = plant
        self.parameter_dim = parameter_dim
        self._inner_step = plant.step_function()
        self._compiled = _CompiledLoop(self._step) if compile and self._inner_step is not None else None

    def advance(self, x, u, t0, t1):
        y, p = x[..., : -self.parameter_dim], x[..., -self.parameter_dim :]
        return torch.cat([self.plant.advance(y, u, t0, t1), p], dim=-1)

    def _step(self, x, u, dt):
        y, p = x[..., : -self.parameter_dim], x[..., -self.parameter_dim :]
        return torch.cat([self._inner_step(y, u, dt), p], dim=-1)

    def step_function(self):
        return None if self._inner_step is None else self._step

    def run_closed_loop(self, controller, reference, x, times):
        if self._compiled is not None:
            return self._compiled.run(controller, reference, x, times)
        return super().run_closed_loop(controller, reference, x, times)


@dataclass
class NominalLoop:
    """The nominal plant's loop (physical state): what margins and the nominal RMSE are measured on."""

    plant: Plant
    model: System | None
    controller: Controller
    reference: ReferenceSamples
    x0: Tensor
    times: Tensor
    loss: TrackingLoss
    delay: int = 0


@dataclass
class MemberProblem:
    """The parts of an ensemble's (or a delayed plant's) tuning problem, on the members' augmented state."""

    model: System | None
    plant: Plant
    controller: Controller
    reference: ReferenceSamples
    x0: Tensor
    loss: TrackingLoss | None
    options: RunOptions
    members: list[Member]


def _padded(weights, extra: int) -> list[float] | None:
    return None if weights is None else [float(w) for w in weights] + [0.0] * extra


def member_problem(
    members: list[Member],
    plant_system: System,
    make_plant,
    controller: Controller,
    reference: ReferenceSamples,
    x0: Tensor,
    dt: float,
    model: System | None = None,
    loss: TrackingLoss | None = None,
    worst: int | None = None,
    compile: bool = False,
) -> MemberProblem:
    """The problem of ``members`` on one batch: ``make_plant(system) -> Plant`` builds the physical plant
    around ``plant_system`` (with the members' parameters as ``(B, ...)`` attributes), ``model`` (the
    sensitivities', optional) gets the parameters as states, both get the delays' pending controls.
    ``x0 (n,)`` is the physical initial state; the result's tensors are the augmented ones."""
    names = parameter_names(members)
    count = len(members)
    n = x0.shape[-1]
    x = x0.expand(count, n)
    ref0 = {key: value[:1].expand(count, *value.shape[1:]) for key, value in reference.items()}
    with torch.no_grad():
        u = controller(x, ref0)
    m = u.shape[-1]
    max_delay = max(member.delay for member in members)
    delays = torch.tensor([member.delay for member in members], dtype=x0.dtype)
    system = plant_system
    if names:
        values = member_values(plant_system, members, names)
        check_member_parameters(plant_system, values, x, u, dt)
        system = with_parameters(plant_system, {k: v.to(x0) for k, v in values.items()})
    plant = make_plant(system, compile and not (names or max_delay))
    z0 = x
    holder = plant_system if model is None else model  # whose values the parameter states hold
    augmented_model = model
    if names:
        held = member_values(holder, members, names)
        if model is not None and model is not plant_system:
            check_member_parameters(model, held, x, u, dt)
        parameters = ParameterStates(holder, names)
        z0 = parameters.initial_state(x, {k: v.to(x0) for k, v in held.items()})
        plant = _ParameterPlant(plant, parameters.parameter_dim, compile=compile and not max_delay)
        if model is not None:
            augmented_model = ParameterStates(model, names)
    if max_delay > 0:
        plant = DelayedPlant(plant, max_delay, compile=compile)
        z0 = delayed_initial_state(z0, delays.to(x0), max_delay, m)
        if model is not None:
            augmented_model = DelayedSystem(augmented_model, max_delay)
    extra = z0.shape[-1] - n
    member_loss = None
    if loss is not None:
        kwargs = dict(
            state_weights=_padded(loss.state_weights, extra),
            control_weight=loss.control_weight,
            gram_state_weights=_padded(loss.gram_state_weights, extra),
            gram_control_weight=loss.gram_control_weight,
            robust=loss.robust,
            robust_scale=loss.robust_scale,
        )
        member_loss = MemberLoss(**kwargs, members=count, worst=worst) if count > 1 else TrackingLoss(**kwargs)
    return MemberProblem(
        model=augmented_model,
        plant=plant,
        controller=StateSliceController(controller, n),
        reference=padded_reference(reference, z0.shape[-1]),
        x0=z0,
        loss=member_loss,
        options=RunOptions(trials=count, per_trial=False, compile=compile),
        members=members,
    )


def heldout_summary(
    members: list[Member],
    plant_system: System,
    make_plant,
    controller: Controller,
    reference: ReferenceSamples,
    x0: Tensor,
    times: Tensor,
    loss: TrackingLoss,
    gains: Tensor,
) -> dict[str, Any]:
    """``mean_rmse``, ``worst_rmse`` (``None`` when a member diverged) and ``diverged`` of ``gains (p,)``
    on ``members`` (the physical tracking RMSE of each; the loop simulated eagerly)."""
    dt = float(times[1] - times[0])
    problem = member_problem(members, plant_system, make_plant, shared_copy(controller, gains), reference, x0, dt)
    trajectory = rollout(problem.plant, problem.controller, problem.reference, problem.x0, times, problem.options)
    trajectory.states = trajectory.states[..., : x0.shape[-1]]
    trajectory.reference = {
        key: value[..., : x0.shape[-1]] if key == "state" else value for key, value in trajectory.reference.items()
    }
    rmse = tracking_rmse(loss, trajectory).double()
    diverged = int((~torch.isfinite(rmse)).sum())
    finite = rmse[torch.isfinite(rmse)]
    worst = float(rmse.max())
    return {
        "members": len(members),
        "mean_rmse": float(finite.mean()) if diverged == 0 else None,
        "mean_rmse_finite": float(finite.mean()) if finite.numel() else None,
        "worst_rmse": worst if math.isfinite(worst) else None,
        "diverged": diverged,
        "rmse": [float(r) if math.isfinite(float(r)) else None for r in rmse],
    }
