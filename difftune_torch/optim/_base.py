"""The base class of the least-squares optimizers (private module).

Public names are re-exported from :mod:`difftune_torch.optim`.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional, Union

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import _linalg as la
from ._jacobian import jacobian
from .quadratic_model import QuadraticModel

ACCEPTED, REJECTED, CONVERGED = 0, 1, 2
_DECISIONS = ("accepted", "rejected", "converged")
_BOUND_KEYS = ("lower", "upper")
#: how a step meets the bounds (the ``projection`` option of every leaf)
PROJECTIONS = ("pinned", "clip")

Closure = Callable[[], Union[Tensor, QuadraticModel]]


class NonFiniteLossError(ValueError):
    """The closure returned a non-finite loss, gradient or Gram matrix at the current point.

    Raised by :meth:`LeastSquaresOptimizer.step` before any parameter is changed.
    ``problems`` lists the offending problem indices (``[0]`` when unbatched).
    """

    def __init__(self, message: str, problems: list[int]):
        super().__init__(message)
        self.problems = problems


@dataclass
class StepInfo:
    """What the last :meth:`LeastSquaresOptimizer.step` did, for logging.

    Unbatched: Python scalars (``float``/``bool``/``str``/``int``).  Batched over
    ``B`` problems: tensors of shape ``(B,)`` (``decision`` is a tuple of ``B``
    strings).  ``step_length`` is the line-search length α (LS, BFGS) and
    ``damping`` the damping μ used for the step (LM variants); both are ``None``
    for methods that have no such quantity.  ``actual_reduction`` is ``None``
    when the method did not evaluate the loss at the new point (the paper
    variants GN, LM, BFGS and LS with ``safeguard=False``); in the batched
    case the entries of problems that were not evaluated are NaN.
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


class LeastSquaresOptimizer(Optimizer):
    """Base class of the optimizers that minimise a least-squares loss ``L(θ) = ‖r(θ)‖²``.

    All parameters of all ``param_groups`` are flattened, in order, into one
    vector θ (one per problem when the closure returns a batched
    :class:`QuadraticModel`).  :meth:`step` evaluates the closure at the
    current θ, builds the local model ``L̃(θ+ε) = L + gᵀε + εᵀGε``, asks the
    leaf's :meth:`compute_step` for a step, projects it onto the bounds and,
    for methods that test their steps, evaluates the closure at the trial
    point(s) and lets :meth:`judge` accept or reject.

    The closure may return

    * a 1-D residual tensor ``r`` that is differentiable with respect to the
      parameters: the optimizer computes ``J = ∂r/∂θ`` itself (vectorised
      autograd) and ``g = 2Jᵀr``, ``G = JᵀJ`` (unbatched only); or
    * a :class:`QuadraticModel` (no autograd graph needed).  ``loss = +inf``
      marks a point that could not be evaluated.

    At a trial point only the loss is read. A closure with a keyword argument
    ``loss_only`` is called there as ``closure(loss_only=True)`` and may return
    just the loss, a tensor of shape ``()`` or ``(B,)`` (or what it returns
    otherwise): it can then skip the work that only ``g`` and ``G`` need, the
    sensitivities in DiffTune.

    Bounds: every group may set ``lower`` and ``upper`` (default ∓inf), a
    number or a tensor broadcastable to each parameter of the group.  After
    every step θ lies in the box.  Components sitting on a bound whose
    gradient pushes outward (``θᵢ ≤ lowerᵢ`` and ``gᵢ > 0``, or ``θᵢ ≥ upperᵢ``
    and ``gᵢ < 0``) are *pinned*: they are removed from the model (their row
    and column of ``G`` and their entry of ``g`` are zeroed) before the step
    is computed, and their step entry is zeroed after, so the step length is
    spent on the free components.  The step is then projected,
    ``θ ← clamp(θ + ε, lower, upper)``; if projecting bends the step so much
    that the model predicts a *rise*, the largest feasible fraction of ``ε``
    is taken instead (the predicted reduction is then ≥ 0 by convexity).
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
    :meth:`last_step_info`.
    """

    #: whether the step is tested by evaluating the closure at the trial point
    evaluates_trials: bool = False
    #: trial evaluations per step at most (methods with an acceptance test)
    max_trials: int = 1

    def __init__(self, params: Iterable, defaults: dict[str, Any]):
        if type(self).compute_step is LeastSquaresOptimizer.compute_step:
            raise TypeError(f"{type(self).__name__} must override compute_step(model, state) with its update rule")
        defaults = dict(defaults)
        defaults.setdefault("lower", -math.inf)
        defaults.setdefault("upper", math.inf)
        defaults.setdefault("projection", "pinned")
        if defaults["projection"] not in PROJECTIONS:
            raise ValueError(f"'projection' must be one of {PROJECTIONS}, got {defaults['projection']!r}")
        for key in _BOUND_KEYS:
            defaults[key] = _check_bound(defaults[key], key)
        self._method_options = tuple(k for k in defaults if k not in _BOUND_KEYS)
        super().__init__(params, defaults)

    # ------------------------------------------------------------------ groups
    def add_param_group(self, param_group: dict[str, Any]) -> None:
        if not isinstance(param_group, dict):
            raise ValueError("a param group must be a dict")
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
        super().add_param_group(group)
        group = self.param_groups[-1]
        for p in group["params"]:
            if not p.is_floating_point():
                raise ValueError("parameters must be floating point")
            lo, up = self._broadcast_bound(group["lower"], p), self._broadcast_bound(group["upper"], p)
            if (lo > up).any():
                raise ValueError("'lower' must not exceed 'upper'")

    @staticmethod
    def _broadcast_bound(bound: Any, p: Tensor) -> Tensor:
        b = torch.as_tensor(bound, dtype=p.dtype, device=p.device)
        try:
            return torch.broadcast_to(b, p.shape)
        except RuntimeError:
            raise ValueError(
                f"bound of shape {tuple(b.shape)} does not broadcast to a parameter of shape {tuple(p.shape)}"
            ) from None

    def _params(self) -> list[Tensor]:
        return [p for g in self.param_groups for p in g["params"]]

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
        if batched:
            return torch.cat([t.reshape(batch, -1) for t in tensors], dim=1)
        return torch.cat([t.reshape(-1) for t in tensors]).unsqueeze(0)

    def _gather(self, batched: bool, batch: int) -> Tensor:
        return self._flatten([p.detach() for p in self._params()], batched, batch).clone()

    def _bounds(self, batched: bool, batch: int) -> tuple[Tensor, Tensor]:
        lows, ups = [], []
        for g in self.param_groups:
            for p in g["params"]:
                lows.append(self._broadcast_bound(g["lower"], p))
                ups.append(self._broadcast_bound(g["upper"], p))
        return self._flatten(lows, batched, batch), self._flatten(ups, batched, batch)

    @torch.no_grad()
    def _scatter(self, theta: Tensor, batched: bool, batch: int) -> None:
        i = 0
        for p in self._params():
            n = p.numel() // batch if batched else p.numel()
            chunk = theta[:, i : i + n]
            p.copy_(chunk.reshape(p.shape))
            i += n

    # -------------------------------------------------------------- evaluation
    def _evaluate(self, closure: Closure, with_model: bool):
        """Call the closure; return a batched-form model (loss (B,), grad (B,p), gram (B,p,p)) and
        whether it was batched, or, with ``with_model=False``, only the loss (B,)."""
        loss_only = not with_model and _takes_loss_only(closure)
        with torch.enable_grad():
            out = closure(loss_only=True) if loss_only else closure()
        params = self._params()
        ref = params[0]
        if loss_only and isinstance(out, Tensor):
            loss = out.detach().to(ref.dtype).reshape(-1)
            return torch.where(torch.isnan(loss), torch.full_like(loss, math.inf), loss)
        if isinstance(out, QuadraticModel):
            batched = out.batched
            batch = out.loss.shape[0] if batched else 1
            if batched:
                self._check_batch(batch)
            p = self._n_params(batched, batch)
            if out.grad.shape[-1] != p:
                raise ValueError(f"QuadraticModel has {out.grad.shape[-1]} parameters, the optimizer has {p}")
            kw = dict(dtype=ref.dtype, device=ref.device)
            loss = out.loss.detach().to(**kw).reshape(batch)
            if not with_model:
                return torch.where(torch.isnan(loss), torch.full_like(loss, math.inf), loss)
            grad = out.grad.detach().to(**kw).reshape(batch, p)
            gram = None if out._gram is None else out._gram.detach().to(**kw).reshape(batch, p, p)
            factor = qtr = None
            if out.factor is not None:
                factor = out.factor.detach().to(**kw).reshape(batch, -1, p)
                if out.qtr is not None:
                    qtr = out.qtr.detach().to(**kw).reshape(batch, -1)
            return QuadraticModel(loss, grad, gram, factor, qtr), batched
        if isinstance(out, Tensor):
            if out.ndim != 1:
                raise ValueError(
                    "the closure must return a 1-D residual tensor or a QuadraticModel, "
                    f"got a tensor of shape {tuple(out.shape)}"
                )
            r = out
            loss = (r.detach() * r.detach()).sum().reshape(1).to(ref.dtype)
            if not with_model:
                return torch.where(torch.isnan(loss), torch.full_like(loss, math.inf), loss)
            p = self._n_params(False, 1)
            if not torch.isfinite(loss).all():
                return QuadraticModel(loss, torch.zeros(1, p, **_kw(ref)), torch.zeros(1, p, p, **_kw(ref))), False
            with torch.enable_grad():
                jac = jacobian(r, params).detach()
            model = QuadraticModel.from_residuals(r.detach().unsqueeze(0), jac.unsqueeze(0).to(ref.dtype))
            return QuadraticModel(model.loss, model.grad, model.gram), False
        raise TypeError(f"the closure must return a residual tensor or a QuadraticModel, got {type(out).__name__}")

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
        return st

    #: state keys holding integer / boolean tensors (``load_state_dict`` casts
    #: every state tensor to the parameter dtype; these are cast back)
    _integer_state = ("n_accepted", "n_rejected", "last_decision", "n_updates")
    _boolean_state = ("terminated",)

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        for st in self.state.values():
            for key in self._integer_state:
                if isinstance(st.get(key), Tensor):
                    st[key] = st[key].round().long()
            for key in self._boolean_state:
                if isinstance(st.get(key), Tensor):
                    st[key] = st[key] != 0

    # ------------------------------------------------------------------ hooks
    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        """Called once per step with the unmasked model at the current θ ``(B, p)``,
        before the first :meth:`compute_step`.  Default: nothing."""

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        """Return the step ε ``(B, p)`` for the (batched, pinned-masked) model.

        Every leaf overrides this (checked in ``__init__``); it is the one method a new
        update rule has to write."""
        return torch.zeros_like(model.grad)

    def judge(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        """Decide on trial points; return the accepted mask ``(B,)``.

        ``predicted``/``actual`` are the predicted and actual reductions ``(B,)``
        (``actual = -inf`` where the trial loss is inf or NaN); only entries in
        ``pending`` matter.  Update the state (damping, step length) of the
        rejected problems here so the next :meth:`compute_step` differs.
        Default: accept any finite, non-increasing step.
        """
        return pending & torch.isfinite(actual) & (actual >= 0)

    def finish(self, state: dict, decision: Tensor) -> None:
        """Called at the end of every step with the decision codes ``(B,)``.  Default: nothing."""

    # ------------------------------------------------------------------ step
    def step(self, closure: Optional[Closure] = None) -> Tensor:  # type: ignore[override]
        """Perform one step; returns the loss at the start point (shape ``()`` or ``(B,)``)."""
        if closure is None:
            raise ValueError(f"{type(self).__name__}.step needs a closure")
        model, batched = self._evaluate(closure, with_model=True)
        batch = model.loss.shape[0]
        ref = self._params()[0]
        self._check_current(model, batched)
        theta0 = self._gather(batched, batch)
        lower, upper = self._bounds(batched, batch)
        p = theta0.shape[1]
        st = self._state(batch, p, ref)

        self.prepare(model, theta0, st)
        g = model.grad
        pinned = ((theta0 <= lower) & (g > 0)) | ((theta0 >= upper) & (g < 0))

        nan = torch.full((batch,), math.nan, dtype=g.dtype, device=g.device)
        converged = (g.masked_fill(pinned, 0.0) == 0).all(-1) | st.get("terminated", torch.zeros(batch, dtype=torch.bool, device=g.device))
        pending = ~converged
        theta = theta0.clone()
        accepted = torch.zeros(batch, dtype=torch.bool, device=g.device)
        predicted = torch.zeros_like(nan)
        actual = nan.clone()
        length = nan.clone()
        damping = st["damping"].to(g.dtype).clone() if "damping" in st else nan.clone()
        n_evals = 1
        n_trials = self.max_trials if self.evaluates_trials else 1
        for _ in range(n_trials):
            if not pending.any():
                break
            if self.defaults["projection"] == "clip":  # the paper's P_Θ: full model, plain clipping
                raw = self.compute_step(model, st)
                raw = torch.where(torch.isfinite(raw), raw, torch.zeros_like(raw))
                s = torch.minimum(torch.maximum(theta0 + raw, lower), upper) - theta0
            else:
                raw = self._bound_aware_step(model, st, theta0, lower, upper, pinned)
                s = self._project(theta0, raw, lower, upper, model)
            pred = _reduction(model, s)
            predicted = torch.where(pending, pred, predicted)
            if "step_length" in st:
                length = torch.where(pending, st["step_length"].to(g.dtype), length)
            if "damping" in st:
                damping = torch.where(pending, st["damping"].to(g.dtype), damping)
            zero = (s == 0).all(-1)
            pending = pending & ~zero  # a vanishing step cannot improve: rejected
            # clamp again: (clamp(θ + ε) − θ) + θ may leave the box by an ulp
            cand = torch.where(pending[:, None], torch.minimum(torch.maximum(theta0 + s, lower), upper), theta)
            if not self.evaluates_trials:
                theta, accepted = cand, pending.clone()
                break
            if not pending.any():
                break
            self._scatter(cand, batched, batch)
            trial = self._evaluate(closure, with_model=False)
            if trial.shape != model.loss.shape:
                self._scatter(theta0, batched, batch)
                raise ValueError(
                    f"{type(self).__name__}: the closure gave {trial.numel()} loss value(s) at the trial point "
                    f"and {batch} at the start point; the parameters were restored"
                )
            n_evals += 1
            act = torch.where(torch.isfinite(trial), model.loss - trial, torch.full_like(trial, -math.inf))
            actual = torch.where(pending, act, actual)
            ok = self.judge(st, pred, act, pending.clone()) & pending
            theta = torch.where(ok[:, None], cand, theta)
            accepted |= ok
            pending = pending & ~ok
        self._scatter(theta, batched, batch)

        decision = torch.full((batch,), REJECTED, dtype=torch.long, device=g.device)
        decision[accepted] = ACCEPTED
        decision[converged] = CONVERGED
        predicted = torch.where(converged, torch.zeros_like(predicted), predicted)
        self.finish(st, decision)
        st["n_steps"] += 1
        st["n_accepted"] += (decision == ACCEPTED).long()
        st["n_rejected"] += (decision == REJECTED).long()
        st["last_loss"] = model.loss.clone()
        st["last_step_norm"] = (theta - theta0).norm(dim=-1)
        st["last_step_length"] = length
        st["last_damping"] = damping
        st["last_predicted"] = predicted
        st["last_actual"] = actual
        st["last_decision"] = decision
        st["last_evals"] = n_evals
        st["last_has_length"] = "step_length" in st
        st["last_has_damping"] = "damping" in st
        st["last_batched"] = batched
        return model.loss.clone() if batched else model.loss[0].clone()

    def _bound_aware_step(
        self, model: QuadraticModel, st: dict, theta0: Tensor, lower: Tensor, upper: Tensor, pinned: Tensor
    ) -> Tensor:
        """The leaf's step with every component that sits on a bound and would be pushed
        outward pinned (removed from the model), re-solving until none is.

        A second-order step can push a component outward even where the gradient
        points inward; clamping it would then bend the step, and the fraction of it
        that stays feasible is zero, so without this the method stalls on the bound.
        """
        for _ in range(theta0.shape[-1] + 1):
            free = (~pinned).to(model.grad.dtype)
            masked = _masked(model, free)
            raw = self.compute_step(masked, st) * free
            raw = torch.where(torch.isfinite(raw), raw, torch.zeros_like(raw))
            outward = ((theta0 <= lower) & (raw < 0)) | ((theta0 >= upper) & (raw > 0))
            if not outward.any():
                break
            pinned = pinned | outward
        return raw

    def _check_current(self, model: QuadraticModel, batched: bool) -> None:
        ok = (
            torch.isfinite(model.loss)
            & torch.isfinite(model.grad).all(-1)
        )
        if model._gram is not None:
            ok = ok & torch.isfinite(model._gram).flatten(1).all(-1)
        if model.factor is not None:
            ok = ok & torch.isfinite(model.factor).flatten(1).all(-1)
        if model.qtr is not None:
            ok = ok & torch.isfinite(model.qtr).all(-1)
        if not ok.all():
            bad = [int(i) for i in torch.nonzero(~ok).flatten()]
            where = f" for problem(s) {bad}" if batched else ""
            raise NonFiniteLossError(
                f"{type(self).__name__}: the loss (or its gradient/Gram matrix) is not finite at the "
                f"current parameters{where}; the simulation probably diverged there. "
                f"Parameters were left unchanged.",
                bad,
            )

    @staticmethod
    def _project(theta: Tensor, step: Tensor, lower: Tensor, upper: Tensor, model: QuadraticModel) -> Tensor:
        s = torch.minimum(torch.maximum(theta + step, lower), upper) - theta
        bent = _reduction(model, s) < 0
        if bent.any():
            # largest t in [0, 1] keeping theta + t*step in the box
            room = torch.where(step > 0, upper - theta, torch.where(step < 0, lower - theta, torch.full_like(step, math.inf)))
            ratio = torch.where(step != 0, room / step, torch.full_like(step, math.inf)).clamp_min(0.0)
            t = ratio.amin(-1).clamp(max=1.0)
            t = torch.where(torch.isfinite(t), t, torch.ones_like(t))
            s2 = torch.minimum(torch.maximum(theta + t[:, None] * step, lower), upper) - theta
            s = torch.where(bent[:, None], s2, s)
        return s

    # --------------------------------------------------------------- logging
    def last_step_info(self) -> Optional[StepInfo]:
        """The :class:`StepInfo` of the last :meth:`step`, or ``None`` before the first."""
        st = self.state[self._params()[0]] if self._params() else {}
        if "last_decision" not in st:
            return None
        batched = st["last_batched"]
        dec = st["last_decision"]
        actual = st["last_actual"]
        evaluated = bool((~torch.isnan(actual)).any())

        def out(t: Optional[Tensor]):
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
            decision=tuple(_DECISIONS[int(d)] for d in dec) if batched else _DECISIONS[int(dec[0])],
            n_evals=int(st["last_evals"]),
            n_steps=int(st["n_steps"]),
            n_accepted=out(st["n_accepted"]),
            n_rejected=out(st["n_rejected"]),
            **_status_fields(dec, batched),
        )


def _status_fields(dec: Tensor, batched: bool) -> dict:
    status, tests, messages = [], [], []
    for d in dec.tolist():
        if d == CONVERGED:
            status.append("converged")
            tests.append("gtol")
            messages.append("converged: the projected gradient is zero")
        else:
            status.append("running")
            tests.append(None)
            messages.append(f"step {_DECISIONS[d]}")
    if batched:
        return dict(status=tuple(status), stop_test=tuple(tests), message=tuple(messages))
    return dict(status=status[0], stop_test=tests[0], message=messages[0])


def _takes_loss_only(closure: Closure) -> bool:
    try:
        parameters = inspect.signature(closure).parameters
    except (TypeError, ValueError):  # a builtin or C callable: no signature to read
        return False
    return "loss_only" in parameters


def _kw(ref: Tensor) -> dict:
    return dict(dtype=ref.dtype, device=ref.device)


def _reduction(model: QuadraticModel, s: Tensor) -> Tensor:
    """Predicted reduction ``L − L̃(θ + s) = −(gᵀs + sᵀGs)`` (without adding and removing ``L``)."""
    return -(la.bdot(model.grad, s) + model.curvature(s))


def _masked(model: QuadraticModel, free: Tensor) -> QuadraticModel:
    """The model with the components where ``free == 0`` removed (their entries of g, rows and
    columns of G and columns of the factor zeroed)."""
    gram = None if model._gram is None else model._gram * free[:, :, None] * free[:, None, :]
    factor = None if model.factor is None else model.factor * free[:, None, :]
    return QuadraticModel(model.loss, model.grad * free, gram, factor, model.qtr)
