"""The DiffTune tuning loop: roll out, propagate sensitivities, step, project."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from ._safeguards import (
    DivergenceGuard,
    Guard,
    MarginGuard,
    Refusal,
    StabilityLimitGuard,
    backtrack,
    clamp_to,
    keep_limit,
)
from ._stopping import (
    GTOL,
    MAX_BACKTRACKS,
    STALL_ITERATIONS,
    XTOL,
    Problem,
    RunSettings,
    run_status,
    settle_problems,
)
from ._tuner_checkpoint import restore_tuner, tuner_state
from .checks import check_model, check_tuner_inputs
from .controllers.base import Controller
from .diagnostics import _EXACT_STEP, ModelTrust, ModelTrustWarning, check_model_trust
from .loss import TrackingLoss
from .optim import (
    LeastSquaresOptimizer,
    ModelClosure,
    QuadraticModel,
    StepInfo,
    flatten_parameters,
    unflatten_parameters,
)
from .optim._stopping import plural
from .rollout import ClosedLoopTrajectory, DiscretePlant, Plant, rollout
from .run_options import RunOptions
from .sensitivity import LocalJacobians, Sensitivities, propagate_sensitivities
from .systems.base import System
from .trajectories.base import ReferenceSamples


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
    def of(cls, evaluation: Evaluation) -> Iterate:
        sens = evaluation.sensitivities
        return cls(evaluation.gains, sens.loss.detach().clone(), sens.rmse.detach().clone())


#: The advice a Tuner gives, from Python, for a model that is not the plant's exact step.
EXACT_STEP_ADVICE = _EXACT_STEP


@dataclass
class TuningResult:
    """What a tuning run produced. Histories have one row per evaluated iterate (initial first).

    ``loss_history`` and ``rmse_history`` are ``(I+1, B)``: per trial. With gains
    shared by all trials the optimised loss is their sum; ``total_loss_history``
    gives it. ``gains_history`` is ``(I+1, p)`` or ``(I+1, B, p)``.

    The rule for the types: histories and gains are tensors; a per-trial summary
    (:attr:`initial_rmse`, :attr:`final_rmse`) is a ``(B,)`` tensor, and a Python
    ``float`` when the run has one trial (``print(result.final_rmse)`` reads ``7.8e-05``);
    counts are ``int``, statuses and tests ``str`` (per problem: lists).
    """

    gain_names: list[str]
    loss_history: Tensor
    rmse_history: Tensor
    gains_history: Tensor
    status: str
    message: str
    wall_time_s: float
    step_info: list[dict] = field(default_factory=list)
    #: The test that ended the run: "ftol", "xtol", "gtol", "roundoff" (converged), a stall cause
    #: ("no_progress", "step_collapse", "model_untrusted", "stability_limit", ...), else ``None``.
    stop_test: str | None = None
    #: Per problem (each trial with per-trial gains, else one): its status, test and message.
    trial_status: list[str] = field(default_factory=list)
    trial_stop_test: list[str | None] = field(default_factory=list)
    trial_message: list[str] = field(default_factory=list)
    #: Trials frozen at their last good gains because every shortened step diverged.
    frozen_trials: int = 0
    #: Closed-loop rollouts and sensitivity propagations the run made (the two costs of tuning).
    num_rollouts: int = 0
    num_propagations: int = 0

    @property
    def iterations(self) -> int:
        return self.loss_history.shape[0] - 1

    @property
    def total_loss_history(self) -> Tensor:
        return self.loss_history.sum(-1)

    @property
    def initial_rmse(self) -> Tensor | float:
        return _per_trial_summary(self.rmse_history[0])

    @property
    def final_rmse(self) -> Tensor | float:
        return _per_trial_summary(self.rmse_history[-1])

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
    GD and GDM) or a :class:`~difftune_torch.optim.ModelClosure`
    (:class:`~difftune_torch.optim.LeastSquaresOptimizer`: its ``model()`` is
    :meth:`quadratic_model`, its ``loss()`` :meth:`rollout_loss`), and projects
    the gains onto their bounds.  A least-squares optimizer must hold every gain
    (in any order of its param groups: the model is handed over in the
    optimizer's order of θ, :meth:`~difftune_torch.optim.LeastSquaresOptimizer.flat_parameters`).

    By default the loop is simulated with ``plant`` (the discrete model when
    none is given); pass ``simulate`` to take states from anywhere else (an
    estimator in the loop, a recorded system): it maps the controller to a
    :class:`ClosedLoopTrajectory`. ``propagate`` stands in for
    :func:`~difftune_torch.sensitivity.propagate_sensitivities` (same arguments; the trial shards of
    :mod:`difftune_torch.distributed` pass theirs).

    Before the first rollout, ``check=True`` runs :func:`~difftune_torch.checks.check_model`
    on the model and controller (torch.func compatibility, shapes, bounds), so a
    broken user model fails at once with a message naming the function.

    With per-trial gains (``controller.batch_gains(B)``) every trial is its own
    tuning problem; otherwise all trials share the gains and their losses add up.
    ``options`` (a :class:`~difftune_torch.run_options.RunOptions`: trials, per-trial
    gains, compile) says which, checked against the controller and ``x0``; without it
    they are :meth:`RunOptions.infer <difftune_torch.run_options.RunOptions.infer>`'s from
    them, with ``compile`` from the argument (default ``False``).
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
        compile: bool | None = None,
        options: RunOptions | None = None,
        propagate: Callable[..., Sensitivities] | None = None,
    ) -> None:
        if plant is not None and simulate is not None:
            raise ValueError("Tuner: pass either plant or simulate, not both")
        reference, times, x0 = check_tuner_inputs(model, controller, reference, times, x0)  # or a named error
        own = {id(p) for p in controller.gain_parameters()}
        if any(id(param) not in own for group in optimizer.param_groups for param in group["params"]):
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
        self._propagate = propagate if propagate is not None else propagate_sensitivities  # sharded: distributed
        self.chunk_size = chunk_size
        self.check = check
        #: Trials, per-trial gains and compilation: the one source the Tuner and its rollout read.
        self.options = _run_options(options, compile, controller, x0, reference)
        self.jacobians = LocalJacobians(model, controller, compile=self.options.compile)
        #: How the optimizer steps: on the closure (a LeastSquaresOptimizer) or on ``.grad`` (any other).
        self._least_squares = isinstance(optimizer, LeastSquaresOptimizer)
        self._closure = _TunerClosure(self, _theta_order(controller, optimizer)) if self._least_squares else None
        #: Safeguards applied after the built-in ones (:class:`~difftune_torch._safeguards.Guard`), such as
        #: :class:`~difftune_torch.margins.DelayMarginGuard` (the run option ``delay_margin``).
        self.guards: list[Guard] = []
        self._cache: Evaluation | None = None
        #: Closed-loop runs and sensitivity propagations done so far (the two costs of tuning).
        self.num_rollouts = 0
        self.num_propagations = 0
        #: The iterates so far, initial first (gains, loss and RMSE; see :class:`Iterate`).
        self.history: list[Iterate] = []
        #: The evaluation of the last accepted iterate (what the next step uses).
        self._current: Evaluation | None = None
        self.step_info: list[dict] = []
        #: The model-trust diagnostic of the initial evaluation (the step records carry the later ones).
        self.initial_info: dict = {}
        self.status = "not_started"
        self.message = ""
        #: The test that ended the run (see :meth:`run`), ``None`` while it runs or when none fired.
        self.stop_test: str | None = None
        self._elapsed = 0.0
        #: The stopping state of each problem (each trial with per-trial gains, else one).
        self.problems: list[Problem] = []
        #: ``(P, p)`` bounds narrowed by a stability limit the safeguards keep (``None``: the controller's).
        self.kept_bounds: tuple[Tensor, Tensor] | None = None
        #: The limits those bounds keep (each safeguard's :attr:`~difftune_torch._safeguards.Guard.limit`).
        self.kept_limits: list[str] = []
        #: How a message tells the caller to make the model the plant's exact step (the runner names its key).
        self.exact_step_advice = EXACT_STEP_ADVICE

    @property
    def per_trial(self) -> bool:
        """Whether every trial has gains of its own (``options.per_trial``)."""
        return self.options.per_trial

    @property
    def _num_problems(self) -> int:
        """Tuning problems: one per trial with per-trial gains, else one."""
        return self.options.trials if self.options.per_trial else 1

    # -- evaluation --------------------------------------------------------------------

    def simulate(self) -> ClosedLoopTrajectory:
        if self._simulate is not None:
            return self._simulate(self.controller)
        return rollout(self.plant, self.controller, self.reference, self.x0, self.times, options=self.options)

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
            evaluation.sensitivities = self._propagate(
                self.model,
                self.controller,
                trajectory.states,
                trajectory.reference,
                trajectory.times,
                self.loss,
                chunk_size=self.chunk_size,
                jacobians=self.jacobians,
                warn_untrusted=False,  # the run warns, once per call
            )
            self.num_propagations += 1
        return evaluation

    def quadratic_model(self) -> QuadraticModel:
        """The local model at the current gains, in the controller's order of θ (:meth:`Controller.gains_vector`).

        What a :class:`LeastSquaresOptimizer` gets at the start point of its step
        (``ModelClosure.model()``): the rollout and its sensitivities, summed over
        the trials with shared gains, batched over them with per-trial gains. The
        trials that have stopped (converged, stalled or frozen) are handed a flat
        model (their last loss, zero gradient and curvature), so the optimizer
        leaves them where they are.
        """
        model = self.evaluate().sensitivities.quadratic_model(self.per_trial)
        if self.per_trial:
            settled = self._settled_mask(model.loss)
            if settled.any():
                model = _flatten_settled(model, settled, self.history[-1].loss)
        return model

    def rollout_loss(self) -> Tensor:
        """The loss at the current gains from the rollout alone: ``()`` with shared gains (the trials'
        sum), ``(B,)`` with per-trial gains (the stopped trials at their last loss).

        What a :class:`LeastSquaresOptimizer` gets at a trial point (``ModelClosure.loss()``): the
        sensitivities are propagated only if the trial is accepted and becomes the next start point.
        """
        evaluation = self.evaluate(sensitivities=False)
        if evaluation.trajectory is None:  # restored from a checkpoint: only its sensitivities are kept
            loss = evaluation.sensitivities.loss
        else:
            loss = self.loss(evaluation.trajectory)
        if not self.per_trial:
            return loss.sum()
        settled = self._settled_mask(loss)
        return torch.where(settled, self.history[-1].loss.to(loss), loss) if settled.any() else loss

    def _settled_mask(self, like: Tensor) -> Tensor:
        """``(B,)``: the trials that no longer move (per-trial gains only)."""
        if not self.problems:
            return torch.zeros(like.shape[0], dtype=torch.bool, device=like.device)
        return torch.tensor([not p.running for p in self.problems], device=like.device)

    # -- the loop ------------------------------------------------------------------------

    def _apply_step(self, evaluation: Evaluation) -> dict:
        """Step the optimizer from ``evaluation``; returns the step record for :attr:`step_info`.

        A :class:`LeastSquaresOptimizer` steps on the Tuner's closure and reports its own
        record (its :class:`~difftune_torch.optim.StepInfo`); any other optimizer steps on
        ``.grad`` (:meth:`_gradient_step`).
        """
        if self._least_squares:
            self.optimizer.step(self._closure)
            return _step_record(self.optimizer.last_step_info())
        return self._gradient_step(evaluation)

    def _gradient_step(self, evaluation: Evaluation) -> dict:
        """Write g into the gains' ``.grad`` and step a stock optimizer; the record has the learning
        rate (and momentum) and the decision "accepted" (a stock optimizer tests nothing)."""
        sens = evaluation.sensitivities
        grad = sens.grad if self.per_trial else sens.grad.sum(0)
        if self.per_trial:
            grad = torch.where(self._settled_mask(grad)[:, None], torch.zeros_like(grad), grad)
        for name, value in self.controller.unflatten_gains(grad).items():
            param = getattr(self.controller, name)
            param.grad = value.to(param).clone()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        group = self.optimizer.param_groups[0]
        record: dict = {"step_length": None, "damping": None, "accepted": True, "decision": "accepted"}
        record.update({key: float(group[key]) for key in ("lr", "momentum") if key in group})
        return record

    # -- what the safeguards and the stopping tests read ------------------------------------------

    def unusable(self, evaluation: Evaluation) -> Tensor:
        """``(P,)``: the problems whose closed loop blew up at ``evaluation`` (one problem with shared gains)."""
        if evaluation.trajectory is not None:
            bad = ~torch.isfinite(self.loss(evaluation.trajectory))
        else:
            bad = evaluation.sensitivities.diverged
        return bad if self.per_trial else bad.any().reshape(1)

    def problem_mask(self, per_trial: Tensor) -> Tensor:
        """A ``(B,)`` trial mask as a ``(P,)`` problem mask (any trial, with shared gains)."""
        return per_trial if self.per_trial else per_trial.any().reshape(1)

    def problem_loss(self, loss: Tensor) -> Tensor:
        """A ``(B,)`` trial loss as the ``(P,)`` loss of the problems (the sum, with shared gains)."""
        return loss if self.per_trial else loss.sum().reshape(1)

    def active_mask(self, device) -> Tensor:
        """``(P,)``: the problems still tuning."""
        return torch.tensor([p.running for p in self.problems], dtype=torch.bool, device=device)

    def trust(self, sensitivities: Sensitivities) -> ModelTrust | None:
        """The model-trust verdict of ``sensitivities``, its advice in this tuner's terms."""
        return check_model_trust(sensitivities, exact_model=self.model.is_plant_step, advice=self.exact_step_advice)

    def _hold(self, theta: Tensor, rows: Tensor) -> None:
        """Put the gains of the trials in ``rows (B,)`` back to ``theta``'s."""
        if rows.any():
            self.controller.set_gains_vector(torch.where(rows[:, None], theta, self.controller.gains_vector()))

    def _broken_model(self, evaluation: Evaluation) -> Tensor:
        """``(P,)``: active problems whose rollout is finite but whose sensitivities are not."""
        sens_bad = evaluation.sensitivities.diverged
        if evaluation.trajectory is not None:
            sens_bad = sens_bad & torch.isfinite(self.loss(evaluation.trajectory))
        return self.problem_mask(sens_bad) & self.active_mask(sens_bad.device)

    def _predicted_reduction(self, evaluation: Evaluation, step: Tensor) -> Tensor | float:
        """``L − L̃(θ + s) = −(gᵀs + sᵀGs)`` of the quadratic model at ``evaluation``."""
        model = evaluation.sensitivities.quadratic_model(self.per_trial)
        value = -((model.grad * step).sum(-1) + model.curvature(step))
        return value if self.per_trial else float(value)

    # -- the loop ---------------------------------------------------------------------------------

    def run(
        self,
        iterations: int,
        rtol: float = 0.0,
        callback: Callable[[Tuner, int], None] | None = None,
        *,
        xtol: float = XTOL,
        gtol: float = GTOL,
        time_limit: float | None = None,
        stall_iterations: int = STALL_ITERATIONS,
        max_backtracks: int = MAX_BACKTRACKS,
        stop_on_rise: bool = False,
        stability_margin: bool = True,
    ) -> TuningResult:
        """Tune until ``iterations`` updates in all (counting earlier runs), or until every problem stops.

        A problem is one trial with per-trial gains (each tunes its own), else all trials together
        (their losses add up). How a problem's steps end is the optimizer's to say:

        - a :class:`~difftune_torch.optim.LeastSquaresOptimizer` names it in its ``StepInfo``
          (``"converged"`` by ``gtol``, ``ftol``, ``xtol`` or ``roundoff``, or ``"stalled"`` with
          its cause; the table is in :class:`~difftune_torch.optim.LeastSquaresOptimizer`), and the
          Tuner reports exactly that: the same problem ends the same way through the Tuner and
          through a bare optimizer. The Tuner's model marks the problems whose model cannot be
          trusted (:attr:`QuadraticModel.untrusted <difftune_torch.optim.QuadraticModel.untrusted>`),
          so the optimizer reports a convergence there as ``"stalled"`` (``"model_untrusted"``).
          ``xtol``, ``gtol`` and ``stall_iterations`` are then the optimizer's own (its constructor's).
        - for an optimizer that tests nothing (``torch.optim.SGD``: steps on ``.grad``) the Tuner
          applies the same tests in the same metric, on the projected model at the new gains
          (components on a bound that the gradient pushes outward left out): ``"gtol"`` (gradient
          cosine ``maxⱼ |gⱼ| / (2 √(Gⱼⱼ L)) ≤ gtol``), ``"xtol"`` (the step taken and the model's
          Gauss-Newton step, scaled by ``D = diag(√Gⱼⱼ)``, at most ``xtol`` of ``‖Dθ‖``), and the
          stalls ``"no_progress"`` (a relative reduction below ``rtol`` while the model can remove
          more) and ``"step_collapse"`` (``stall_iterations`` steps shorter than ``max(xtol, 1e-12)``
          of ``‖Dθ‖`` in a row).

        The run's own rules, for every optimizer: ``rtol > 0`` is the optimizers' ftol test with
        tolerance ``rtol`` (a relative reduction in ``[0, rtol)`` while the model's Gauss-Newton step
        removes less than ``rtol`` of the loss: ``"converged"`` (``"ftol"``)); ``stop_on_rise`` (with
        ``rtol > 0``) stops at a rise (``"stalled"``, ``"loss_rise"``: the DiffTune+ paper's literal
        rule). A stall the Tuner cannot explain otherwise (``no_progress``, ``step_collapse``) is
        probed with one rollout a short way along the model's Gauss-Newton step, and its message
        says what stopped the steps (a stability cliff, or steps cut short).

        What the closed loop adds (:mod:`difftune_torch._safeguards`): a step after which the loop
        blows up is halved toward the previous gains up to ``max_backtracks`` times; so is a step
        that raises the loss *and* takes the model's loop from trusted to locally unstable along
        bounded states (``stability_margin=True``). If even the shortest step is refused, a trial
        with gains of its own is frozen at its last good gains (``"stalled"``,
        ``"stability_limit"``; counted in :attr:`TuningResult.frozen_trials`) and the others go on;
        with shared gains the step is undone and the run stops, ``"stalled"`` (``"diverged"`` when
        ``max_backtracks=0``, which ends a run at the first step into instability, as DiffTune
        does). Sensitivities that overflow along a bounded loop stop a problem as ``"stalled"``
        (``"model_unstable"``). Gains at which the loop diverges before the first step raise a
        ``ValueError``.

        The run's status is ``"converged"`` when every problem converged, ``"stalled"`` when every
        problem stopped and one stalled, ``"max_iterations"`` when the budget ran out first,
        ``"time_limit"`` when this call has spent ``time_limit`` seconds (checked before each
        update). Calling ``run`` again continues the run, from its last iterate and up to
        ``iterations`` in total, whatever its status (the tests start afresh, the optimizer's
        included; frozen trials stay frozen).

        Every iteration records the model-trust diagnostic (:func:`~difftune_torch.diagnostics.check_model_trust`);
        a :class:`~difftune_torch.diagnostics.ModelTrustWarning` is issued (once per call) where the model is
        locally unstable along bounded states.

        ``callback(tuner, iteration)`` runs after every iteration, including the initial evaluation
        (iteration 0), once that iteration's status is settled, so a checkpoint taken there
        (:meth:`state_dict`) resumes exactly. A run restored with :meth:`load_state_dict` continues
        from its last iterate.
        """
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
        settings = RunSettings(
            rtol, xtol, gtol, time_limit, stall_iterations, max_backtracks, stop_on_rise, stability_margin
        )
        closed_loop = [MarginGuard(), StabilityLimitGuard()] if stability_margin else []
        guards: list[Guard] = [DivergenceGuard(), *closed_loop, *self.guards]
        started = call_started = time.perf_counter()
        warned = self._begin_run(iterations, callback)
        while self.status == "running" and self.iteration < iterations:
            if self._out_of_time(time_limit, call_started):
                break
            previous = self._current if self._current is not None else self.evaluate()
            record = self._apply_step(previous)
            self.controller.project_()
            clamp_to(self.controller, self.kept_bounds)
            if self.per_trial:
                self._hold(previous.gains, ~self.active_mask(previous.gains.device))
            record["iteration"] = iteration = len(self.history)
            current = self._guarded(previous, record, guards, settings.max_backtracks, iterations)
            if current is None:
                break
            warned = self._accept(previous, current, record, settings, iterations, warned)
            if callback is not None:  # after the status is settled, so that a checkpoint taken here resumes exactly
                self._elapsed += time.perf_counter() - started
                started = time.perf_counter()
                callback(self, iteration)
        if self.status == "running":
            self._finish_run(iterations)
        self._elapsed += time.perf_counter() - started
        return self.result()

    def _out_of_time(self, time_limit: float | None, call_started: float) -> bool:
        spent = time.perf_counter() - call_started
        if time_limit is None or spent < time_limit:
            return False
        self.status, self.stop_test = "time_limit", None
        self.message = f"stopped at iteration {self.iteration} after {spent:.3g} s (time_limit {time_limit:g} s)"
        return True

    def _begin_run(self, iterations: int, callback: Callable[[Tuner, int], None] | None) -> bool:
        """Evaluate the initial gains (iteration 0) of a fresh run, or reopen a run that is to continue.

        Returns whether a model-trust warning was issued (at the initial evaluation).
        """
        warned = False
        if not self.history:
            first = self._first_evaluation()
            self.history.append(Iterate.of(first))
            self._current = first
            self.status = "running"
            self._reopen()
            warned = self._record_trust(self.initial_info, first, warned)
            if callback is not None:
                callback(self, 0)
        elif self.iteration < iterations or self.status == "running":
            if self.status != "running" or len(self.problems) != self._num_problems:
                self._reopen()
            self.status, self.message, self.stop_test = "running", "", None
        return warned

    def _reopen(self) -> None:
        """(Re)start the per-problem stopping state (the optimizer's too); a frozen problem stays frozen."""
        if len(self.problems) != self._num_problems:
            self.problems = [Problem() for _ in range(self._num_problems)]
        for problem in self.problems:
            problem.reopen()
        if self._least_squares and self.history and len(self.history) > 1:
            self.optimizer.resume()

    def _first_evaluation(self) -> Evaluation:
        """The evaluation at the initial gains; a ``ValueError`` where the loop or its sensitivities diverge."""
        if self.check:  # torch.func, shape and bound checks before the first long rollout
            check_model(self.model, self.controller, self.reference, self.x0, self.times[1] - self.times[0])
        first = self.evaluate()
        overflowed = first.sensitivities.diverged & torch.isfinite(self.loss(first.trajectory))
        if overflowed.any():
            bad = torch.nonzero(overflowed).flatten().tolist()
            raise ValueError(
                f"at the initial gains the closed loop stays bounded (trials {bad}) but its sensitivities are "
                f"not finite: the model's discrete step is unstable where the loop is not, so the model gives "
                f"no usable gradient ({self.exact_step_advice}); gains: {self.controller.gains_dict()}"
            )
        if first.sensitivities.diverged.any():
            bad = torch.nonzero(first.sensitivities.diverged).flatten().tolist()
            raise ValueError(
                f"the closed loop diverges at the initial gains (trials {bad}); gains: {self.controller.gains_dict()}"
            )
        return first

    def _guarded(
        self, previous: Evaluation, record: dict, guards: list[Guard], max_backtracks: int, iterations: int
    ) -> Evaluation | None:
        """The evaluation at the step the safeguards admit (halved, frozen or undone where they refuse it);
        ``None`` when the step was undone and the run stopped (shared gains)."""
        refusal = backtrack(self, previous, guards, max_backtracks)
        record["backtracks"] = refusal.backtracks
        if refusal.kept is not None and refusal.kept.any():
            record["kept_limit"] = keep_limit(self, refusal)
        if refusal.problems.any():
            if not self.per_trial:
                self._undo(previous, record, refusal, max_backtracks, iterations)
                return None
            record["frozen"] = self._freeze(previous, refusal, record["iteration"])
        current = self.evaluate()
        broken = self._broken_model(current)
        if not broken.any():
            return current
        message = (
            f"iteration {record['iteration']}: the loop stayed bounded but the sensitivities overflowed (not "
            f"finite): the model is unstable where the loop is not, so its gradients are unusable; the step was "
            f"undone ({self.exact_step_advice})"
        )
        if not self.per_trial:
            self.controller.set_gains_vector(previous.gains)
            self._cache = previous
            record.update(undone=True, predicted_reduction=record.get("predicted_reduction") or 0.0)
            self.step_info.append(record)
            self.problems[0].settle("stalled", "model_unstable", message)
            self._finish_run(iterations)
            return None
        self._hold(previous.gains, broken)
        rows = torch.nonzero(broken).flatten().tolist()
        for b in rows:
            self.problems[b].frozen = True
            self.problems[b].settle("stalled", "model_unstable", message)
        record.setdefault("frozen", []).extend(rows)
        return self.evaluate()

    def bounds(self) -> tuple[Tensor, Tensor]:
        """``(P, p)`` lower and upper bounds of the gains: the controller's, narrowed by a kept limit."""
        if self.kept_bounds is not None:
            return self.kept_bounds
        lower, upper = self.controller.bounds()
        count = max(len(self.problems), 1)
        return lower.expand(count, -1).clone(), upper.expand(count, -1).clone()

    def _undo(self, previous: Evaluation, record: dict, refusal: Refusal, max_backtracks: int, iterations: int) -> None:
        """Shared gains whose shortest step a guard refuses: undo the step and stop the run at the limit."""
        rejected = self.controller.gains_dict()
        self.controller.set_gains_vector(previous.gains)
        self._cache = previous
        record.update(undone=True, predicted_reduction=record.get("predicted_reduction") or 0.0)
        self.step_info.append(record)
        tried = "" if max_backtracks == 0 else f", and so did the step halved {plural(refusal.backtracks, 'time')}"
        cause = (
            f"iteration {record['iteration']}: the step {refusal.guard.crossed} with gains {rejected}{tried}; "
            "the step was undone and tuning stopped"
        )
        if max_backtracks == 0:
            self.problems[0].settle("diverged", refusal.guard.cause, cause)
        else:
            limit = f"{cause}: the loop is at a stability limit along the optimizer's direction"
            self.problems[0].settle("stalled", refusal.guard.cause, limit)
        self._finish_run(iterations)

    def _freeze(self, previous: Evaluation, refusal: Refusal, iteration: int) -> list[int]:
        """Per-trial gains: freeze every trial whose shortest step a guard refuses; returns the trials frozen."""
        self._hold(previous.gains, refusal.problems)
        halvings = f" and each of its {plural(refusal.backtracks, 'halving')}" if refusal.backtracks else ""
        message = (
            f"frozen at iteration {iteration - 1}'s gains: the step from there{halvings} {refusal.guard.crossed} "
            "(the loop is at a stability limit)"
        )
        rows = torch.nonzero(refusal.problems).flatten().tolist()
        for b in rows:
            self.problems[b].frozen = True
            self.problems[b].settle("stalled", refusal.guard.cause, message)
        return rows

    def _accept(
        self,
        previous: Evaluation,
        current: Evaluation,
        record: dict,
        settings: RunSettings,
        iterations: int,
        warned: bool,
    ) -> bool:
        """Record the step taken to ``current`` and run the stopping tests; returns whether a model-trust
        warning has been issued in this call."""
        adjusted = bool(record["backtracks"] or record.get("frozen"))
        if adjusted or record.get("predicted_reduction") is None:
            record["predicted_reduction"] = self._predicted_reduction(previous, current.gains - previous.gains)
            if adjusted:
                record["actual_reduction"] = None  # the optimizer's trial was not the step taken
        iterate = Iterate.of(current)
        if self.per_trial:  # a trial that blew up (frozen, re-simulated) keeps its last good values
            last = self.history[-1]
            bad = ~torch.isfinite(iterate.loss)
            iterate = Iterate(
                iterate.gains, torch.where(bad, last.loss, iterate.loss), torch.where(bad, last.rmse, iterate.rmse)
            )
        before, after = self.problem_loss(self.history[-1].loss), self.problem_loss(iterate.loss)
        if record.get("actual_reduction") is None:
            record["actual_reduction"] = (before - after).clone() if self.per_trial else float(before - after)
        self.history.append(iterate)
        self._current = current
        trust = self.trust(current.sensitivities)
        warned = self._record_trust(record, current, warned, trust)
        self.step_info.append(record)
        settle_problems(self, record, previous, current, (before, after), settings, trust)
        if not any(p.running for p in self.problems) or len(self.history) - 1 >= iterations:
            self._finish_run(iterations)
        return warned

    def _record_trust(
        self, record: dict, evaluation: Evaluation, warned: bool, trust: ModelTrust | None = None
    ) -> bool:
        """Put the model-trust diagnostic of ``evaluation`` into ``record``; warn once per call."""
        trust = self.trust(evaluation.sensitivities) if trust is None else trust
        if trust is None:
            return warned
        for key in ("spectral_radius_max", "unstable_fraction"):
            value = getattr(trust, key)
            record[key] = value.clone() if self.per_trial else float(value.max())
        record["model_trusted"] = trust.trusted
        if not trust.trusted and not warned:
            warnings.warn(f"iteration {len(self.history) - 1}: {trust.message}", ModelTrustWarning, stacklevel=3)
            return True
        return warned

    def _finish_run(self, iterations: int) -> None:
        """Set the run's status, test and message from the problems'."""
        self.status, self.stop_test, self.message = run_status(self.problems, iterations)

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
        (the next step starts from them), the counts, a kept stability limit and the
        torch / Python / NumPy random states (noisy runs draw fresh sensor noise at
        every evaluation).
        """
        return tuner_state(self)

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`: the run continues as if it had never stopped."""
        restore_tuner(self, state)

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
            stop_test=self.stop_test,
            trial_status=[p.status for p in self.problems],
            trial_stop_test=[p.test for p in self.problems],
            trial_message=[p.message for p in self.problems],
            frozen_trials=sum(p.frozen for p in self.problems),
            num_rollouts=self.num_rollouts,
            num_propagations=self.num_propagations,
        )


class _Value(float):
    """A float that also answers ``.item()`` (as the tensor of a batched run does), so code written for both
    reads it alike."""

    def item(self) -> float:
        return float(self)


def _per_trial_summary(row: Tensor) -> Tensor | float:
    """A ``(B,)`` row of a history as :class:`TuningResult` gives it: a float for one trial."""
    return _Value(row[0]) if row.numel() == 1 else row


def _run_options(
    options: RunOptions | None, compile: bool | None, controller: Controller, x0: Tensor, reference: ReferenceSamples
) -> RunOptions:
    """``options`` checked against the problem, or, without it, the options the problem implies."""
    if options is None:
        return RunOptions.infer(controller, x0, reference, compile=bool(compile))
    if compile is not None and bool(compile) != options.compile:
        raise ValueError(f"Tuner: compile={compile} disagrees with options={options}; set it in the options only")
    try:
        return options.checked(controller, x0, reference)
    except ValueError as error:
        raise ValueError(f"Tuner: {error}") from None


def _step_record(info: StepInfo) -> dict:
    """A :class:`StepInfo` as the Tuner's step record (its fields by name, values not copied)."""
    return {f.name: getattr(info, f.name) for f in fields(info)}


class _TunerClosure(ModelClosure):
    """What a :class:`Tuner` hands its :class:`LeastSquaresOptimizer`: ``model()`` is
    :meth:`Tuner.quadratic_model` and ``loss()`` :meth:`Tuner.rollout_loss`.

    ``order`` (from :func:`_theta_order`) puts the model's entries into the optimizer's order of θ
    when its param groups list the gains in another order than the controller declares them."""

    def __init__(self, tuner: Tuner, order: Tensor | None) -> None:
        self._tuner = tuner
        self._order = order

    def model(self) -> QuadraticModel:
        model = self._tuner.quadratic_model()
        return model if self._order is None else _reorder(model, self._order)

    def loss(self) -> Tensor:
        return self._tuner.rollout_loss()


def _theta_order(controller: Controller, optimizer: LeastSquaresOptimizer) -> Tensor | None:
    """The index ``i`` with ``θ_optimizer = θ_controller[..., i]``; ``None`` where the two orders agree.

    Both θs come from :func:`~difftune_torch.optim.flatten_parameters`, the controller's over its
    gains in declaration order, the optimizer's over its parameters in ``param_groups`` order; the
    index follows each entry of one to its place in the other.  Every gain must be in the optimizer
    (a ``ValueError`` names the missing ones): its step is on the whole gain vector.
    """
    held = optimizer.flat_parameters()
    held_ids = {id(p) for p in held}
    missing = [
        spec.name for spec, p in zip(controller.gain_specs, controller.gain_parameters()) if id(p) not in held_ids
    ]
    if missing:
        raise ValueError(
            f"Tuner: {type(optimizer).__name__} does not step the gain(s) {missing} (not in its param groups, "
            "or requires_grad=False); a least-squares optimizer steps the whole gain vector: build it over "
            "controller.gain_param_groups()"
        )
    specs = controller.gain_specs
    positions = unflatten_parameters(torch.arange(controller.num_gains), [spec.shape for spec in specs])
    by_param = {id(p): pos for p, pos in zip(controller.gain_parameters(), positions)}
    order = flatten_parameters([by_param[id(p)] for p in held])
    return None if torch.equal(order, torch.arange(order.numel())) else order


def _reorder(model: QuadraticModel, order: Tensor) -> QuadraticModel:
    """``model`` with θ's entries taken in ``order``: ``g[i]``, ``G[i][:, i]``, the factor's columns ``i``."""
    index = order.to(model.grad.device)
    gram = model.gram[..., index, :][..., index]
    factor = None if model.factor is None else model.factor[..., index]
    return QuadraticModel(model.loss, model.grad[..., index], gram, factor, model.qtr)


def _flatten_settled(model: QuadraticModel, settled: Tensor, last_loss: Tensor) -> QuadraticModel:
    """``model`` with the problems in ``settled (B,)`` replaced by a flat model at their last loss."""
    keep = ~settled
    loss = torch.where(settled, last_loss.to(model.loss), model.loss)
    grad = model.grad * keep[:, None].to(model.grad)
    gram = model.gram * keep[:, None, None].to(model.gram)
    extra = {}
    if getattr(model, "factor", None) is not None:
        extra["factor"] = model.factor * keep[:, None, None].to(model.factor)
        if model.qtr is not None:
            extra["qtr"] = model.qtr * keep[:, None].to(model.qtr)
    return QuadraticModel(loss, grad, gram, **extra)
