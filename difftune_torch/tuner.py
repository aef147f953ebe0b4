"""The DiffTune tuning loop: roll out, propagate sensitivities, step, project."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .controllers.base import Controller
from .loss import TrackingLoss
from .optim.quadratic_model import QuadraticModel
from .rollout import ClosedLoopTrajectory, DiscretePlant, Plant, rollout
from .sensitivity import Sensitivities, propagate_sensitivities
from .systems.base import System
from .trajectories.base import ReferenceSamples

try:  # the hyperparameter-free optimizers take the quadratic model instead of .grad
    from .optim import LeastSquaresOptimizer
except ImportError:  # pragma: no cover - only while the optim package is incomplete
    LeastSquaresOptimizer = ()  # type: ignore[assignment]


@dataclass
class Evaluation:
    """The closed loop at one gain vector: the run and its sensitivities."""

    gains: Tensor
    trajectory: ClosedLoopTrajectory
    sensitivities: Sensitivities


@dataclass
class TuningResult:
    """What a tuning run produced. Histories have one row per evaluated iterate (initial first).

    ``loss_history`` and ``rmse_history`` are ``(I+1, B)``: per trial. With gains
    shared by all trials the optimised loss is their sum; ``total_loss_history``
    gives it. ``gains_history`` is ``(I+1, p)`` or ``(I+1, B, p)``.
    """

    gain_names: list[str]
    loss_history: Tensor
    rmse_history: Tensor
    gains_history: Tensor
    status: str
    message: str
    wall_time_s: float
    step_info: list[dict] = field(default_factory=list)

    @property
    def iterations(self) -> int:
        return self.loss_history.shape[0] - 1

    @property
    def total_loss_history(self) -> Tensor:
        return self.loss_history.sum(-1)

    @property
    def initial_rmse(self) -> Tensor:
        return self.rmse_history[0]

    @property
    def final_rmse(self) -> Tensor:
        return self.rmse_history[-1]

    @property
    def initial_gains(self) -> Tensor:
        return self.gains_history[0]

    @property
    def final_gains(self) -> Tensor:
        return self.gains_history[-1]


class Tuner:
    """Tunes ``controller``'s gains on a closed loop with any ``torch.optim`` optimizer.

    Each iteration rolls the loop out (``simulate``), propagates the
    sensitivities of ``loss`` along the seen states with the ``model``'s
    Jacobians, hands the optimizer either ``.grad`` (stock optimizers: SGD gives
    GD and GDM) or a :class:`~difftune_torch.optim.QuadraticModel` closure
    (:class:`~difftune_torch.optim.LeastSquaresOptimizer`), and projects the
    gains onto their bounds.

    By default the loop is simulated with ``plant`` (the discrete model when
    none is given); pass ``simulate`` to take states from anywhere else (an
    estimator in the loop, a recorded system): it maps the controller to a
    :class:`ClosedLoopTrajectory`.

    With per-trial gains (``controller.batch_gains(B)``) every trial is its own
    tuning problem; otherwise all trials share the gains and their losses add up.
    """

    def __init__(
        self,
        model: System,
        controller: Controller,
        reference: ReferenceSamples,
        times: Tensor,
        x0: Tensor,
        loss: TrackingLoss,
        optimizer: torch.optim.Optimizer,
        plant: Plant | None = None,
        simulate: Callable[[Controller], ClosedLoopTrajectory] | None = None,
        chunk_size: int | None = None,
    ) -> None:
        if plant is not None and simulate is not None:
            raise ValueError("Tuner: pass either plant or simulate, not both")
        own = {id(p) for p in controller.gain_parameters()}
        for group in optimizer.param_groups:
            for param in group["params"]:
                if id(param) not in own:
                    raise ValueError(
                        "Tuner: the optimizer holds a parameter that is not one of the controller's gains "
                        "(build the optimizer after controller.batch_gains())"
                    )
        self.model = model
        self.controller = controller
        self.reference = reference
        self.times = times
        self.x0 = x0
        self.loss = loss
        self.optimizer = optimizer
        self.plant = plant if plant is not None else DiscretePlant(model)
        self._simulate = simulate
        self.chunk_size = chunk_size
        self.per_trial = controller.num_trials is not None
        self._cache: Evaluation | None = None
        self.history: list[Evaluation] = []
        self.step_info: list[dict] = []
        self.status = "not_started"
        self.message = ""
        self._elapsed = 0.0

    # -- evaluation --------------------------------------------------------------------

    def simulate(self) -> ClosedLoopTrajectory:
        if self._simulate is not None:
            return self._simulate(self.controller)
        return rollout(self.plant, self.controller, self.reference, self.x0, self.times)

    def evaluate(self) -> Evaluation:
        """Roll out and propagate at the current gains; memoised on the gain values."""
        gains = self.controller.gains_vector()
        if self._cache is not None and torch.equal(self._cache.gains, gains):
            return self._cache
        trajectory = self.simulate()
        sens = propagate_sensitivities(
            self.model,
            self.controller,
            trajectory.states,
            trajectory.reference,
            trajectory.times,
            self.loss,
            chunk_size=self.chunk_size,
        )
        self._cache = Evaluation(gains=gains, trajectory=trajectory, sensitivities=sens)
        return self._cache

    def quadratic_model(self) -> QuadraticModel:
        """The closure handed to a :class:`LeastSquaresOptimizer`."""
        return self.evaluate().sensitivities.quadratic_model(self.per_trial)

    # -- the loop ------------------------------------------------------------------------

    def _apply_step(self, evaluation: Evaluation) -> None:
        if isinstance(self.optimizer, LeastSquaresOptimizer):
            self.optimizer.step(self.quadratic_model)
            info = getattr(self.optimizer, "last_step_info", None)
            if callable(info):
                record = info()
                self.step_info.append(record if isinstance(record, dict) else _as_dict(record))
            return
        sens = evaluation.sensitivities
        grad = sens.grad if self.per_trial else sens.grad.sum(0)
        for name, value in self.controller.unflatten_gains(grad).items():
            param = getattr(self.controller, name)
            param.grad = value.to(param).clone()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    def run(
        self,
        iterations: int,
        rtol: float = 0.0,
        callback: Callable[["Tuner", int], None] | None = None,
    ) -> TuningResult:
        """Tune until ``iterations`` updates in all (counting earlier runs), or until converged.

        Converged means the relative loss reduction of every trial,
        ``(L_prev − L) / L_prev``, lies in ``[0, rtol)``. A step after which the
        loop blows up is undone and ends the run with status ``"diverged"``.
        ``callback(tuner, iteration)`` runs after every iteration, including the
        initial evaluation (iteration 0).
        """
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if not rtol >= 0:
            raise ValueError(f"rtol must be >= 0, got {rtol}")
        started = time.perf_counter()
        if not self.history:
            first = self.evaluate()
            if first.sensitivities.diverged.any():
                bad = torch.nonzero(first.sensitivities.diverged).flatten().tolist()
                raise ValueError(
                    f"the closed loop diverges at the initial gains (trials {bad}); "
                    f"gains: {self.controller.gains_dict()}"
                )
            self.history.append(first)
            self.status = "running"
            if callback is not None:
                callback(self, 0)
        while len(self.history) - 1 < iterations and self.status == "running":
            previous = self.history[-1]
            self._apply_step(previous)
            self.controller.project_()
            current = self.evaluate()
            iteration = len(self.history)
            if current.sensitivities.diverged.any():
                bad = torch.nonzero(current.sensitivities.diverged).flatten().tolist()
                rejected = self.controller.gains_dict()
                self.controller.set_gains_vector(previous.gains)
                self._cache = previous
                self.status = "diverged"
                self.message = (
                    f"iteration {iteration}: the closed loop blew up for trials {bad} with gains {rejected}; "
                    f"the step was undone and tuning stopped"
                )
                break
            self.history.append(current)
            if callback is not None:
                callback(self, iteration)
            before, after = previous.sensitivities.loss, current.sensitivities.loss
            if not self.per_trial:
                before, after = before.sum(), after.sum()
            reduction = (before - after) / before.clamp_min(torch.finfo(before.dtype).tiny)
            if bool(((reduction >= 0) & (reduction < rtol)).all()):
                self.status = "converged"
                self.message = f"relative loss reduction below {rtol:g} at iteration {iteration}"
        if self.status == "running":
            self.status = "max_iterations"
            self.message = f"reached {iterations} iterations"
        self._elapsed += time.perf_counter() - started
        return self.result()

    def result(self) -> TuningResult:
        return TuningResult(
            gain_names=self.controller.gain_names(),
            loss_history=torch.stack([e.sensitivities.loss for e in self.history]),
            rmse_history=torch.stack([e.sensitivities.rmse for e in self.history]),
            gains_history=torch.stack([e.gains for e in self.history]),
            status=self.status,
            message=self.message,
            wall_time_s=self._elapsed,
            step_info=list(self.step_info),
        )


def _as_dict(record) -> dict:
    if hasattr(record, "__dataclass_fields__"):
        return {name: getattr(record, name) for name in record.__dataclass_fields__}
    return dict(vars(record))


def _finite(value: float) -> bool:
    return math.isfinite(value)
