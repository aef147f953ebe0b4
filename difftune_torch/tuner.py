"""The DiffTune tuning loop: roll out, propagate sensitivities, step, project."""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .checks import check_model, check_tuner_inputs
from .controllers.base import Controller
from .loss import TrackingLoss
from .optim.quadratic_model import QuadraticModel
from .rollout import ClosedLoopTrajectory, DiscretePlant, Plant, rollout
from .sensitivity import LocalJacobians, Sensitivities, propagate_sensitivities
from .systems.base import System
from .trajectories.base import ReferenceSamples

try:  # the hyperparameter-free optimizers take the quadratic model instead of .grad
    from .optim import LeastSquaresOptimizer
except ImportError:  # pragma: no cover - only while the optim package is incomplete
    LeastSquaresOptimizer = ()  # type: ignore[assignment]


@dataclass
class Evaluation:
    """The closed loop at one gain vector: the run and its sensitivities.

    ``trajectory`` is ``None`` for an evaluation restored from a checkpoint
    (only the sensitivities, which the next step needs, are saved);
    ``sensitivities`` is ``None`` until they are asked for (a line search's
    trial point needs only the loss).
    """

    gains: Tensor
    trajectory: ClosedLoopTrajectory | None
    sensitivities: Sensitivities | None


@dataclass
class Iterate:
    """One accepted iterate of the tuning history: the gains and their loss and RMSE per trial.

    Only these small tensors are kept per iteration (not the whole
    :class:`Evaluation`), so a long run does not hold every trajectory.
    """

    gains: Tensor
    loss: Tensor
    rmse: Tensor

    @classmethod
    def of(cls, evaluation: Evaluation) -> "Iterate":
        sens = evaluation.sensitivities
        return cls(evaluation.gains, sens.loss.detach().clone(), sens.rmse.detach().clone())


#: The fields of :class:`Sensitivities` a checkpoint keeps (the per-step sensitivities are dropped).
_SENSITIVITY_FIELDS = ("loss", "state_loss", "rmse", "grad", "gram", "diverged")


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

    Before the first rollout, ``check=True`` runs :func:`~difftune_torch.checks.check_model`
    on the model and controller (torch.func compatibility, shapes, bounds), so a
    broken user model fails at once with a message naming the function.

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
        check: bool = True,
        compile: bool = False,
    ) -> None:
        if plant is not None and simulate is not None:
            raise ValueError("Tuner: pass either plant or simulate, not both")
        reference, times, x0 = check_tuner_inputs(model, controller, reference, times, x0)  # or a named error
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
        self.check = check
        self.jacobians = LocalJacobians(model, controller, compile=compile)
        self.per_trial = controller.num_trials is not None
        self._cache: Evaluation | None = None
        #: Closed-loop runs and sensitivity propagations done so far (the two costs of tuning).
        self.num_rollouts = 0
        self.num_propagations = 0
        #: The iterates so far, initial first (gains, loss and RMSE; see :class:`Iterate`).
        self.history: list[Iterate] = []
        #: The evaluation of the last accepted iterate (what the next step uses).
        self._current: Evaluation | None = None
        self.step_info: list[dict] = []
        self.status = "not_started"
        self.message = ""
        self._elapsed = 0.0

    # -- evaluation --------------------------------------------------------------------

    def simulate(self) -> ClosedLoopTrajectory:
        if self._simulate is not None:
            return self._simulate(self.controller)
        return rollout(self.plant, self.controller, self.reference, self.x0, self.times)

    def evaluate(self, sensitivities: bool = True) -> Evaluation:
        """Roll out and (unless ``sensitivities=False``) propagate at the current gains.

        Memoised on the gain values (the last evaluation and the accepted
        iterate's): the sensitivities of a run evaluated without them are
        computed from the same run when first asked for.
        """
        gains = self.controller.gains_vector()
        if self._cache is None or not torch.equal(self._cache.gains, gains):
            if self._current is not None and torch.equal(self._current.gains, gains):
                self._cache = self._current  # back at the accepted iterate after a rejected trial
            else:
                self._cache = Evaluation(gains=gains, trajectory=self.simulate(), sensitivities=None)
                self.num_rollouts += 1
        evaluation = self._cache
        if sensitivities and evaluation.sensitivities is None:
            trajectory = evaluation.trajectory
            evaluation.sensitivities = propagate_sensitivities(
                self.model,
                self.controller,
                trajectory.states,
                trajectory.reference,
                trajectory.times,
                self.loss,
                chunk_size=self.chunk_size,
                jacobians=self.jacobians,
            )
            self.num_propagations += 1
        return evaluation

    def quadratic_model(self, loss_only: bool = False) -> QuadraticModel | Tensor:
        """The closure handed to a :class:`LeastSquaresOptimizer`.

        At a trial point the optimizer asks for the loss alone
        (``loss_only=True``): the rollout, without the sensitivities, which
        are computed only if the trial is accepted.
        """
        if loss_only:
            evaluation = self.evaluate(sensitivities=False)
            if evaluation.trajectory is None:  # restored from a checkpoint: only its sensitivities are kept
                loss = evaluation.sensitivities.loss
            else:
                loss = self.loss(evaluation.trajectory)
            return loss if self.per_trial else loss.sum()
        return self.evaluate().sensitivities.quadratic_model(self.per_trial)

    # -- the loop ------------------------------------------------------------------------

    def _apply_step(self, evaluation: Evaluation) -> dict:
        """Step the optimizer from ``evaluation``; returns the step record for :attr:`step_info`.

        A :class:`LeastSquaresOptimizer` reports its own record
        (``last_step_info()``); for a stock optimizer the Tuner writes one with
        the learning rate and the reduction the local quadratic model predicts
        for the step actually taken.
        """
        if isinstance(self.optimizer, LeastSquaresOptimizer):
            self.optimizer.step(self.quadratic_model)
            info = getattr(self.optimizer, "last_step_info", None)
            record = info() if callable(info) else None
            if record is None:
                return {}
            return record if isinstance(record, dict) else _as_dict(record)
        sens = evaluation.sensitivities
        grad = sens.grad if self.per_trial else sens.grad.sum(0)
        for name, value in self.controller.unflatten_gains(grad).items():
            param = getattr(self.controller, name)
            param.grad = value.to(param).clone()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        group = self.optimizer.param_groups[0]
        record: dict = {"step_length": None, "damping": None, "accepted": True, "decision": "accepted"}
        if "lr" in group:
            record["lr"] = float(group["lr"])
        if "momentum" in group:
            record["momentum"] = float(group["momentum"])
        return record

    def _predicted_reduction(self, evaluation: Evaluation, step: Tensor) -> Tensor | float:
        """``L − L̃(θ + s) = −(gᵀs + sᵀGs)`` of the quadratic model at ``evaluation``."""
        model = evaluation.sensitivities.quadratic_model(self.per_trial)
        value = -((model.grad * step).sum(-1) + (step.unsqueeze(-2) @ model.gram @ step.unsqueeze(-1)).squeeze(-1).squeeze(-1))
        return value if self.per_trial else float(value)

    def run(
        self,
        iterations: int,
        rtol: float = 0.0,
        callback: Callable[["Tuner", int], None] | None = None,
        stop_on_rise: bool = False,
    ) -> TuningResult:
        """Tune until ``iterations`` updates in all (counting earlier runs), or until converged.

        Converged means the relative loss reduction of every trial,
        ``(L_prev − L) / L_prev``, lies in ``[0, rtol)``. With ``stop_on_rise``
        (and ``rtol > 0``) the run also stops when every trial's reduction is
        below ``rtol`` because the loss rose, status ``"stalled"``: the literal
        rule of the DiffTune+ paper, "relative loss reduction below rtol". A step after which the
        loop blows up is undone and ends the run with status ``"diverged"``.
        ``callback(tuner, iteration)`` runs after every iteration, including the
        initial evaluation (iteration 0), once that iteration's status is settled,
        so a checkpoint taken there (:meth:`state_dict`) resumes exactly. A run
        restored with :meth:`load_state_dict` continues from its last iterate.
        """
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if not rtol >= 0:
            raise ValueError(f"rtol must be >= 0, got {rtol}")
        started = time.perf_counter()
        if not self.history:
            if self.check:  # torch.func, shape and bound checks before the first long rollout
                check_model(self.model, self.controller, self.reference, self.x0, self.times[1] - self.times[0])
            first = self.evaluate()
            if first.sensitivities.diverged.any():
                bad = torch.nonzero(first.sensitivities.diverged).flatten().tolist()
                raise ValueError(
                    f"the closed loop diverges at the initial gains (trials {bad}); "
                    f"gains: {self.controller.gains_dict()}"
                )
            self.history.append(Iterate.of(first))
            self._current = first
            self.status = "running"
            if callback is not None:
                callback(self, 0)
        while len(self.history) - 1 < iterations and self.status == "running":
            previous = self._current if self._current is not None else self.evaluate()
            record = self._apply_step(previous)
            self.controller.project_()
            if record.get("predicted_reduction") is None:
                record["predicted_reduction"] = self._predicted_reduction(
                    previous, self.controller.gains_vector() - previous.gains
                )
            current = self.evaluate()
            iteration = len(self.history)
            record["iteration"] = iteration
            self.step_info.append(record)
            if current.sensitivities.diverged.any():
                bad = torch.nonzero(current.sensitivities.diverged).flatten().tolist()
                rejected = self.controller.gains_dict()
                self.controller.set_gains_vector(previous.gains)
                self._cache = previous
                record["undone"] = True
                self.status = "diverged"
                self.message = (
                    f"iteration {iteration}: the closed loop blew up for trials {bad} with gains {rejected}; "
                    f"the step was undone and tuning stopped"
                )
                break
            before, after = previous.sensitivities.loss, current.sensitivities.loss
            if not self.per_trial:
                before, after = before.sum(), after.sum()
            if record.get("actual_reduction") is None:
                record["actual_reduction"] = (before - after).clone() if self.per_trial else float(before - after)
            self.history.append(Iterate.of(current))
            self._current = current
            reduction = (before - after) / before.clamp_min(torch.finfo(before.dtype).tiny)
            if bool(((reduction >= 0) & (reduction < rtol)).all()):
                self.status = "converged"
                self.message = f"relative loss reduction below {rtol:g} at iteration {iteration}"
            elif stop_on_rise and rtol > 0 and bool((reduction < rtol).all()):
                self.status = "stalled"
                self.message = (
                    f"relative loss reduction {float(reduction.min()):.3g} below {rtol:g} at iteration {iteration}: "
                    f"the loss rose, and stop_on_rise stops there"
                )
            elif len(self.history) - 1 >= iterations:
                self.status = "max_iterations"
                self.message = f"reached {iterations} iterations"
            if callback is not None:
                # After the status is settled, so that a checkpoint taken here resumes exactly.
                self._elapsed += time.perf_counter() - started
                started = time.perf_counter()
                callback(self, iteration)
        if self.status == "running":
            self.status = "max_iterations"
            self.message = f"reached {iterations} iterations"
        self._elapsed += time.perf_counter() - started
        return self.result()

    @property
    def iteration(self) -> int:
        """Updates made so far (0 after the initial evaluation)."""
        return max(len(self.history) - 1, 0)

    @property
    def elapsed(self) -> float:
        """Seconds spent in :meth:`run` so far (over all runs, resumed ones included)."""
        return self._elapsed

    # -- checkpointing -----------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything :meth:`load_state_dict` needs to continue this run exactly.

        The gains, the optimizer's state, the history, the step records, the
        status, the elapsed time, the sensitivities of the current iterate
        (the next step starts from them) and the torch / Python / NumPy random
        states (noisy runs draw fresh sensor noise at every evaluation).
        """
        current = None
        if self._current is not None:
            sens = self._current.sensitivities
            current = {
                "gains": self._current.gains.clone(),
                **{name: getattr(sens, name).detach().clone() for name in _SENSITIVITY_FIELDS},
            }
        return {
            "gains": self.controller.gains_vector(),
            "optimizer": self.optimizer.state_dict(),
            "history": {
                "gains": [it.gains for it in self.history],
                "loss": [it.loss for it in self.history],
                "rmse": [it.rmse for it in self.history],
            },
            "current": current,
            "step_info": list(self.step_info),
            "status": self.status,
            "message": self.message,
            "elapsed": self._elapsed,
            "rng": _rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`: the run continues as if it had never stopped."""
        like = self.controller.gains_vector()  # a checkpoint is read onto the CPU: back to the gains' device
        device = like.device
        self.controller.set_gains_vector(state["gains"].to(like))
        self.optimizer.load_state_dict(state["optimizer"])
        hist = state["history"]
        self.history = [Iterate(g.to(device), l.to(device), r.to(device))
                        for g, l, r in zip(hist["gains"], hist["loss"], hist["rmse"])]
        self._current = None
        self._cache = None
        current = state.get("current")
        if current is not None:
            sens = Sensitivities(**{name: current[name].to(device) for name in _SENSITIVITY_FIELDS})
            self._current = Evaluation(gains=current["gains"].to(device), trajectory=None, sensitivities=sens)
            self._cache = self._current
        self.step_info = list(state["step_info"])
        self.status = state["status"]
        self.message = state["message"]
        self._elapsed = float(state["elapsed"])
        _set_rng_state(state["rng"])

    def result(self) -> TuningResult:
        return TuningResult(
            gain_names=self.controller.gain_names(),
            loss_history=torch.stack([e.loss for e in self.history]),
            rmse_history=torch.stack([e.rmse for e in self.history]),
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


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    state["numpy"] = np.random.get_state()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if "numpy" in state:
        np.random.set_state(state["numpy"])
