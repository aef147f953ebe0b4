"""The DiffTune tuning loop: roll out, propagate sensitivities, step, project."""

from __future__ import annotations

import math
import random
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from .checks import check_model, check_tuner_inputs
from .controllers.base import Controller
from .diagnostics import ModelTrust, ModelTrustWarning, check_model_trust
from .loss import TrackingLoss
from .optim import (
    LeastSquaresOptimizer,
    ModelClosure,
    QuadraticModel,
    StepInfo,
    flatten_parameters,
    unflatten_parameters,
)
from .rollout import ClosedLoopTrajectory, DiscretePlant, Plant, rollout
from .run_options import RunOptions
from .sensitivity import LocalJacobians, Sensitivities, propagate_sensitivities
from .systems.base import IntegratedSystem, System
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


#: The fields of :class:`Sensitivities` a checkpoint keeps (the per-step sensitivities are dropped).
_SENSITIVITY_FIELDS = ("loss", "state_loss", "rmse", "grad", "gram", "diverged")
#: Optional fields a checkpoint keeps when present (older checkpoints lack them).
_OPTIONAL_SENSITIVITY_FIELDS = ("spectral_radius_max", "unstable_fraction", "unstable_growth", "factor", "qtr")

#: Default relative-step tolerance of :meth:`Tuner.run` (MINPACK's recommended √ε of float64).
XTOL = 1.49e-8
#: Default projected-gradient tolerance of :meth:`Tuner.run` (on MINPACK's cosine measure).
GTOL = 1e-8
#: Default number of consecutive collapsed or mispredicted steps that make a run "stalled".
STALL_ITERATIONS = 5
#: Default number of halvings of a step after which the closed loop diverges.
MAX_BACKTRACKS = 10
#: A step shorter than this (relative to θ) counts as collapsed even with ``xtol=0``.
_COLLAPSE_FLOOR = 1e-12
#: An actual reduction below this fraction of the predicted one counts as a misprediction.
_MISMATCH_RATIO = 0.1
#: What a step across the model's stability margin did (see :meth:`Tuner.run`).
_MARGIN_CROSSED = (
    "took the loop across the model's stability margin (the loss rose and the spectral radius of "
    "the closed-loop step Jacobians went above 1 along bounded states)"
)
#: Placeholder of a stall's cause until :meth:`Tuner._explain_stalls` has probed it.
_UNEXPLAINED = "<cause being probed>"
#: The tests a converged status names.
CONVERGENCE_TESTS = ("ftol", "xtol", "gtol")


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
    #: The test that ended the run: "ftol", "xtol", "gtol" (converged), a stall cause
    #: ("no_progress", "step_collapse", "model_mismatch", "stability_limit", ...), else ``None``.
    stop_test: str | None = None
    #: Per problem (each trial with per-trial gains, else one): its status, test and message.
    trial_status: list[str] = field(default_factory=list)
    trial_stop_test: list[str | None] = field(default_factory=list)
    trial_message: list[str] = field(default_factory=list)
    #: Trials frozen at their last good gains because every shortened step diverged.
    frozen_trials: int = 0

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


@dataclass(frozen=True)
class _RunSettings:
    """The tolerances and safeguards of one :meth:`Tuner.run` call, checked once."""

    rtol: float
    xtol: float
    gtol: float
    time_limit: float | None
    stall_iterations: int
    max_backtracks: int
    stop_on_rise: bool
    stability_margin: bool

    def __post_init__(self) -> None:
        for name in ("rtol", "xtol", "gtol"):
            value = getattr(self, name)
            if not (value >= 0 and value < math.inf):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.time_limit is not None and not self.time_limit >= 0:
            raise ValueError(f"time_limit must be None or >= 0 seconds, got {self.time_limit}")
        for name, least in (("stall_iterations", 1), ("max_backtracks", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")


@dataclass
class _StopContext:
    """The measures of one iteration that the per-problem stopping tests read (all ``(B,)`` or per-problem lists)."""

    where: str
    measures: dict
    step_rel: Tensor
    gn_rel: Tensor
    rel_actual: Tensor
    ratio: Tensor
    statuses: list
    tests: list
    messages: list
    settings: _RunSettings
    trust: ModelTrust | None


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
        self._propagate = propagate if propagate is not None else propagate_sensitivities  # sharded: distributed
        self.chunk_size = chunk_size
        self.check = check
        #: Trials, per-trial gains and compilation: the one source the Tuner and its rollout read.
        self.options = _run_options(options, compile, controller, x0, reference)
        self.jacobians = LocalJacobians(model, controller, compile=self.options.compile)
        #: How the optimizer steps: on the closure (a LeastSquaresOptimizer) or on ``.grad`` (any other).
        self._least_squares = isinstance(optimizer, LeastSquaresOptimizer)
        self._closure = _TunerClosure(self, _theta_order(controller, optimizer)) if self._least_squares else None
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
        # Per problem (each trial with per-trial gains, else one): status, test, message, frozen flag,
        # and the counts of consecutive collapsed and mispredicted steps.
        self._trial_status: list[str] = []
        self._trial_test: list[str | None] = []
        self._trial_message: list[str] = []
        self._frozen: list[bool] = []
        self._collapsed: list[int] = []
        self._mispredicted: list[int] = []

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
        if not self._trial_status:
            return torch.zeros(like.shape[0], dtype=torch.bool, device=like.device)
        return torch.tensor([s != "running" for s in self._trial_status], device=like.device)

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
        if "lr" in group:
            record["lr"] = float(group["lr"])
        if "momentum" in group:
            record["momentum"] = float(group["momentum"])
        return record

    def _predicted_reduction(self, evaluation: Evaluation, step: Tensor) -> Tensor | float:
        """``L − L̃(θ + s) = −(gᵀs + sᵀGs)`` of the quadratic model at ``evaluation``."""
        model = evaluation.sensitivities.quadratic_model(self.per_trial)
        value = -((model.grad * step).sum(-1) + model.curvature(step))
        return value if self.per_trial else float(value)

    def _unusable(self, evaluation: Evaluation) -> Tensor:
        """``(P,)``: the problems whose closed loop blew up at ``evaluation`` (one problem with shared gains)."""
        if evaluation.trajectory is not None:
            bad = ~torch.isfinite(self.loss(evaluation.trajectory))
        else:
            bad = evaluation.sensitivities.diverged
        return bad if self.per_trial else bad.any().reshape(1)

    def _hold(self, theta: Tensor, rows: Tensor) -> None:
        """Put the gains of the trials in ``rows (B,)`` back to ``theta``'s."""
        if rows.any():
            gains = self.controller.gains_vector()
            self.controller.set_gains_vector(torch.where(rows[:, None], theta, gains))

    def _stable_evaluation(self, previous: Evaluation, max_backtracks: int) -> tuple[Evaluation, Tensor, int]:
        """Evaluate the new gains, halving the step of every problem whose closed loop diverges.

        Returns the evaluation, the ``(P,)`` mask of problems that still diverge
        after ``max_backtracks`` halvings (or whose step is already zero) and the
        number of halvings made.
        """
        prev = previous.gains
        evaluation = self.evaluate(sensitivities=False)
        active = self._active_mask(prev.device)
        bad = self._unusable(evaluation) & active
        backtracks = 0
        while bad.any() and backtracks < max_backtracks:
            theta = self.controller.gains_vector()
            step = theta - prev
            moving = bad & (step != 0).reshape(bad.shape[0], -1).any(-1)
            if not moving.any():
                break
            half = prev + 0.5 * step
            if self.per_trial:
                half = torch.where(moving[:, None], half, theta)
            self.controller.set_gains_vector(half)
            evaluation = self.evaluate(sensitivities=False)
            backtracks += 1
            bad = self._unusable(evaluation) & active
        return evaluation, bad, backtracks

    def _broken_model(self, evaluation: Evaluation) -> Tensor:
        """``(P,)``: active problems whose rollout is finite but whose sensitivities are not."""
        sens_bad = evaluation.sensitivities.diverged
        if evaluation.trajectory is not None:
            sens_bad = sens_bad & torch.isfinite(self.loss(evaluation.trajectory))
        bad = sens_bad if self.per_trial else sens_bad.any().reshape(1)
        return bad & self._active_mask(bad.device)

    def _trust(self, sensitivities: Sensitivities) -> ModelTrust | None:
        return check_model_trust(sensitivities, exact_model=isinstance(self.model, IntegratedSystem))

    def _margin_backtracks(
        self, previous: Evaluation, backtracks: int, max_backtracks: int
    ) -> tuple[Evaluation, Tensor, int]:
        """Halve the steps that cross the model's stability margin (see :meth:`run`).

        Returns the evaluation (with sensitivities), the ``(P,)`` mask of problems
        still across the margin after the halvings, and the total halvings made.
        """
        before = self._trust(previous.sensitivities)
        current = self.evaluate()
        none = torch.zeros(len(self._trial_status), dtype=torch.bool, device=previous.gains.device)
        if before is None:
            return current, none, backtracks
        untrusted_before = self._problem_mask(before.untrusted)
        loss_before = self._problem_loss(previous.sensitivities.loss)
        active = self._active_mask(none.device)
        while True:
            trust = self._trust(current.sensitivities)
            if trust is None:
                return current, none, backtracks
            rose = ~(self._problem_loss(current.sensitivities.loss) <= loss_before)
            crossed = self._problem_mask(trust.untrusted) & ~untrusted_before & rose & active
            if not crossed.any() or backtracks >= max_backtracks:
                return current, crossed, backtracks
            theta = self.controller.gains_vector()
            half = previous.gains + 0.5 * (theta - previous.gains)
            if self.per_trial:
                half = torch.where(crossed[:, None], half, theta)
            self.controller.set_gains_vector(half)
            current = self.evaluate()
            backtracks += 1

    def _problem_mask(self, per_trial: Tensor) -> Tensor:
        """A ``(B,)`` trial mask as a ``(P,)`` problem mask (any trial, with shared gains)."""
        return per_trial if self.per_trial else per_trial.any().reshape(1)

    def _problem_loss(self, loss: Tensor) -> Tensor:
        return loss if self.per_trial else loss.sum().reshape(1)

    def _active_mask(self, device) -> Tensor:
        return torch.tensor([s == "running" for s in self._trial_status], dtype=torch.bool, device=device)

    def _reopen(self, num_problems: int) -> None:
        """(Re)start the per-problem stopping state; a problem frozen by divergence stays frozen."""
        if len(self._trial_status) != num_problems:
            self._trial_status = ["running"] * num_problems
            self._trial_test = [None] * num_problems
            self._trial_message = [""] * num_problems
            self._frozen = [False] * num_problems
        for b in range(num_problems):
            if not self._frozen[b]:
                self._trial_status[b], self._trial_test[b], self._trial_message[b] = "running", None, ""
        self._collapsed = [0] * num_problems
        self._mispredicted = [0] * num_problems

    def _settle(self, b: int, status: str, test: str | None, message: str) -> None:
        self._trial_status[b], self._trial_test[b], self._trial_message[b] = status, test, message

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

        A problem is one trial with per-trial gains (each tunes its own), else
        all trials together (their losses add up). After every update, with
        ``L`` the loss, ``g``, ``G`` the local model at the new gains θ and
        ``ε_GN = −½ G⁺ g`` its Gauss-Newton step (components on a bound that
        the gradient pushes outward left out: the *projected* model), a problem
        is

        - **converged** when a named test fires (MINPACK's tests, on this model):

          - ``"gtol"``: the projected gradient is orthogonal to the residuals,
            ``max_j |g_j| / (2 √(G_jj L)) ≤ gtol`` (the cosine between ``r`` and
            the columns of ``J``; a zero loss passes it);
          - ``"ftol"``: the loss fell by a relative ``(L_prev − L)/L_prev`` in
            ``[0, rtol)`` and the model agrees that little is left:
            ``¼ gᵀG⁺g / L < rtol`` (the fraction of the loss its minimum removes);
          - ``"xtol"``: the step taken and ``ε_GN`` are both at most
            ``xtol · (‖θ‖ + xtol)``;

        - **stalled** when it stops without such a test, with the cause and the
          likely fix in its message:

          - ``"no_progress"``: the loss fell by less than ``rtol`` while the
            model says more can go (the steps are too short, or the model's
            predictions failed: its gradients are wrong here), or the optimizer
            stopped moving (its own status) although no test confirms convergence;
          - ``"step_collapse"``: ``stall_iterations`` consecutive steps shorter
            than ``max(xtol, 1e-12) · ‖θ‖`` while ``ε_GN`` is not;
          - ``"model_mismatch"`` (least-squares optimizers): ``stall_iterations``
            consecutive steps whose actual reduction is below a tenth of the
            predicted one;
          - ``"stability_limit"``: every shortened step diverges (below);
          - ``"loss_rise"``: with ``stop_on_rise`` (and ``rtol > 0``), the loss
            rose: the literal rule of the DiffTune+ paper, "relative loss
            reduction below rtol", a rise included;
          - or the optimizer's own stall (its ``StepInfo.status == "stalled"``).

          An optimizer that reports its own convergence (``StepInfo.status ==
          "converged"``) is believed when the tuner's measures confirm its test at
          its tolerance (``gtol`` on the cosine, ``ftol`` on ``¼ gᵀG⁺g / L``,
          ``xtol`` on the step and on ``ε_GN``); otherwise the problem is
          ``"stalled"`` (``"no_progress"``), the message saying which measure disagrees.

        Stability-aware steps: a step after which the closed loop blows up is
        halved toward the previous gains up to ``max_backtracks`` times. If even
        the shortest step diverges, a trial with gains of its own is frozen at
        its last good gains (status ``"stalled"``, test ``"stability_limit"``;
        counted in :attr:`TuningResult.frozen_trials`) and the others go on;
        with shared gains the step is undone and the run stops, ``"stalled"``
        (``"diverged"`` when ``max_backtracks=0``, which ends a run at the first
        step into instability, as DiffTune does). Gains at which the loop
        diverges before the first step raise a ``ValueError``.

        The stability margin (``stability_margin=True``): a step that raises the
        loss *and* takes the model's closed loop from trusted to locally unstable
        along the new run (:func:`~difftune_torch.diagnostics.check_model_trust`:
        the spectral radius of the step Jacobians above 1, the sensitivities
        growing without bound, while the states stay below the divergence
        threshold) is treated as a step into instability: halved in the same
        way. With the plant's own step as the model this is the loop itself
        growing exponentially within the horizon (a run that "diverges slowly");
        a step that lowers the loss is never shortened for it, so a line search
        that tests its steps is unaffected.

        The run's status is ``"converged"`` when every problem converged,
        ``"stalled"`` when every problem stopped and one stalled,
        ``"max_iterations"`` when the budget ran out first, ``"time_limit"``
        when this call has spent ``time_limit`` seconds (checked before each
        update). Calling ``run`` again continues the run, from its last
        iterate and up to ``iterations`` in total, whatever its status (the
        tests start afresh; frozen trials stay frozen).

        Every iteration records the model-trust diagnostic (:func:`~difftune_torch.diagnostics.check_model_trust`:
        the largest spectral radius of the model's closed-loop step Jacobians, the fraction of samples above 1);
        a :class:`~difftune_torch.diagnostics.ModelTrustWarning` is issued (once per call) where the model is
        locally unstable along bounded states.

        ``callback(tuner, iteration)`` runs after every iteration, including the
        initial evaluation (iteration 0), once that iteration's status is settled,
        so a checkpoint taken there (:meth:`state_dict`) resumes exactly. A run
        restored with :meth:`load_state_dict` continues from its last iterate.
        """
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
        settings = _RunSettings(
            rtol, xtol, gtol, time_limit, stall_iterations, max_backtracks, stop_on_rise, stability_margin
        )
        started = call_started = time.perf_counter()
        warned = self._begin_run(iterations, callback)
        started = self._run_iterations(iterations, settings, callback, started, call_started, warned)
        if self.status == "running":
            self._finish_run(iterations)
        self._elapsed += time.perf_counter() - started
        return self.result()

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
            self._reopen(self._num_problems)
            warned = self._record_trust(self.initial_info, first, warned)
            if callback is not None:
                callback(self, 0)
        elif self.iteration < iterations or self.status == "running":
            num_problems = self._num_problems
            if self.status != "running" or len(self._trial_status) != num_problems:
                self._reopen(num_problems)
            self.status, self.message, self.stop_test = "running", "", None
        return warned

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
                f"no usable gradient (try experiment.model_step=plant, i.e. IntegratedSystem(system) as the "
                f"model, or a semi-implicit model step); gains: {self.controller.gains_dict()}"
            )
        if first.sensitivities.diverged.any():
            bad = torch.nonzero(first.sensitivities.diverged).flatten().tolist()
            raise ValueError(
                f"the closed loop diverges at the initial gains (trials {bad}); gains: {self.controller.gains_dict()}"
            )
        return first

    def _run_iterations(
        self,
        iterations: int,
        settings: _RunSettings,
        callback: Callable[[Tuner, int], None] | None,
        started: float,
        call_started: float,
        warned: bool,
    ) -> float:
        """The update loop of :meth:`run`, while the run is ``"running"``.

        Returns the ``perf_counter`` time up to which the elapsed time has been counted.
        """
        while self.status == "running":
            if self.iteration >= iterations:
                break
            time_limit = settings.time_limit
            if time_limit is not None and time.perf_counter() - call_started >= time_limit:
                self.status, self.stop_test = "time_limit", None
                self.message = (
                    f"stopped at iteration {self.iteration} after {time.perf_counter() - call_started:.3g} s "
                    f"(time_limit {time_limit:g} s)"
                )
                break
            previous = self._current if self._current is not None else self.evaluate()
            record = self._apply_step(previous)
            self.controller.project_()
            if self.per_trial:
                self._hold(previous.gains, ~self._active_mask(previous.gains.device))
            iteration = len(self.history)
            record["iteration"] = iteration
            taken = self._stable_step(
                previous, record, iteration, iterations, settings.max_backtracks, settings.stability_margin
            )
            if taken is None:
                break
            current, backtracks, newly_frozen = taken
            warned = self._accept_step(
                previous, current, record, backtracks, newly_frozen, iterations, settings, warned
            )
            if callback is not None:
                # After the status is settled, so that a checkpoint taken here resumes exactly.
                self._elapsed += time.perf_counter() - started
                started = time.perf_counter()
                callback(self, iteration)
        return started

    def _stable_step(
        self,
        previous: Evaluation,
        record: dict,
        iteration: int,
        iterations: int,
        max_backtracks: int,
        stability_margin: bool,
    ) -> tuple[Evaluation, int, list[int]] | None:
        """Evaluate the step just applied: halved, undone or frozen where the loop diverges (see :meth:`run`).

        Returns the evaluation at the gains taken, the number of halvings and the trials newly frozen; ``None``
        when the step was undone and the run stopped (shared gains).
        """
        _, failed, backtracks = self._stable_evaluation(previous, max_backtracks)
        margin = False
        if stability_margin and not failed.any():
            _, failed, backtracks = self._margin_backtracks(previous, backtracks, max_backtracks)
            margin = bool(failed.any())
        record["backtracks"] = backtracks
        if failed.any() and not self.per_trial:
            self._stop_at_stability_limit(previous, record, iteration, iterations, max_backtracks, backtracks, margin)
            return None
        newly_frozen = self._freeze_diverged(previous, failed, iteration, backtracks, margin)
        if newly_frozen:
            record["frozen"] = newly_frozen
        current = self.evaluate()
        broken = self._broken_model(current)
        if broken.any():  # the rollout is finite but the sensitivities overflowed: the model is unstable
            message = (
                f"iteration {iteration}: the loop stayed bounded but the sensitivities overflowed "
                f"(not finite): the model is unstable where the loop is not, so its gradients are "
                f"unusable; the step was undone (try experiment.model_step=plant or a semi-implicit "
                f"model step)"
            )
            if not self.per_trial:
                self.controller.set_gains_vector(previous.gains)
                self._cache = previous
                record["undone"] = True
                record["predicted_reduction"] = record.get("predicted_reduction") or 0.0
                self.step_info.append(record)
                self._settle(0, "stalled", "model_unstable", message)
                self._finish_run(iterations)
                return None
            self._hold(previous.gains, broken)
            for b in torch.nonzero(broken).flatten().tolist():
                self._frozen[b] = True
                self._settle(b, "stalled", "model_unstable", message)
            record.setdefault("frozen", []).extend(torch.nonzero(broken).flatten().tolist())
            newly_frozen = newly_frozen + torch.nonzero(broken).flatten().tolist()
            current = self.evaluate()
        return current, backtracks, newly_frozen

    def _stop_at_stability_limit(
        self,
        previous: Evaluation,
        record: dict,
        iteration: int,
        iterations: int,
        max_backtracks: int,
        backtracks: int,
        margin: bool,
    ) -> None:
        """Shared gains whose shortest step diverges: undo the step and stop the run at the stability limit."""
        rejected = self.controller.gains_dict()
        self.controller.set_gains_vector(previous.gains)
        self._cache = previous
        record["undone"] = True
        if record.get("predicted_reduction") is None:
            record["predicted_reduction"] = 0.0
        self.step_info.append(record)
        tried = "" if max_backtracks == 0 else f", and so did the step halved {backtracks} times"
        what = _MARGIN_CROSSED if margin else "the closed loop blew up"
        cause = f"iteration {iteration}: {what} with gains {rejected}{tried}; the step was undone and tuning stopped"
        if max_backtracks == 0:
            self._settle(0, "diverged", "stability_limit", cause)
        else:
            self._settle(
                0,
                "stalled",
                "stability_limit",
                f"{cause}: the loop is at a stability limit along the optimizer's direction",
            )
        self._finish_run(iterations)

    def _freeze_diverged(
        self, previous: Evaluation, failed: Tensor, iteration: int, backtracks: int, margin: bool
    ) -> list[int]:
        """Per-trial gains: freeze every trial that diverges at its shortest step; returns the trials frozen."""
        newly_frozen = []
        while failed.any():  # per-trial gains: freeze every trial that diverges at its shortest step
            rows = failed.clone()
            self._hold(previous.gains, rows)
            for b in torch.nonzero(rows).flatten().tolist():
                self._frozen[b] = True
                newly_frozen.append(b)
                self._settle(
                    b,
                    "stalled",
                    "stability_limit",
                    (
                        f"frozen at iteration {iteration - 1}'s gains: the step from there"
                        + (f" and each of its {backtracks} halvings" if backtracks else "")
                        + (f" {_MARGIN_CROSSED}" if margin else " made the closed loop diverge")
                        + " (the loop is at a stability limit)"
                    ),
                )
            evaluation = self.evaluate(sensitivities=False)
            failed = self._unusable(evaluation) & self._active_mask(failed.device)
        return newly_frozen

    def _accept_step(
        self,
        previous: Evaluation,
        current: Evaluation,
        record: dict,
        backtracks: int,
        newly_frozen: list[int],
        iterations: int,
        settings: _RunSettings,
        warned: bool,
    ) -> bool:
        """Record the step taken to ``current`` and run the stopping tests.

        Returns whether a model-trust warning has been issued in this call.
        """
        step = current.gains - previous.gains
        if backtracks or newly_frozen or record.get("predicted_reduction") is None:
            record["predicted_reduction"] = self._predicted_reduction(previous, step)
            if backtracks or newly_frozen:
                record["actual_reduction"] = None  # the optimizer's trial was not the step taken
        iterate = Iterate.of(current)
        if self.per_trial:  # a trial that blew up (frozen, re-simulated) keeps its last good values
            last = self.history[-1]
            bad = ~torch.isfinite(iterate.loss)
            iterate = Iterate(
                iterate.gains, torch.where(bad, last.loss, iterate.loss), torch.where(bad, last.rmse, iterate.rmse)
            )
        before = self.history[-1].loss if self.per_trial else self.history[-1].loss.sum().reshape(1)
        after = iterate.loss if self.per_trial else iterate.loss.sum().reshape(1)
        if record.get("actual_reduction") is None:
            record["actual_reduction"] = (before - after).clone() if self.per_trial else float(before - after)
        self.history.append(iterate)
        self._current = current
        trust = self._trust(current.sensitivities)
        warned = self._record_trust(record, current, warned, trust)
        self.step_info.append(record)
        self._stopping_tests(record, previous, current, before, after, settings, backtracks, trust)
        if "running" not in self._trial_status or len(self.history) - 1 >= iterations:
            self._finish_run(iterations)
        return warned

    def _record_trust(
        self, record: dict, evaluation: Evaluation, warned: bool, trust: ModelTrust | None = None
    ) -> bool:
        """Put the model-trust diagnostic of ``evaluation`` into ``record``; warn once per call."""
        if trust is None:
            trust = self._trust(evaluation.sensitivities)
        if trust is None:
            return warned
        radius, fraction = trust.spectral_radius_max, trust.unstable_fraction
        record["spectral_radius_max"] = radius.clone() if self.per_trial else float(radius.max())
        record["unstable_fraction"] = fraction.clone() if self.per_trial else float(fraction.max())
        record["model_trusted"] = trust.trusted
        if not trust.trusted and not warned:
            warnings.warn(f"iteration {len(self.history) - 1}: {trust.message}", ModelTrustWarning, stacklevel=3)
            return True
        return warned

    def _stopping_tests(
        self,
        record: dict,
        previous: Evaluation,
        current: Evaluation,
        before: Tensor,
        after: Tensor,
        settings: _RunSettings,
        backtracks: int,
        trust: ModelTrust | None,
    ) -> None:
        """Settle every active problem whose stopping test fires (see :meth:`run`)."""
        xtol = settings.xtol
        model = current.sensitivities.quadratic_model(self.per_trial)
        theta = current.gains.reshape(len(self._trial_status), -1)
        step = (current.gains - previous.gains).reshape(theta.shape)
        measures = _model_measures(model, theta, *self.controller.bounds())
        scale = (theta.norm(dim=-1) + xtol).clamp_min(torch.finfo(theta.dtype).tiny)
        step_rel = step.norm(dim=-1) / scale
        gn_rel = measures["gn_step"] / scale
        rel_actual = (before - after) / before.clamp_min(torch.finfo(before.dtype).tiny)
        predicted = _per_problem(record.get("predicted_reduction"), before)
        actual = _per_problem(record.get("actual_reduction"), before)
        ratio = torch.where(predicted > 0, actual / predicted, torch.full_like(predicted, math.nan))
        record["gain_ratio"] = ratio.clone() if self.per_trial else float(ratio[0])
        record["gradient_cosine"] = measures["cosine"].clone() if self.per_trial else float(measures["cosine"][0])
        record["model_reducible"] = measures["reducible"].clone() if self.per_trial else float(measures["reducible"][0])
        statuses = _per_problem_strings(record.get("status"), len(self._trial_status))
        tests = _per_problem_strings(record.get("stop_test"), len(self._trial_status))
        messages = _per_problem_strings(record.get("message"), len(self._trial_status))
        tests_at = _StopContext(
            where=f"iteration {record['iteration']}: ",
            measures=measures,
            step_rel=step_rel,
            gn_rel=gn_rel,
            rel_actual=rel_actual,
            ratio=ratio,
            statuses=statuses,
            tests=tests,
            messages=messages,
            settings=settings,
            trust=trust,
        )
        unexplained = [
            b
            for b, status in enumerate(self._trial_status)
            if status == "running" and not self._stop_problem(b, tests_at, backtracks)
        ]
        if unexplained:
            self._explain_stalls(current, unexplained, measures, theta)

    def _stop_problem(self, b: int, m: _StopContext, backtracks: int) -> bool:
        """Settle problem ``b`` if one of its stopping tests fires; ``False`` if it stalled for no cause found."""
        cause = self._cause(b, float(m.ratio[b]), m.trust, backtracks > 0)
        where, rtol, xtol, gtol = m.where, m.settings.rtol, m.settings.xtol, m.settings.gtol
        measures, rel_actual, step_rel, gn_rel = m.measures, m.rel_actual, m.step_rel, m.gn_rel
        statuses, tests, messages = m.statuses, m.tests, m.messages
        reducible = float(measures["reducible"][b])
        trust = m.trust
        untrusted = trust is not None and bool(trust.untrusted[b] if self.per_trial else trust.untrusted.any())
        if statuses[b] == "stalled":
            test = tests[b] or "no_progress"
            own = messages[b] or ""
            own = own.removeprefix(f"stalled ({test}): ")  # the optimizer's message may name its test too
            self._settle(
                b,
                "stalled",
                test,
                f"{where}the optimizer stalled ({test}): {own}" + (f"; {cause}" if cause else ""),
            )
        elif untrusted and (
            float(measures["cosine"][b]) <= gtol
            or (rtol > 0 and float(rel_actual[b]) < rtol)
            or (float(step_rel[b]) <= xtol and float(gn_rel[b]) <= xtol)
        ):
            self._settle(
                b,
                "stalled",
                "model_untrusted",
                (f"{where}a convergence test fired, but on a model that cannot be trusted here: {trust.message}"),
            )
        elif float(measures["cosine"][b]) <= gtol:
            self._settle(
                b,
                "converged",
                "gtol",
                (
                    f"{where}the projected gradient is orthogonal to the residuals "
                    f"(cosine {float(measures['cosine'][b]):.3g} <= gtol {gtol:g})"
                ),
            )
        elif rtol > 0 and 0 <= float(rel_actual[b]) < rtol:
            if reducible < rtol:
                self._settle(
                    b,
                    "converged",
                    "ftol",
                    (
                        f"{where}relative loss reduction {float(rel_actual[b]):.3g} below rtol {rtol:g}, and the "
                        f"local model can remove only {reducible:.3g} of the loss"
                    ),
                )
            else:
                self._settle(
                    b,
                    "stalled",
                    "no_progress",
                    (
                        f"{where}relative loss reduction {float(rel_actual[b]):.3g} below rtol {rtol:g} while the "
                        f"local model predicts it can remove {reducible:.3g} of the loss: {cause or _UNEXPLAINED}"
                    ),
                )
                return bool(cause)
        elif m.settings.stop_on_rise and rtol > 0 and float(rel_actual[b]) < 0:
            self._settle(
                b,
                "stalled",
                "loss_rise",
                (
                    f"{where}relative loss reduction {float(rel_actual[b]):.3g} below rtol {rtol:g}: "
                    f"the loss rose, and stop_on_rise stops there" + (f" ({cause})" if cause else "")
                ),
            )
        elif float(step_rel[b]) <= xtol and float(gn_rel[b]) <= xtol:
            self._settle(
                b,
                "converged",
                "xtol",
                (
                    f"{where}the step ({float(step_rel[b]):.3g} of |theta|) and the model's Gauss-Newton step "
                    f"({float(gn_rel[b]):.3g}) are below xtol {xtol:g}"
                ),
            )
        elif statuses[b] == "converged" and self._confirms(tests[b], measures, b, step_rel, gn_rel):
            self._settle(b, "converged", tests[b], f"{where}{messages[b]}")
        elif statuses[b] == "converged":
            self._settle(
                b,
                "stalled",
                "no_progress",
                (
                    f"{where}the optimizer stopped ({messages[b] or tests[b]}), but no convergence test confirms "
                    f"it: gradient cosine {float(measures['cosine'][b]):.3g} > gtol {gtol:g}, the local model "
                    f"predicts it can remove {reducible:.3g} of the loss: {cause or _UNEXPLAINED}"
                ),
            )
            return bool(cause)
        else:
            return self._stall_counters(b, m, cause)
        return True

    def _stall_counters(self, b: int, m: _StopContext, cause: str | None) -> bool:
        """Count collapsed and mispredicted steps of problem ``b``; settle it when either run reaches
        ``stall_iterations``. ``False`` if it stalled by collapse for no cause found."""
        floor = max(m.settings.xtol, _COLLAPSE_FLOOR)
        step_rel, ratio = float(m.step_rel[b]), float(m.ratio[b])
        collapsed = step_rel <= floor and not float(m.rel_actual[b]) > floor  # no step, no progress
        self._collapsed[b] = self._collapsed[b] + 1 if collapsed else 0
        mispredicted = self._least_squares and not ratio >= _MISMATCH_RATIO
        self._mispredicted[b] = self._mispredicted[b] + 1 if mispredicted else 0
        if self._collapsed[b] >= m.settings.stall_iterations:
            self._settle(
                b,
                "stalled",
                "step_collapse",
                (
                    f"{m.where}the last {self._collapsed[b]} steps were shorter than {floor:g} of |theta| while "
                    f"the model's Gauss-Newton step is {float(m.gn_rel[b]):.3g} of it: " + (cause or _UNEXPLAINED)
                ),
            )
            return bool(cause)
        if self._mispredicted[b] >= m.settings.stall_iterations:
            self._settle(
                b,
                "stalled",
                "model_mismatch",
                (
                    f"{m.where}for {self._mispredicted[b]} steps the loss fell by less than "
                    f"{_MISMATCH_RATIO:g} of the model's prediction (last ratio {ratio:.3g}): "
                    + (cause or "the model's gradients are wrong here: try experiment.model_step=plant")
                ),
            )
        return True

    def _confirms(self, test: str | None, measures: dict, b: int, step_rel: Tensor, gn_rel: Tensor) -> bool:
        """Whether the tuner's own measures confirm the optimizer's convergence test ``test``, at the
        optimizer's tolerance: ``gtol`` on the gradient cosine, ``ftol`` on the fraction of the loss the
        local model can still remove, ``xtol`` on both the step taken and the model's Gauss-Newton step
        (a line search that collapsed to a tiny step is not converged)."""
        tolerance = self.optimizer.defaults.get(test) if test in CONVERGENCE_TESTS else None
        if tolerance is None:
            return False
        if test == "gtol":
            return float(measures["cosine"][b]) <= tolerance
        if test == "ftol":
            return float(measures["reducible"][b]) <= tolerance
        return float(step_rel[b]) <= tolerance and float(gn_rel[b]) <= tolerance

    def _explain_stalls(self, current: Evaluation, problems: list[int], measures: dict, theta: Tensor) -> None:
        """Probe the loop a short way along the model's step for stalled ``problems`` with no cause seen yet.

        One rollout at ``θ + t ε_GN`` with ``‖t ε_GN‖ = 10⁻³ ‖θ‖`` (projected onto the bounds): if the loop
        diverges there or its loss rises, the gains sit at a stability limit (or a cliff of the loss) that the
        local quadratic model does not see; otherwise the optimizer's steps were too short.
        """
        direction = measures["step"]
        length = direction.norm(dim=-1, keepdim=True)
        scale = 1e-3 * theta.norm(dim=-1, keepdim=True) / length.clamp_min(torch.finfo(theta.dtype).tiny)
        rows = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
        rows[problems] = True
        rows &= length.squeeze(-1) > 0
        if not rows.any():
            return
        lower, upper = (b.to(theta) for b in self.controller.bounds())
        probe = torch.where(rows[:, None], torch.minimum(torch.maximum(theta + scale * direction, lower), upper), theta)
        gains = current.gains
        try:
            self.controller.set_gains_vector(probe.reshape(gains.shape))
            trajectory = self.simulate()
            self.num_rollouts += 1
            loss = self.loss(trajectory)
        finally:
            self.controller.set_gains_vector(gains)
            self._cache = current
        if not self.per_trial:
            loss = loss.sum().reshape(1)
        base = self.history[-1].loss if self.per_trial else self.history[-1].loss.sum().reshape(1)
        for b in problems:
            if not bool(rows[b]):
                continue
            if not bool(torch.isfinite(loss[b])):
                found = "a step of 1e-3 |theta| along the model's step makes the loop diverge"
            elif float(loss[b]) > float(base[b]):
                found = "a step of 1e-3 |theta| along the model's step raises the loss"
            else:
                found = ""
            if found:
                why = (
                    f"{found}: the gains sit at a stability limit of the loop (or a cliff of the loss) that the "
                    f"local model does not see"
                )
            else:
                why = (
                    "a step of 1e-3 |theta| along the model's step lowers the loss: the optimizer's steps are "
                    "too short (a larger learning rate, or a second-order method)"
                )
            self._trial_message[b] = self._trial_message[b].replace(_UNEXPLAINED, why)

    def _cause(self, b: int, ratio: float, trust: ModelTrust | None, backtracked: bool) -> str:
        """The likely cause of a stall of problem ``b`` and its fix, in a few words ('' when none is seen)."""
        if trust is not None and bool(trust.untrusted[b] if self.per_trial else trust.untrusted.any()):
            return trust.message
        if ratio < 0.25:  # the loss did not move as predicted (NaN: no prediction to judge by)
            return (
                f"the loss does not follow the local model (actual/predicted reduction {ratio:.3g}): the model's "
                "gradients are wrong here (try experiment.model_step=plant)"
            )
        if backtracked:
            return "the loop is at a stability limit: longer steps make it diverge"
        return ""

    def _finish_run(self, iterations: int) -> None:
        """Set the run's status, test and message from the problems'."""
        statuses = self._trial_status
        frozen = sum(self._frozen)
        single = len(statuses) == 1
        if all(s != "running" for s in statuses):
            if any(s == "diverged" for s in statuses):
                self.status = "diverged"
            elif all(s == "converged" for s in statuses):
                self.status = "converged"
            else:
                self.status = "stalled"
            stopped = [t for s, t in zip(statuses, self._trial_test) if s == self.status]
            self.stop_test = Counter(stopped).most_common(1)[0][0] if stopped else None
            if single:
                self.message = self._trial_message[0]
            else:
                first = next(m for s, m in zip(statuses, self._trial_message) if s == self.status)
                self.message = f"every trial stopped ({_census(statuses, self._trial_test)}); e.g. {first}"
        else:
            self.status, self.stop_test = "max_iterations", None
            self.message = f"reached {iterations} iterations"
            if not single and any(s != "running" for s in statuses):
                self.message += f"; trials that had stopped: {_census(statuses, self._trial_test, skip='running')}"
        if frozen and not single:
            self.message += f"; {frozen} trial(s) frozen at their last good gains"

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
                **{
                    name: getattr(sens, name).detach().clone()
                    for name in _OPTIONAL_SENSITIVITY_FIELDS
                    if getattr(sens, name) is not None
                },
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
            "initial_info": dict(self.initial_info),
            "status": self.status,
            "message": self.message,
            "stop_test": self.stop_test,
            "problems": {
                "status": list(self._trial_status),
                "test": list(self._trial_test),
                "message": list(self._trial_message),
                "frozen": list(self._frozen),
                "collapsed": list(self._collapsed),
                "mispredicted": list(self._mispredicted),
            },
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
        self.history = [
            Iterate(g.to(device), l.to(device), r.to(device))
            for g, l, r in zip(hist["gains"], hist["loss"], hist["rmse"])
        ]
        self._current = None
        self._cache = None
        current = state.get("current")
        if current is not None:
            sens = Sensitivities(
                **{name: current[name].to(device) for name in _SENSITIVITY_FIELDS},
                **{name: current[name].to(device) for name in _OPTIONAL_SENSITIVITY_FIELDS if name in current},
            )
            self._current = Evaluation(gains=current["gains"].to(device), trajectory=None, sensitivities=sens)
            self._cache = self._current
        self.step_info = list(state["step_info"])
        self.initial_info = dict(state.get("initial_info", {}))
        self.status = state["status"]
        self.message = state["message"]
        self.stop_test = state.get("stop_test")
        problems = state.get("problems")
        if problems is None:  # a checkpoint from before the per-problem stopping tests: start them afresh
            self._trial_status, self._trial_test, self._trial_message, self._frozen = [], [], [], []
            self._collapsed, self._mispredicted = [], []
            if self.history:
                count = self._num_problems
                self._reopen(count)
                if self.status != "running":
                    self._trial_status = [self.status] * count
        else:
            self._trial_status = list(problems["status"])
            self._trial_test = list(problems["test"])
            self._trial_message = list(problems["message"])
            self._frozen = list(problems["frozen"])
            self._collapsed = list(problems["collapsed"])
            self._mispredicted = list(problems["mispredicted"])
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
            stop_test=self.stop_test,
            trial_status=list(self._trial_status),
            trial_stop_test=list(self._trial_test),
            trial_message=list(self._trial_message),
            frozen_trials=sum(self._frozen),
        )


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


def _model_measures(model: QuadraticModel, theta: Tensor, lower: Tensor, upper: Tensor) -> dict[str, Tensor]:
    """The stopping measures of the projected local model, per problem ``(P,)``.

    Components on a bound that the gradient pushes outward are left out.
    ``cosine``: MINPACK's ``max_j |g_j| / (2 √(G_jj L))``; ``reducible``:
    ``¼ gᵀG⁺g / L``, the fraction of the loss the model's minimum removes (in
    ``[0, 1]`` for an exact Gauss-Newton model, ``‖P_J r‖² / ‖r‖²``);
    ``gn_step``: ``‖½ G⁺ g‖``. ``G⁺`` cuts eigenvalues below ``p ε λ_max``.
    """
    loss = model.loss.reshape(-1)
    grad = model.grad.reshape(loss.shape[0], -1)
    gram = model.gram.reshape(loss.shape[0], grad.shape[-1], grad.shape[-1])
    lower, upper = lower.to(grad), upper.to(grad)
    pinned = ((theta <= lower) & (grad > 0)) | ((theta >= upper) & (grad < 0))
    free = (~pinned).to(grad)
    g = grad * free
    G = gram * free[:, :, None] * free[:, None, :]
    diag = torch.diagonal(G, dim1=-2, dim2=-1).clamp_min(0)
    tiny = torch.finfo(grad.dtype).tiny
    denominator = 2.0 * torch.sqrt(diag * loss[:, None])
    cos = torch.where(
        denominator > 0,
        g.abs() / denominator.clamp_min(tiny),
        torch.where(g == 0, torch.zeros_like(g), torch.full_like(g, math.inf)),
    )
    cosine = torch.where(loss > 0, cos.amax(-1), torch.zeros_like(loss))
    eigenvalues, vectors = torch.linalg.eigh(G)
    cut = eigenvalues.amax(-1, keepdim=True).clamp_min(0) * grad.shape[-1] * torch.finfo(grad.dtype).eps
    inverse = torch.where(eigenvalues > cut, 1.0 / eigenvalues.clamp_min(tiny), torch.zeros_like(eigenvalues))
    projected = (vectors.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1)
    reducible = 0.25 * (projected * projected * inverse).sum(-1)
    reducible = torch.where(loss > 0, reducible / loss.clamp_min(tiny), torch.zeros_like(loss))
    step = -0.5 * (vectors @ (inverse * projected).unsqueeze(-1)).squeeze(-1) * free
    return {"cosine": cosine, "reducible": reducible, "gn_step": step.norm(dim=-1), "step": step}


def _per_problem(value, like: Tensor) -> Tensor:
    """A record entry (``None``, a float or a ``(P,)`` tensor) as a ``(P,)`` tensor like ``like`` (NaN for None)."""
    if value is None:
        return torch.full_like(like, math.nan)
    if isinstance(value, Tensor):
        return value.detach().to(like).reshape(like.shape)
    return torch.full_like(like, float(value))


def _per_problem_strings(value, count: int) -> list:
    """A record's status-like entry (``None``, a string or a tuple of ``count`` strings) as a list."""
    if value is None or isinstance(value, str):
        return [value] * count
    values = list(value)
    return values if len(values) == count else [None] * count


def _census(statuses: list[str], tests: list, skip: str | None = None) -> str:
    """``"3 converged (ftol 2, gtol 1), 1 stalled (stability_limit 1)"``."""
    parts = []
    for status in ("converged", "stalled", "diverged", "running"):
        if status == skip:
            continue
        which = [t for s, t in zip(statuses, tests) if s == status]
        if which:
            detail = ", ".join(f"{t} {n}" for t, n in Counter(which).most_common() if t is not None)
            parts.append(f"{len(which)} {status}" + (f" ({detail})" if detail else ""))
    return ", ".join(parts)
