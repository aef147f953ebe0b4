"""Closed-loop rollout with the control held between samples."""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor
from torchdiffeq import odeint

from . import _scan_loops
from .controllers.base import Controller
from .integrators import INCREMENTS, fixed_grid_step
from .run_options import RunOptions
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

    def run_closed_loop(
        self, controller: Controller, reference: ReferenceSamples, x: Tensor, times: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The states ``(B, N, n)`` (``x_0 .. x_{N-1}``) and controls ``(B, N-1, m)`` of the closed loop from ``x``.

        ``reference`` has every entry ``(B, N, ...)`` (:func:`expand_reference`).
        The default calls :meth:`advance` once per sample interval; plants
        override it with a faster loop that gives the same numbers.
        """
        per_step = per_sample_reference(reference)
        states, controls = [x], []
        for k in range(times.shape[0] - 1):
            u = controller(x, per_step[k])
            x = self.advance(x, u, times[k], times[k + 1])
            controls.append(u)
            states.append(x)
        return torch.stack(states, dim=1), torch.stack(controls, dim=1)

    def step_function(self) -> Callable[[Tensor, Tensor, Tensor], Tensor] | None:
        """A traceable ``(x, u, dt) -> x_next`` giving what :meth:`advance` gives over an
        interval ``dt``, for loops that :func:`torch.compile` the whole step (the EKF in the
        loop); ``None`` (the default) when the plant has none, e.g. a time-varying or
        adaptive-step simulator or a real system."""
        return None


class DiscretePlant(Plant):
    """Steps the system's discrete model ``x_{k+1} = f(x_k, u_k)``.

    ``compile=True`` runs the closed loop through a :func:`torch.compile`-d
    step (controller and model fused); see :class:`ODEPlant` for its cost.
    """

    def __init__(self, system: System, compile: bool = False) -> None:
        self.system = system
        self.compile = bool(compile)
        self._compiled = _CompiledLoop(self._step) if self.compile else None

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        return self.system.step(x, u, t1 - t0)

    def _step(self, x: Tensor, u: Tensor, dt: Tensor) -> Tensor:
        return self.system.step(x, u, dt)

    def step_function(self):
        return self._step

    def run_closed_loop(self, controller, reference, x, times):
        if self._compiled is not None:
            return self._compiled.run(controller, reference, x, times)
        return super().run_closed_loop(controller, reference, x, times)


class ODEPlant(Plant):
    """Integrates the continuous model ``ẋ = rhs(x, u)`` with torchdiffeq, ``u`` held (zero-order hold).

    ``method`` and ``options`` go to :func:`torchdiffeq.odeint`; fixed-grid
    methods (``rk4``, ``euler``, ...) take ``substeps`` equal steps per sample
    interval, adaptive ones use ``rtol``/``atol``.

    With a fixed-grid method the whole horizon is integrated by *one*
    ``odeint`` call on the grid of every sample's sub-steps, the held control
    being computed in the solver's ``callback_step`` hook at each sample time:
    the same states, bit for bit, as one call per interval, without
    torchdiffeq's per-call setup for every interval.

    ``compile=True`` (``euler`` and ``rk4`` only, no ``options``) instead runs
    the whole loop as one compiled program (see :class:`_CompiledLoop`): the
    controller and the solver's stages, the same formulas as torchdiffeq's
    (states within ~1e-14 of the eager path), with the time loop itself in
    C++ (``python -m benchmarks.compiled_paths`` measures the gain). It costs a
    one-time compilation per horizon, batch shape and dtype (a cold inductor
    cache adds the C++ build). Off by default.
    """

    #: Methods ``compile=True`` and :meth:`step_function` replicate (those :mod:`.integrators` implements).
    COMPILABLE_METHODS = tuple(INCREMENTS)

    _FIXED_GRID = {"euler", "midpoint", "rk4", "explicit_adams", "implicit_adams", "heun3", "heun2", "rk3"}

    def __init__(
        self,
        system: System,
        method: str = "rk4",
        substeps: int = 1,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        options: Mapping | None = None,
        compile: bool = False,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"ODEPlant: substeps must be >= 1, got {substeps}")
        self.system = system
        self.method = method
        self.substeps = int(substeps)
        self.rtol = rtol
        self.atol = atol
        self.options = dict(options or {})
        self.compile = bool(compile)
        self._compiled = None
        if self.compile:
            if method not in self.COMPILABLE_METHODS or self.options:
                raise ValueError(
                    f"ODEPlant(compile=True) supports methods {list(self.COMPILABLE_METHODS)} without options, "
                    f"got method={method!r}, options={self.options}"
                )
            self._compiled = _CompiledLoop(self._step)

    def _step(self, x: Tensor, u: Tensor, dt: Tensor) -> Tensor:
        """One sample interval of the fixed-grid method (the compiled path)."""
        return fixed_grid_step(self.system.rhs, x, u, dt, self.method, self.substeps)

    def step_function(self):
        """The fixed-grid ``euler``/``rk4`` step with torchdiffeq's formulas (no ``options``); else ``None``."""
        if self.method in self.COMPILABLE_METHODS and not self.options:
            return self._step
        return None

    def _one_call_grid(self, times: Tensor) -> tuple[Tensor, list[bool]]:
        """The solver grid of every interval as :meth:`advance` builds it, end to end,
        and for every solver step whether it starts a sample interval."""
        if self.substeps == 1:
            return times, [True] * (times.shape[0] - 1)
        pieces, starts = [times[:1]], []
        for k in range(times.shape[0] - 1):
            t0, t1 = times[k], times[k + 1]
            step = (t1 - t0) / self.substeps
            # torchdiffeq's grid for ``step_size`` (``_grid_constructor_from_step_size``)
            niters = torch.ceil((t1 - t0) / step + 1).item()
            grid = torch.arange(0, niters, dtype=times.dtype, device=times.device) * step + t0
            grid[-1] = t1
            pieces.append(grid[1:])
            starts += [True] + [False] * (grid.shape[0] - 2)
        return torch.cat(pieces), starts

    def run_closed_loop(self, controller, reference, x, times):
        if self._compiled is not None:
            return self._compiled.run(controller, reference, x, times)
        if self.method not in self._FIXED_GRID or "step_size" in self.options or "grid_constructor" in self.options:
            return super().run_closed_loop(controller, reference, x, times)
        grid, starts = self._one_call_grid(times)
        loop = _HeldControlLoop(self.system, controller, per_sample_reference(reference), starts)
        options = dict(self.options)
        options["grid_constructor"] = lambda func, y0, t: grid
        solution = odeint(loop, x, times, method=self.method, rtol=self.rtol, atol=self.atol, options=options)
        return solution.transpose(0, 1), torch.stack(loop.controls, dim=1)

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


class _HeldControlLoop(torch.nn.Module):
    """``ẋ = rhs(x, u)`` for torchdiffeq, with ``u = h(x_k, ref_k)`` recomputed at every sample time ``t_k``.

    Fixed-grid solvers call ``callback_step(t0, y0, dt)`` before every step;
    ``starts[i]`` says whether solver step ``i`` begins a sample interval, where
    the held control is updated (counted, so no device sync is needed).
    """

    def __init__(self, system: System, controller: Controller, per_step: list, starts: list[bool]) -> None:
        super().__init__()
        self.system = system
        self.controller = controller
        self.per_step = per_step
        self.starts = starts
        self.steps_taken = 0
        self.controls: list[Tensor] = []
        self.u: Tensor | None = None

    def callback_step(self, t0: Tensor, y0: Tensor, dt: Tensor) -> None:
        if self.starts[self.steps_taken]:
            self.u = self.controller(y0, self.per_step[len(self.controls)])
            self.controls.append(self.u)
        self.steps_taken += 1

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        return self.system.rhs(x, self.u)


class _CompiledLoop:
    """The whole closed loop as one compiled program.

    The loop over the samples is torch's ``scan`` operator, whose body is the
    closed-loop step ``(x_k, ref_k, dt_k) -> (x_{k+1}, u_k)``; inductor lowers
    it to a while-loop, and with its C++ wrapper (``cpp_wrapper``) the loop
    itself runs in C++: no Python, no dispatcher and no guard checks per sample
    (``python -m benchmarks.compiled_paths`` compares it with the compiled step
    called from a Python loop and with the eager loop).

    Where this torch has no ``scan`` the step alone is compiled and called
    once per sample (the same numbers, slower).

    The gains are read from the controller's parameters at call time (inputs of
    the graph, not constants), so changing them needs no recompilation; a new
    horizon, batch size or dtype does.
    """

    def __init__(self, plant_step) -> None:
        self.plant_step = plant_step
        self._compiled: dict[int, object] = {}

    def _closed_loop_step(self, controller: Controller):
        def closed_loop_step(x, ref, dt):
            u = controller(x, ref)
            return self.plant_step(x, u, dt), u

        return closed_loop_step

    def _function(self, controller: Controller):
        key = id(controller)
        if key not in self._compiled:
            step = self._closed_loop_step(controller)
            if _scan_loops.scan is None:
                function = torch.compile(step, dynamic=False)
            else:

                def body(x, inputs):
                    x_next, u = step(x, *inputs)
                    return x_next, (x_next.clone(), u)  # scan forbids an output aliasing the carry

                def closed_loop(x, refs, dts):
                    _, (states, controls) = _scan_loops.scan(body, x, (refs, dts))
                    return states, controls

                function = _scan_loops.compile_loop(closed_loop)
            self._compiled = {key: function}
        return self._compiled[key]

    def run(self, controller, reference, x, times):
        function = self._function(controller)
        dts = times.diff()
        if _scan_loops.scan is None:
            per_step = per_sample_reference(reference)
            states, controls = [x], []
            for k in range(dts.shape[0]):
                x, u = function(x, per_step[k], dts[k])
                controls.append(u)
                states.append(x)
            return torch.stack(states, dim=1), torch.stack(controls, dim=1)
        # scan runs over the leading dimension: the reference time-major, without its last sample
        refs = {key: value[:, :-1].movedim(1, 0).contiguous() for key, value in reference.items()}
        states, controls = function(x, refs, dts)
        return torch.cat([x.unsqueeze(1), states.movedim(0, 1)], dim=1), controls.movedim(0, 1)


def per_sample_reference(reference: ReferenceSamples) -> list[ReferenceSamples]:
    """``reference`` (entries ``(B, N, ...)``) as ``N`` per-sample dicts with entries ``(B, ...)`` (views)."""
    return [dict(zip(reference.keys(), values)) for values in zip(*(v.unbind(1) for v in reference.values()))]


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
    options: RunOptions | None = None,
) -> ClosedLoopTrajectory:
    """Run the closed loop ``u_k = h(x_k, ref_k, θ)``, ``x_{k+1} = plant(x_k, u_k)``.

    ``x0`` is ``(n,)`` or ``(B, n)``; the reference is ``(N, ...)`` per entry or
    ``(B, N, ...)``; the controller's gains are shared or per trial. The number of
    trials ``B`` is ``options.trials`` (checked against the tensors), or, without
    ``options``, :meth:`RunOptions.infer`'s from the tensors. Runs without
    autograd. Divergence is reported through :attr:`ClosedLoopTrajectory.diverged`,
    not raised, so that one unstable trial doesn't stop a batch.
    """
    num_samples = times.shape[0]
    if reference["state"].shape[-2] != num_samples:
        raise ValueError(f"the reference has {reference['state'].shape[-2]} samples, the time grid has {num_samples}")
    state_dim = x0.shape[-1]
    if options is None:
        options = RunOptions.infer(controller, x0, reference)
    else:
        options.checked(controller, x0, reference)
    batch = options.trials
    reference = expand_reference(reference, batch)
    x = x0.expand(batch, state_dim).clone() if x0.ndim == 1 or x0.shape[0] != batch else x0.clone()
    with torch.no_grad():
        states, controls = plant.run_closed_loop(controller, reference, x, times)
    return ClosedLoopTrajectory(times=times, states=states, controls=controls, reference=reference)
