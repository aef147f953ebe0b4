"""The base class of the least-squares optimizers (private module).

Public names are re-exported from :mod:`difftune_torch.optim`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import _linalg as la
from ._bounds import pinned_step, project
from ._closure import ModelClosure
from ._evaluation import ClosureEvaluator, _check_robust, _check_weights
from ._flat import flatten_parameters, unflatten_parameters
from ._jacobian import JacobianOperator
from ._state import RESUME_CLEARED, cast_loaded
from ._stop_tests import StopTests, _Trials
from ._stopping import (
    ACCEPTED,
    CONVERGED,
    DECISIONS,
    REJECTED,
    STALL_CAUSES,
    Tolerances,
    code_of,
    is_converged,
)
from .quadratic_model import QuadraticModel

_BOUND_KEYS = ("lower", "upper")
_GLOBAL_EXEMPT = ("lower", "upper", "lr")
#: how a step meets the bounds (the ``projection`` option of every leaf)
PROJECTIONS = ("pinned", "clip")

#: what :meth:`LeastSquaresOptimizer.step` accepts: a plain callable (the full evaluation everywhere)
#: or a :class:`ModelClosure` (the full evaluation and the loss alone as two methods)
Closure = Callable[[], "Tensor | QuadraticModel | tuple[Tensor, ...]"] | ModelClosure


@dataclass
class StepInfo:
    """What the last :meth:`LeastSquaresOptimizer.step` did, for logging.

    Unbatched: Python scalars (``float``/``bool``/``str``/``int``).  Batched over
    ``B`` problems: tensors of shape ``(B,)`` (``decision``, ``status``,
    ``stop_test`` and ``message`` are tuples of ``B`` entries).  ``step_length``
    is the line-search length α (LS, BFGS) and ``damping`` the damping μ used
    for the step (LM variants); both are ``None`` for methods that have no such
    quantity.  ``actual_reduction`` is ``None`` when the method did not evaluate
    the loss at the new point (the paper variants GN, LM, BFGS and LS with
    ``safeguard=False``); in the batched case the entries of problems that were
    not evaluated are NaN.

    ``status`` is ``"running"``, ``"converged"`` (``stop_test`` names the test
    that fired: ``"ftol"``, ``"xtol"`` or ``"gtol"``) or ``"stalled"``
    (``stop_test`` names the cause: ``"step_collapse"``, ``"curvature"``,
    ``"no_progress"``, ``"zero_step"``, ``"flat"`` or ``"degenerate"``); ``message`` says it in one
    sentence.
    """

    loss: Any  #: loss at the start point
    step_norm: Any  #: ‖θ_new − θ_old‖₂ of the step actually taken (0 if none)
    step_length: Any  #: α (LS / BFGS), else None
    damping: Any  #: μ used for the final trial (LM variants), else None
    predicted_reduction: Any  #: L − L̃(θ + ε) of the final (taken or rejected) step
    actual_reduction: Any  #: L(θ) − L(θ + ε) of the final trial, None if not evaluated
    accepted: Any  #: whether the parameters moved
    decision: Any  #: "accepted", "rejected" or "converged"
    n_evals: int  #: closure calls made by this step
    n_steps: int  #: steps taken so far (calls of step())
    n_accepted: Any  #: accepted steps so far
    n_rejected: Any  #: rejected steps so far
    status: Any = "running"  #: "running", "converged" or "stalled" (a tuple of B strings when batched)
    stop_test: Any = None  #: the test that fired: "ftol", "xtol", "gtol" (converged) or a stall cause, else None
    message: Any = ""  #: one sentence saying what happened (a tuple of B strings when batched)


def _check_bound(value: Any, name: str) -> Any:
    if isinstance(value, Tensor):
        if value.is_complex() or torch.isnan(value).any():
            raise ValueError(f"'{name}' must be real and not NaN")
        return value.detach()
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"'{name}' must be a number or a tensor, got {value!r}") from None
    if math.isnan(value):
        raise ValueError(f"'{name}' must not be NaN")
    return value


def _check_tolerance(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"'{name}' must be a number, got {value!r}") from None
    if not (math.isfinite(v) and 0.0 <= v < 1.0):
        raise ValueError(f"'{name}' must be in [0, 1) (0 switches the test off), got {value!r}")
    return v


def _check_lr(value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(
            f"'lr' (the factor the step of a group is scaled by) must be a number, got {value!r}"
        ) from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(
            f"'lr' (the factor the step of a group is scaled by) must be positive and finite, got {value!r}"
        )
    return v


class LeastSquaresOptimizer(Optimizer):
    r"""Base class of the optimizers that minimise a least-squares loss ``L(θ) = ‖r(θ)‖²``.

    All parameters of all ``param_groups`` that require a gradient are
    flattened, in order, into one vector θ (one per problem when the closure
    returns a batched :class:`QuadraticModel`) by :func:`flatten_parameters`
    (:meth:`flat_parameters` lists them in that order); parameters with
    ``requires_grad=False`` are skipped, as :class:`torch.optim.LBFGS` does.
    :meth:`step` evaluates the closure at the current θ, builds the local model
    ``L̃(θ+ε) = L + gᵀε + εᵀGε``, asks the leaf's :meth:`compute_step` for a
    step, scales each group's part of it by the group's ``lr`` (default 1, so
    that learning-rate schedulers work), projects it onto the bounds and, for
    methods that test their steps, evaluates the closure at the trial point(s)
    and lets :meth:`judge` accept or reject.

    **The closure** may return

    * a residual tensor ``r`` (1-D), or a tuple of residual blocks (each
      flattened, then concatenated), differentiable with respect to the
      parameters.  The optimizer builds the square-root model itself: ``J =
      ∂r/∂θ`` by vectorised autograd, ``g = 2Jᵀr`` and ``factor = J``,
      ``qtr = r``; ``G = JᵀJ`` is never formed unless a hook reads
      ``model.gram``.  When ``J`` would have more than :attr:`jacobian_limit`
      entries it is not formed either: the model then carries a matrix-free
      operator (products ``Jv`` and ``Jᵀu`` by autograd on the residual's graph)
      and the solvers use conjugate gradients (CGLS).  Unbatched only.
    * a :class:`QuadraticModel` (no autograd graph needed), with ``gram`` and/or
      the square-root ``factor``/``qtr``.  ``loss = +inf`` marks a point that
      could not be evaluated.

    At a trial point, and in a step taken after every problem has stopped, only
    the loss is read.  A plain callable is called there as everywhere else and
    the loss is taken from what it returns.  A :class:`ModelClosure` names the two
    evaluations: :meth:`ModelClosure.model` is called at the start point of a step
    (it returns one of the above) and :meth:`ModelClosure.loss` wherever only the
    loss is read (a tensor of shape ``()``, or ``(B,)`` for a batched model; any
    other shape is a ``ValueError`` naming the method).  The optimizer writes the
    parameters through ``.data`` and only when their values change, so a closure
    may memoise: a residual it computed at a trial point may be returned, graph
    and all, at the next step's first evaluation.

    **Residual options** (residual closures only): ``weights`` (a tensor of
    per-residual weights ``w ≥ 0``, or a tuple of them, one per block; the loss
    becomes ``Σ wᵢ rᵢ²``) and ``robust`` (``"huber"``, ``"soft_l1"``,
    ``"cauchy"``, ``"linear"`` or a :class:`~difftune_torch.optim.robust.RobustLoss`):
    the loss becomes ``Σ s² ρ((r̂ᵢ/s)²)`` of the weighted residuals ``r̂ = √w r``,
    and the model its iteratively reweighted one (``r̃ = √ρ' r̂``, ``J̃ = √ρ' Ĵ``,
    exact gradient ``2J̃ᵀr̃``, Gram ``J̃ᵀJ̃``).  A :class:`ModelClosure` whose
    ``model()`` returns residuals is refused with either option (its ``loss()``
    returns the loss, to which they cannot be applied).

    **Stopping tests** (MINPACK / scipy ``least_squares`` style; 0 switches a test off):

    * ``gtol``: at the start of a step, ``maxⱼ |(Pg)ⱼ| / (2 ‖r‖ ‖Jⱼ‖) ≤ gtol``, the
      largest cosine between the residual and a column of ``J`` (``‖Jⱼ‖² =
      Gⱼⱼ``, ``‖r‖² = L``), with ``P`` removing the pinned components; a zero
      loss or a zero projected gradient also passes (an optimum on a bound, where
      the gradient only pushes components against it, is ``gtol``).  Matrix-free,
      where the column norms are not known, only an exactly zero projected gradient passes.
    * ``ftol``: after a step that did not raise the loss, ``actual ≤ ftol·L``,
      ``predicted ≤ ftol·L`` (relative reductions), ``actual ≥ predicted/4``
      (the model agreed), and the reduction the model predicts for its full
      Gauss-Newton step is ``≤ ftol·L`` too (a step kept short by the damping
      is no convergence).  For methods that do not
      evaluate their trial points the actual reduction is known at the next
      step's evaluation, which then takes no step.
    * ``xtol``: after a step that moved θ and did not raise the loss,
      ``‖Ds‖ ≤ xtol · (xtol + ‖Dθ‖)`` with ``D = diag(‖Jⱼ‖)`` (MINPACK's
      scaling, 1 for a vanishing column or a matrix-free model), and the
      model's Gauss-Newton step (pinned components removed) is that short too,
      so that a step cut short by the damping or a line search is not taken for
      convergence.  For methods that
      do not evaluate their trial points it is judged at the next evaluation.
    * ``roundoff``: a step that would stall (below) where the model's Gauss-Newton
      step (pinned components removed, not zero) predicts a reduction below
      :data:`~difftune_torch.optim._stopping.ROUNDOFF_ULPS` ulps of the loss: the
      loss is at its round-off floor, no step can lower it measurably.

    A test that fires sets ``StepInfo.status = "converged"``; the tests, their
    codes and messages are one table (:mod:`difftune_torch.optim._stopping`).  The optimizer
    reports ``"stalled"`` when it cannot go on: every trial of a step was
    rejected and the last one was shorter than ``max(xtol, eps)·(max(xtol, eps)
    + ‖θ‖)`` (``"step_collapse"``), :attr:`stall_after` steps in a row had every
    trial rejected (``"no_progress"``), the step is zero (from the update rule,
    or after the projection onto the bounds) although the projected gradient
    is not zero (``"zero_step"``), the Jacobian (and so the gradient) is zero
    everywhere at a non-zero loss (``"flat"``, checked before ``gtol``), or a leaf says so
    (:meth:`mark_stalled`, e.g. BFGS on ``sᵀy ≤ 0``: ``"curvature"``).  A
    convergence test (``gtol``, ``ftol``, ``xtol``) that fires where ``J`` has a
    lower pseudo-rank than at the problem's first step (the cut-off of
    :func:`solve_least_squares`) while ``L > eps²·L₀`` (the residual is not at
    round-off of the start's) reports ``"stalled"`` (``"degenerate"``) instead:
    there the model has degenerated (parameters running off to an asymptote, an
    exponential that underflowed) and no minimum is attained.  With
    :attr:`short_step_stall` (GaussNewton's line search), :attr:`stall_after`
    accepted steps in a row no longer than the ``step_collapse`` radius (in the
    ``xtol`` metric ``‖D·‖``) while ``xtol`` did not fire also end as
    ``"step_collapse"``, the message saying so.  Where the model marks a problem
    untrusted (:attr:`QuadraticModel.untrusted`: its sensitivities describe a locally
    unstable model, not the loss), a convergence or a stall there is reported as
    ``"stalled"`` (``"model_untrusted"``).  Once a
    problem has converged or stalled, further :meth:`step` calls do not move
    its θ; when every problem has stopped a step costs one loss-only evaluation
    (and no Jacobian).  :meth:`resume` clears the stop.

    Bounds: every group may set ``lower`` and ``upper`` (default ∓inf), a
    number or a tensor broadcastable to each parameter of the group.  After
    every step θ lies in the box.  Components sitting on a bound whose
    gradient pushes outward (``θᵢ ≤ lowerᵢ`` and ``gᵢ > 0``, or ``θᵢ ≥ upperᵢ``
    and ``gᵢ < 0``) are *pinned*: they are removed from the model (their entry
    of ``g``, row and column of ``G`` and column of the factor are zeroed)
    before the step is computed, and their step entry is zeroed after.
    :meth:`compute_step` runs once per trial: if its step pushes further
    components on a bound outward, those are zeroed in it, the rest of the step
    is rescaled to the model's minimiser along it (at most its own length), and
    they are pinned for the later trials of the step and, while they stay on
    that bound and the model's gradient at the new point pushes them outward,
    for the later steps; the step is
    then projected, ``θ ← clamp(θ + ε, lower, upper)``; if projecting bends
    the step so much that the model predicts a *rise*, the largest feasible
    fraction of ``ε`` is taken instead.
    With the option ``projection="clip"`` neither happens: the step comes from
    the whole model (full ``g`` and ``G``) and is clipped,
    ``θ ← clamp(θ + ε, lower, upper)``, the plain projection ``P_Θ`` of the
    DiffTune+ paper (its steps then may make no progress on a bound).

    Subclass: override :meth:`compute_step` (and, for methods with an
    acceptance test, set ``evaluates_trials`` and override :meth:`judge`).
    All per-problem quantities are tensors with a leading dimension ``B``
    (``B = 1`` unbatched).  Persistent state goes into the ``state`` dict that
    the hooks receive (it is ``self.state`` of the first parameter, so
    ``state_dict()``/``load_state_dict()`` round-trip it).  Keys
    ``"step_length"`` and ``"damping"`` in it, if present, are reported by
    :meth:`last_step_info`; ``state["step"]`` holds the step of the current
    trial when :meth:`judge` runs.  The model the hooks get offers
    :meth:`QuadraticModel.curvature`, :meth:`QuadraticModel.gram_diagonal` and
    the solvers :func:`difftune_torch.optim.solve_least_squares` and
    :func:`difftune_torch.optim.solve_damped`.
    """

    #: whether the step is tested by evaluating the closure at the trial point
    evaluates_trials: bool = False
    #: trial evaluations per step at most (methods with an acceptance test)
    max_trials: int = 1
    #: residual closures: entries of J above which the solves are matrix-free (CGLS on jvp/vjp)
    jacobian_limit: int = 2**24
    #: consecutive steps with every trial rejected after which the optimizer reports "stalled"
    stall_after: int = 3
    #: methods that evaluate their trials: also stall ("step_collapse") after ``stall_after`` accepted steps in
    #: a row that were shorter than the collapse radius (scaled by J's column norms) while xtol did not fire
    short_step_stall: bool = False

    def __init__(
        self,
        params: Iterable,
        defaults: dict[str, Any],
        *,
        ftol: float = 1e-8,
        xtol: float = 1e-8,
        gtol: float = 1e-8,
        robust: Any = None,
        weights: Any = None,
        projection: str = "pinned",
    ):
        if type(self).compute_step is LeastSquaresOptimizer.compute_step:
            raise TypeError(f"{type(self).__name__} must override compute_step(model, state) with its update rule")
        defaults = dict(defaults)
        defaults.setdefault("lower", -math.inf)
        defaults.setdefault("upper", math.inf)
        defaults.setdefault("lr", 1.0)
        defaults.setdefault("projection", projection)
        if defaults["projection"] not in PROJECTIONS:
            raise ValueError(f"'projection' must be one of {PROJECTIONS}, got {defaults['projection']!r}")
        for key in _BOUND_KEYS:
            defaults[key] = _check_bound(defaults[key], key)
        defaults["lr"] = _check_lr(defaults["lr"])
        defaults["ftol"] = _check_tolerance(ftol, "ftol")
        defaults["xtol"] = _check_tolerance(xtol, "xtol")
        defaults["gtol"] = _check_tolerance(gtol, "gtol")
        self._method_options = tuple(k for k in defaults if k not in _GLOBAL_EXEMPT)
        self._written: Tensor | None = None
        self.robust = _check_robust(robust)
        self.weights = _check_weights(weights)
        super().__init__(params, defaults)

    # ------------------------------------------------------------------ groups
    def add_param_group(self, param_group: dict[str, Any]) -> None:
        if not isinstance(param_group, dict):
            raise TypeError("a param group must be a dict")
        for key in self._method_options:
            if key in param_group and param_group[key] != self.defaults[key]:
                raise ValueError(
                    f"option '{key}' is global to {type(self).__name__} (all groups form one "
                    f"problem): set it in the constructor, not per group"
                )
        group = dict(param_group)
        for key in _BOUND_KEYS:
            if key in group:
                group[key] = _check_bound(group[key], key)
        if "lr" in group:
            group["lr"] = _check_lr(group["lr"])
        super().add_param_group(group)
        group = self.param_groups[-1]
        for p in group["params"]:
            if not p.is_floating_point():
                raise ValueError(f"parameters must be floating point, got one of dtype {p.dtype}")
            lo, up = self._broadcast_bound(group["lower"], p), self._broadcast_bound(group["upper"], p)
            if (lo > up).any():
                raise ValueError("'lower' must not exceed 'upper'")
        self._check_params()

    @staticmethod
    def _broadcast_bound(bound: Any, p: Tensor) -> Tensor:
        b = torch.as_tensor(bound, dtype=p.dtype, device=p.device)
        try:
            return torch.broadcast_to(b, p.shape)
        except RuntimeError:
            raise ValueError(
                f"bound of shape {tuple(b.shape)} does not broadcast to a parameter of shape {tuple(p.shape)}"
            ) from None

    def _check_params(self) -> None:
        params = self._params()
        kinds = {(p.dtype, p.device) for p in params}
        if len(kinds) > 1:
            found = ", ".join(sorted(f"{d} on {dev}" for d, dev in kinds))
            raise ValueError(
                f"{type(self).__name__}: all parameters form one vector θ and must share one dtype and device, "
                f"got {found}; convert them first (e.g. module.double() or module.to(device))"
            )

    def _params(self) -> list[Tensor]:
        """The parameters that make up θ: those of every group that require a gradient."""
        return [p for g in self.param_groups for p in g["params"] if p.requires_grad]

    def flat_parameters(self) -> list[Tensor]:
        """The parameters θ is made of, in the order :func:`flatten_parameters` concatenates them:
        every group's, in ``param_groups`` order, skipping those with ``requires_grad=False``.

        A closure returning a :class:`QuadraticModel` must give ``grad`` (and ``gram``, ``factor``)
        in this order."""
        return self._params()

    def _active_params(self) -> list[Tensor]:
        params = self._params()
        if not params:
            raise ValueError(
                f"{type(self).__name__}: no parameter requires a gradient (all are frozen with "
                "requires_grad=False): there is nothing to optimise"
            )
        self._check_params()
        return params

    @property
    def _evaluator(self) -> ClosureEvaluator:
        return ClosureEvaluator(self)

    @property
    def _stops(self) -> StopTests:
        return StopTests(self)

    def _n_params(self, batched: bool, batch: int) -> int:
        if batched:
            return sum(p.numel() // batch for p in self._params())
        return sum(p.numel() for p in self._params())

    def _check_batch(self, batch: int) -> None:
        for p in self._params():
            if p.ndim == 0 or p.shape[0] != batch:
                raise ValueError(
                    f"batched QuadraticModel with B={batch} needs every parameter to have leading "
                    f"dimension {batch}, got a parameter of shape {tuple(p.shape)}"
                )

    def _flatten(self, tensors: list[Tensor], batched: bool, batch: int) -> Tensor:
        """θ-shaped ``(B, p)`` (``B = 1`` unbatched) from one tensor per parameter."""
        if batched:
            return flatten_parameters(tensors, (batch,))
        return flatten_parameters(tensors).unsqueeze(0)

    def _gather(self, batched: bool, batch: int) -> Tensor:
        return self._flatten([p.detach() for p in self._params()], batched, batch).clone()

    def _per_group(self, key: str, batched: bool, batch: int) -> tuple[Tensor, ...]:
        out = []
        for g in self.param_groups:
            for p in g["params"]:
                if p.requires_grad:
                    out.append(self._broadcast_bound(g[key], p))
        return self._flatten(out, batched, batch)

    def _bounds(self, batched: bool, batch: int) -> tuple[Tensor, Tensor]:
        return self._per_group("lower", batched, batch), self._per_group("upper", batched, batch)

    @torch.no_grad()
    def _scatter(self, theta: Tensor, batched: bool, batch: int) -> None:
        """Write θ into the parameters through ``.data`` (no version bump: a graph the closure cached at
        these values stays usable), skipping the write when the values are already there."""
        if self._written is not None and self._written.shape == theta.shape and torch.equal(self._written, theta):
            return
        params = self._params()
        if batched:
            pieces = unflatten_parameters(theta, [p.shape[1:] for p in params])
        else:
            pieces = unflatten_parameters(theta[0], [p.shape for p in params])
        for p, piece in zip(params, pieces):
            p.data.copy_(piece)
        self._written = theta.clone()

    # ---------------------------------------------------------------- state
    def _state(self, batch: int, p: int, ref: Tensor) -> dict:
        st = self.state[self._params()[0]]
        if "batch" in st and st["batch"] != batch:
            raise ValueError(f"the optimizer state is for B={st['batch']} problems, the closure returned B={batch}")
        if "batch" not in st:
            st["batch"] = batch
            st["n_steps"] = 0
            st["n_accepted"] = torch.zeros(batch, dtype=torch.long, device=ref.device)
            st["n_rejected"] = torch.zeros(batch, dtype=torch.long, device=ref.device)
        if "stop_code" not in st:
            st["stop_code"] = torch.zeros(batch, dtype=torch.long, device=ref.device)
            st["n_failed"] = torch.zeros(batch, dtype=torch.long, device=ref.device)
        return st

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        for st in self.state.values():
            cast_loaded(st)

    def mark_stalled(self, state: dict, mask: Tensor, cause: str) -> None:
        """Stop the problems in ``mask`` ``(B,)`` with status "stalled" and stop test ``cause``
        (one of the stall causes of :data:`STOP_TESTS`); for leaves whose update rule breaks down."""
        if cause not in STALL_CAUSES:
            raise ValueError(f"'{cause}' is not a stall cause; use one of {STALL_CAUSES}")
        code = code_of(cause)
        state["stop_code"] = torch.where(
            mask & (state["stop_code"] == 0), torch.full_like(state["stop_code"], code), state["stop_code"]
        )

    def resume(self) -> None:
        """Clear every problem's converged/stalled flag, so that :meth:`step` moves θ again."""
        for st in self.state.values():
            if "stop_code" in st:
                st["stop_code"] = torch.zeros_like(st["stop_code"])
                st["n_failed"] = torch.zeros_like(st["n_failed"])
                for key in RESUME_CLEARED:
                    st.pop(key, None)
            if "terminated" in st:
                st["terminated"] = torch.zeros_like(st["terminated"])

    # ------------------------------------------------------------------ hooks
    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        """Called once per step with the unmasked model at the current θ ``(B, p)``,
        before the first :meth:`compute_step`.  Default: nothing."""

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        """Return the step ε ``(B, p)`` for the (batched, pinned-masked) model.

        Every leaf overrides this (checked in ``__init__``); it is the one method a new
        update rule has to write.  It runs once per trial."""
        return torch.zeros_like(model.grad)

    def judge(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        """Decide on trial points; return the accepted mask ``(B,)``.

        ``predicted``/``actual`` are the predicted and actual reductions ``(B,)``
        (``actual = -inf`` where the trial loss is inf or NaN); only entries in
        ``pending`` matter.  ``state["step"]`` is the projected step ``(B, p)`` of
        this trial.  Update the state (damping, step length, radius) of the
        rejected problems here so the next :meth:`compute_step` differs.
        Default: accept any finite, non-increasing step.
        """
        return pending & torch.isfinite(actual) & (actual >= 0)

    def finish(self, state: dict, decision: Tensor) -> None:
        """Called at the end of every step with the decision codes ``(B,)``.  Default: nothing."""

    # ------------------------------------------------------------------ step
    def step(self, closure: Closure | None = None) -> Tensor:  # type: ignore[override]
        """Perform one step; returns the loss at the start point (shape ``()`` or ``(B,)``)."""
        if closure is None:
            raise ValueError(f"{type(self).__name__}.step needs a closure")
        ref = self._active_params()[0]
        self._written = None
        st0 = self.state.get(ref, {})
        if "stop_code" in st0 and bool((st0["stop_code"] != 0).all()):
            return self._stopped_step(closure, st0)
        ev = self._evaluator.evaluate(closure)
        model, batched = ev.model, ev.batched
        batch = model.loss.shape[0]
        self._evaluator.check_current(model, batched)
        theta0 = self._gather(batched, batch)
        self._written = theta0.clone()
        lower, upper = self._bounds(batched, batch)
        lr = self._per_group("lr", batched, batch)
        p = theta0.shape[1]
        st = self._state(batch, p, ref)
        g = model.grad
        code = self._stops.previous_step(st, model)

        self.prepare(model, theta0, st)
        code = torch.where((code == 0) & (st["stop_code"] != 0), st["stop_code"], code)
        pinned = ((theta0 <= lower) & (g > 0)) | ((theta0 >= upper) & (g < 0))
        code = self._stops.before_step(st, model, code, pinned)
        stopped_before = code != 0
        st["stop_code"] = code

        trials = self._run_trials(closure, model, st, theta0, lower, upper, pinned, lr, batched, stopped_before)
        step_norm = (trials.theta - theta0).norm(dim=-1)
        code = self._stops.after_step(st, model, code, theta0, trials, ~stopped_before, batched)

        decision = torch.full((batch,), REJECTED, dtype=torch.long, device=g.device)
        decision[trials.accepted] = ACCEPTED
        converged_before = stopped_before & is_converged(code)
        decision[converged_before] = CONVERGED
        predicted = torch.where(stopped_before, torch.zeros_like(trials.predicted), trials.predicted)
        self.finish(st, decision)
        self._record(
            st,
            model.loss,
            step_norm,
            trials.length,
            trials.damping,
            predicted,
            trials.actual,
            decision,
            trials.n_evals,
            batched,
        )
        return model.loss.clone() if batched else model.loss[0].clone()

    def _run_trials(
        self,
        closure: Closure,
        model: QuadraticModel,
        st: dict,
        theta0: Tensor,
        lower: Tensor,
        upper: Tensor,
        pinned: Tensor,
        lr: Tensor,
        batched: bool,
        stopped_before: Tensor,
    ) -> _Trials:
        """Compute, evaluate and judge trial steps for the problems not stopped before the step, at most
        ``max_trials`` of them (one unless the method evaluates its trials); leaves the parameters at the
        resulting point and returns what the trials did."""
        g = model.grad
        dev = g.device
        batch = model.loss.shape[0]
        nan = torch.full((batch,), math.nan, dtype=g.dtype, device=dev)
        pending = ~stopped_before
        theta = theta0.clone()
        accepted = torch.zeros(batch, dtype=torch.bool, device=dev)
        zero_step = torch.zeros_like(accepted)
        predicted = torch.zeros_like(nan)
        actual = nan.clone()
        length = nan.clone()
        damping = st["damping"].to(g.dtype).clone() if "damping" in st else nan.clone()
        last_step = torch.zeros_like(theta0)
        n_evals = 1
        n_trials = self.max_trials if self.evaluates_trials else 1
        masked_models: dict[bytes, QuadraticModel] = {}
        for k in range(n_trials):
            if not pending.any():
                break
            s, pinned = self._projected_trial_step(model, masked_models, st, theta0, lower, upper, pinned, lr, batched)
            pred = la.reduction(model, s)
            predicted = torch.where(pending, pred, predicted)
            if "step_length" in st:
                length = torch.where(pending, st["step_length"].to(g.dtype), length)
            if "damping" in st:
                damping = torch.where(pending, st["damping"].to(g.dtype), damping)
            zero = (s == 0).all(-1)
            # a zero first step: the rule gives none; a zero step after rejected trials: it shrank to nothing
            zero_step |= pending & zero & (k == 0)
            last_step = torch.where(pending[:, None], s, last_step)
            pending = pending & ~zero  # a vanishing step cannot improve: rejected
            # clamp again: (clamp(θ + ε) − θ) + θ may leave the box by an ulp
            cand = torch.where(pending[:, None], torch.minimum(torch.maximum(theta0 + s, lower), upper), theta)
            if not self.evaluates_trials:
                theta, accepted = cand, pending.clone()
                break
            if not pending.any():
                break
            trial = self._evaluate_trial(closure, model, theta0, cand, batched)
            n_evals += 1
            act = torch.where(torch.isfinite(trial), model.loss - trial, torch.full_like(trial, -math.inf))
            actual = torch.where(pending, act, actual)
            st["step"] = s
            ok = self.judge(st, pred, act, pending.clone()) & pending
            theta = torch.where(ok[:, None], cand, theta)
            accepted |= ok
            pending = pending & ~ok
        st.pop("step", None)
        self._scatter(theta, batched, batch)
        return _Trials(
            theta, accepted, zero_step, predicted, actual, length, damping, last_step, n_evals, pinned, masked_models
        )

    def _projected_trial_step(
        self,
        model: QuadraticModel,
        masked_models: dict,
        st: dict,
        theta0: Tensor,
        lower: Tensor,
        upper: Tensor,
        pinned: Tensor,
        lr: Tensor,
        batched: bool,
    ) -> tuple[Tensor, Tensor]:
        """The step of one trial, kept in the box as the ``projection`` option says; returns the step
        and the pinned mask."""
        if isinstance(model.factor, JacobianOperator):
            self._scatter(theta0, batched, model.loss.shape[0])  # the operator reads the residual's graph at θ0
        if self.defaults["projection"] == "clip":  # the paper's P_Θ: full model, plain clipping
            raw = self.compute_step(model, st) * lr
            raw = torch.where(torch.isfinite(raw), raw, torch.zeros_like(raw))
            s = torch.minimum(torch.maximum(theta0 + raw, lower), upper) - theta0
        else:
            raw, pinned = pinned_step(self.compute_step, model, masked_models, st, theta0, lower, upper, pinned, lr)
            s = project(theta0, raw, lower, upper, model)
        return s, pinned

    def _evaluate_trial(
        self, closure: Closure, model: QuadraticModel, theta0: Tensor, cand: Tensor, batched: bool
    ) -> Tensor:
        """The loss ``(B,)`` at the trial point ``cand``; the parameters are left there (restored to
        ``theta0`` if the closure gives another number of losses, which raises)."""
        batch = model.loss.shape[0]
        self._scatter(cand, batched, batch)
        try:
            return self._evaluator.evaluate_loss(closure, batch, batched, "at the trial point")
        except (ValueError, TypeError):
            self._scatter(theta0, batched, batch)  # a bad loss leaves the parameters at the start point
            raise

    def _stopped_step(self, closure: Closure, st: dict) -> Tensor:
        """Every problem has stopped: one loss-only evaluation, no step."""
        batch = st["batch"]
        loss = self._evaluator.evaluate_loss(
            closure, batch, st.get("last_batched", True), "after every problem stopped"
        )
        code = st["stop_code"]
        decision = torch.where(is_converged(code), torch.full_like(code, CONVERGED), torch.full_like(code, REJECTED))
        zeros = torch.zeros_like(loss)
        nan = torch.full_like(loss, math.nan)
        length = nan if "step_length" in st else None
        damping = st["damping"].to(loss.dtype) if "damping" in st else None
        self.finish(st, decision)
        self._record(st, loss, zeros, length, damping, zeros, nan, decision, 1, st.get("last_batched", True))
        return loss.clone() if st.get("last_batched", True) else loss[0].clone()

    def _record(
        self,
        st: dict,
        loss: Tensor,
        step_norm: Tensor,
        length: Tensor | None,
        damping: Tensor | None,
        predicted: Tensor,
        actual: Tensor,
        decision: Tensor,
        n_evals: int,
        batched: bool,
    ) -> None:
        st["n_steps"] += 1
        st["n_accepted"] += (decision == ACCEPTED).long()
        st["n_rejected"] += (decision == REJECTED).long()
        st["last_loss"] = loss.clone()
        st["last_step_norm"] = step_norm
        nan = torch.full_like(loss, math.nan)
        st["last_step_length"] = nan if length is None else length
        st["last_damping"] = nan if damping is None else damping
        st["last_predicted"] = predicted
        st["last_actual"] = actual
        st["last_decision"] = decision
        st["last_evals"] = n_evals
        st["last_has_length"] = "step_length" in st
        st["last_has_damping"] = "damping" in st
        st["last_batched"] = batched
        st["last_stop_code"] = st["stop_code"].clone()

    def last_step_info(self) -> StepInfo | None:
        """The :class:`StepInfo` of the last :meth:`step`, or ``None`` before the first."""
        params = self._params()
        st = self.state[params[0]] if params else {}
        if "last_decision" not in st:
            return None
        batched = st["last_batched"]
        dec = st["last_decision"]
        actual = st["last_actual"]
        evaluated = bool((~torch.isnan(actual)).any())

        def out(t: Tensor | None):
            if t is None:
                return None
            if batched:
                return t.clone()
            v = t[0].item()
            return bool(v) if t.dtype == torch.bool else v

        return StepInfo(
            loss=out(st["last_loss"]),
            step_norm=out(st["last_step_norm"]),
            step_length=out(st["last_step_length"]) if st["last_has_length"] else None,
            damping=out(st["last_damping"]) if st["last_has_damping"] else None,
            predicted_reduction=out(st["last_predicted"]),
            actual_reduction=out(actual) if evaluated else None,
            accepted=out(dec == ACCEPTED),
            decision=tuple(DECISIONS[int(d)] for d in dec) if batched else DECISIONS[int(dec[0])],
            n_evals=int(st["last_evals"]),
            n_steps=int(st["n_steps"]),
            n_accepted=out(st["n_accepted"]),
            n_rejected=out(st["n_rejected"]),
            **self._stops.status_fields(st, batched),
        )

    def tolerances(self) -> Tolerances:
        """The stopping tolerances of this optimizer, as the messages quote them."""
        o = self.defaults
        return Tolerances(o["ftol"], o["xtol"], o["gtol"], self.stall_after)
