"""Actuation delay as a plant option: :class:`DelayedPlant` and :func:`delayed_rollout`.

The control computed at sample ``k`` reaches the plant ``d`` whole samples later; before the
first delayed control arrives the first control is held. :class:`DelayedPlant` is a
:class:`~difftune_torch.rollout.Plant` on the state ``z = (y, d, s, q)`` of
:class:`~difftune_torch.systems.delayed.DelayedSystem` (the plant's state, the delay, the
started flag, the pending controls): the same recursion around the wrapped plant, so that a
delayed plant and a delayed model step alike. :func:`delayed_rollout` runs a loop under given
delays and returns the plant's own states.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .controllers.base import Controller
from .controllers.state_slice import StateSliceController
from .rollout import ClosedLoopTrajectory, Plant, _CompiledLoop, expand_reference, rollout
from .run_options import RunOptions
from .systems.delayed import check_delay, delayed_initial_state, delayed_step
from .trajectories.base import ReferenceSamples


class DelayedPlant(Plant):
    """``plant`` with its control applied ``d ≤ max_delay`` samples late, ``d`` per trial in the state.

    Acts on ``z = (y, d, s, q_1 … q_D)`` (``D = max_delay``; :func:`delayed_initial_state` builds
    ``z_0``); ``y`` is what ``plant`` advances. With the wrapped plant's :meth:`step_function`
    the loop runs on it (``compile=True``: as one compiled program), else sample by sample
    through its ``advance``.
    """

    def __init__(self, plant: Plant, max_delay: int, compile: bool = False) -> None:
        if not isinstance(plant, Plant):
            raise TypeError(f"DelayedPlant: plant must be a Plant, got {type(plant).__name__}")
        self.max_delay = check_delay(max_delay, "DelayedPlant: max_delay")
        if self.max_delay == 0:
            raise ValueError("DelayedPlant: max_delay must be >= 1 (without a delay use the plant itself)")
        self.plant = plant
        self.compile = bool(compile)
        self._inner_step = plant.step_function()
        self._compiled = _CompiledLoop(self._step) if self.compile and self._inner_step is not None else None

    def _inner_dim(self, z: Tensor, u: Tensor) -> int:
        return z.shape[-1] - 2 - self.max_delay * u.shape[-1]

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        return delayed_step(x, u, self._inner_dim(x, u), self.max_delay, lambda y, a: self.plant.advance(y, a, t0, t1))

    def _step(self, x: Tensor, u: Tensor, dt: Tensor) -> Tensor:
        inner = self._inner_step
        return delayed_step(x, u, self._inner_dim(x, u), self.max_delay, lambda y, a: inner(y, a, dt))

    def step_function(self):
        return None if self._inner_step is None else self._step

    def run_closed_loop(self, controller, reference, x, times):
        if self._compiled is not None:
            return self._compiled.run(controller, reference, x, times)
        if self._inner_step is None:
            return super().run_closed_loop(controller, reference, x, times)
        from .rollout import per_sample_reference

        per_step = per_sample_reference(reference)
        dts = times.diff()
        states, controls = [x], []
        for k in range(dts.shape[0]):
            u = controller(x, per_step[k])
            x = self._step(x, u, dts[k])
            controls.append(u)
            states.append(x)
        return torch.stack(states, dim=1), torch.stack(controls, dim=1)


def padded_reference(reference: ReferenceSamples, state_dim: int) -> ReferenceSamples:
    """``reference`` with its ``"state"`` padded by zeros to ``state_dim`` entries (an augmented model's)."""
    desired = reference["state"]
    pad = state_dim - desired.shape[-1]
    if pad < 0:
        raise ValueError(f"the reference state has {desired.shape[-1]} entries, more than {state_dim}")
    if pad == 0:
        return dict(reference)
    return {**reference, "state": torch.cat([desired, desired.new_zeros(*desired.shape[:-1], pad)], dim=-1)}


def delayed_rollout(
    plant: Plant,
    controller: Controller,
    reference: ReferenceSamples,
    x0: Tensor,
    times: Tensor,
    delays: Sequence[int] | Tensor | int,
    options: RunOptions | None = None,
    max_delay: int | None = None,
) -> ClosedLoopTrajectory:
    """:func:`~difftune_torch.rollout.rollout` with the control of trial ``b`` applied ``delays[b]`` samples
    late (one delay for every trial, or ``(B,)``); the states are the plant's own ``(B, N, n)``, the
    controls those the controller computed.

    ``plant`` is the undelayed plant, wrapped here in a :class:`DelayedPlant` of ``max_delay``
    (default the longest delay; with all delays 0 and no ``max_delay`` this is the plain
    rollout), or a :class:`DelayedPlant` already (reused: its compiled loop, say)."""
    delays = torch.as_tensor(delays).reshape(-1)
    if delays.is_floating_point() or (delays < 0).any():
        raise ValueError(f"delayed_rollout: delays must be whole numbers of samples >= 0, got {delays.tolist()}")
    if isinstance(plant, DelayedPlant):
        delayed = plant
    else:
        longest = int(delays.max()) if max_delay is None else max_delay
        if longest == 0:
            return rollout(plant, controller, reference, x0, times, options=options)
        delayed = DelayedPlant(plant, longest)
    max_delay = delayed.max_delay
    if int(delays.max()) > max_delay:
        raise ValueError(f"delayed_rollout: delays {delays.tolist()} exceed the plant's max_delay {max_delay}")
    n = x0.shape[-1]
    m = _control_dim(controller, reference, x0)
    z0 = delayed_initial_state(x0, delays.to(x0.dtype), max_delay, m)
    trials = z0.shape[0]
    if options is None:
        options = RunOptions.infer(controller, z0, reference)
    sliced = StateSliceController(controller, n)
    trajectory = rollout(delayed, sliced, padded_reference(reference, z0.shape[-1]), z0, times, options=options)
    expanded = expand_reference(reference, trials)
    return ClosedLoopTrajectory(times, trajectory.states[..., :n], trajectory.controls, expanded)


def _control_dim(controller: Controller, reference: ReferenceSamples, x0: Tensor) -> int:
    """The number of controls: the controller's output at the first sample, as a batch of one."""
    batched = reference["state"].ndim == 3
    ref = {key: value[:1, 0] if batched else value[:1] for key, value in reference.items()}
    with torch.no_grad():
        return int(controller(x0.reshape(-1, x0.shape[-1])[:1], ref).shape[-1])
