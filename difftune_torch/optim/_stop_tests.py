"""The stopping tests a least-squares optimizer applies around each step (private module).

:class:`StopTests` computes them for its optimizer (``opt``) and writes the stop codes of
:data:`~difftune_torch.optim._stopping.STOP_TESTS` into the optimizer's state; the codes, the
metric and the messages are those of :mod:`difftune_torch.optim._stopping`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from . import _linalg as la
from ._jacobian import JacobianOperator
from ._stopping import (
    ACCEPTED,
    STOP_TESTS,
    code_of,
    column_scale,
    ftol_hit,
    gradient_cosine,
    is_converged,
    plural,
    roundoff_hit,
    status_of,
    stop_message,
)
from .quadratic_model import QuadraticModel

if TYPE_CHECKING:
    from ._base import LeastSquaresOptimizer


@dataclass
class _Trials:
    """What the trials of one step did, per problem ``(B,)`` unless noted."""

    theta: Tensor  #: the point the step ends at ``(B, p)``
    accepted: Tensor  #: whether a trial was accepted
    zero_step: Tensor  #: whether a trial step vanished
    predicted: Tensor  #: predicted reduction of the final trial
    actual: Tensor  #: actual reduction of the final trial (NaN if not evaluated)
    length: Tensor  #: step length α of the final trial (NaN if none)
    damping: Tensor  #: damping μ of the final trial (NaN if none)
    last_step: Tensor  #: the final trial's projected step ``(B, p)``
    n_evals: int  #: closure calls made by the step so far
    pinned: Tensor  #: the pinned components ``(B, p)``
    masked_models: dict  #: the pinned-masked models, by pinned mask


class StopTests:
    """The stopping tests of ``opt``, in its state: before a step (gtol, flat, the previous unevaluated
    step's ftol/xtol), after it (ftol, xtol, the stalls, roundoff), and the status they give."""

    def __init__(self, opt: LeastSquaresOptimizer) -> None:
        self.opt = opt

    def previous_step(self, st: dict, model: QuadraticModel) -> Tensor:
        """Apply the ftol and xtol tests to the previous step where it was taken unevaluated (its actual
        reduction is known now that the loss at the current point is); returns the stop codes ``(B,)``."""
        o = self.opt.defaults
        g = model.grad
        code = st["stop_code"]
        was_stopped = code != 0
        if "check_previous" in st:  # steps taken unevaluated: their actual reduction is known now
            prev = st.pop("check_previous") & ~was_stopped
            prev_loss, prev_pred = st.pop("previous_loss").to(g.dtype), st.pop("previous_predicted").to(g.dtype)
            short, prev_step = st.pop("previous_short", None), st.pop("previous_step", None)
            model_small = st.pop("previous_model_small", torch.ones_like(prev))
            act = prev_loss - model.loss
            hit = prev & model_small & ftol_hit(act, prev_pred, prev_loss, o["ftol"])
            code = torch.where(hit, torch.full_like(code, 1), code)
            st["stop_value"] = torch.where(
                hit,
                act / prev_loss.clamp_min(torch.finfo(g.dtype).tiny),
                st.get("stop_value", torch.zeros_like(g[:, 0])).to(g.dtype),
            )
            if short is not None:  # xtol: a short step (and Gauss-Newton step) that did not raise the loss
                xhit = prev & (code == 0) & short & (act >= 0)
                code = torch.where(xhit, torch.full_like(code, 2), code)
                st["stop_value"] = torch.where(xhit, prev_step.to(g.dtype), st["stop_value"])
        return code

    def before_step(self, st: dict, model: QuadraticModel, code: Tensor, pinned: Tensor) -> Tensor:
        """Apply the flat and gtol tests at the start point (``pinned``: the components on a bound
        that the gradient pushes outward); returns the stop codes ``(B,)``."""
        o = self.opt.defaults
        g = model.grad
        gproj = g.masked_fill(pinned, 0.0)
        cosine = gradient_cosine(model, gproj)
        if "stop_value" not in st:
            st["stop_value"] = torch.zeros(g.shape[0], dtype=g.dtype, device=g.device)
        if not isinstance(model.factor, JacobianOperator):
            # J = 0 everywhere: a plateau, no minimum; a component pinned on a bound with a non-zero
            # column is a first-order optimum of the box (the projected gradient is zero): gtol below
            flat = (code == 0) & (model.loss > 0) & (g == 0).all(-1) & (model.gram_diagonal() == 0).all(-1)
            code = torch.where(flat, torch.full_like(code, STOP_TESTS.index("flat")), code)
        st["start_cosine"] = cosine
        dense = not isinstance(model.factor, JacobianOperator)
        if dense and "start_rank" not in st:  # what J looked like where the problem started
            st["start_rank"], st["start_loss"] = (
                la.pseudo_rank(model),
                model.loss.clone(),
            )
        gtol_hit = (code == 0) & ((cosine <= o["gtol"]) | (gproj == 0).all(-1))
        st["stop_value"] = torch.where(gtol_hit, cosine, st["stop_value"].to(g.dtype))
        code = torch.where(gtol_hit, torch.full_like(code, 3), code)
        # ftol/xtol of a step taken unevaluated fired at this evaluation; gtol just now
        fresh = is_converged(code) & (st["stop_code"].to(code.device) == 0)
        return self._confirmed(st, model, code, fresh)

    def _confirmed(self, st: dict, model: QuadraticModel, code: Tensor, fired: Tensor) -> Tensor:
        """The convergence tests in ``fired`` that stand: ``"degenerate"`` where J lost rank (:meth:`_degenerate`),
        ``"model_untrusted"`` where the model says it cannot be trusted (``model.untrusted``)."""
        code = self._degenerate(st, model, code, fired)
        if model.untrusted is not None:
            untrusted = fired & is_converged(code) & model.untrusted.to(fired.device).reshape(fired.shape)
            code = torch.where(untrusted, torch.full_like(code, code_of("model_untrusted")), code)
        return code

    def _degenerate(self, st: dict, model: QuadraticModel, code: Tensor, fired: Tensor) -> Tensor:
        """Turn the convergence tests in ``fired`` into the stall ``"degenerate"`` where ``J`` (at the model's
        point, bounds or not) has a lower pseudo-rank than at the problem's first step while the
        residual is not at round-off of the start's (``L > eps² L₀``): a stationary point or vanishing steps
        there are an asymptote of a degenerating model, not a minimum; returns the stop codes ``(B,)``."""
        if isinstance(model.factor, JacobianOperator) or "start_rank" not in st:
            return code
        if not bool((fired & (model.loss > 0)).any()):
            return code
        g = model.grad
        rank = la.pseudo_rank(model)
        eps = torch.finfo(g.dtype).eps
        lost = (rank < st["start_rank"].to(rank)) & (model.loss > eps * eps * st["start_loss"].to(g.dtype))
        degenerate = fired & lost
        st["stop_rank"] = torch.where(degenerate, rank, st.get("stop_rank", torch.zeros_like(rank)).to(rank))
        return torch.where(degenerate, torch.full_like(code, STOP_TESTS.index("degenerate")), code)

    def after_step(
        self, st: dict, model: QuadraticModel, code: Tensor, theta0: Tensor, t: _Trials, active: Tensor, batched: bool
    ) -> Tensor:
        """Apply the ftol and xtol tests to the step taken (or keep them for the next step when the
        trials were not evaluated) and the stall tests to the problems whose step failed; writes the
        stop codes to the state and returns them ``(B,)``."""
        o = self.opt.defaults
        xtol = o["xtol"]
        tiny = torch.finfo(model.grad.dtype).tiny
        d = column_scale(model)  # xtol in the metric of J's column norms: invariant to rescaling θ
        scaled_step, scaled_theta = (d * (t.theta - theta0)).norm(dim=-1), (d * theta0).norm(dim=-1)
        radius = xtol * (xtol + scaled_theta)
        small = active & t.accepted & (code == 0) & (scaled_step <= radius)
        model_small = torch.ones_like(small)
        few = active & t.accepted & (code == 0) & (t.predicted.abs() <= o["ftol"] * model.loss)
        if bool((small | few).any()):
            small, model_small = self._gauss_newton_small(model, theta0, t, d, radius, small, batched)
        relative_step = scaled_step / scaled_theta.clamp_min(tiny)
        if self.opt.evaluates_trials:
            fhit = active & t.accepted & model_small & ftol_hit(t.actual, t.predicted, model.loss, o["ftol"])
            code = torch.where(fhit & (code == 0), torch.full_like(code, 1), code)
            st["stop_value"] = torch.where(fhit, t.actual / model.loss.clamp_min(tiny), st["stop_value"])
            xhit = small & (code == 0) & (t.actual >= 0)
            code = torch.where(xhit, torch.full_like(code, 2), code)
            st["stop_value"] = torch.where(xhit, relative_step, st["stop_value"])
            code = self._confirmed(st, model, code, (fhit | xhit) & is_converged(code))
        else:  # judged at the next evaluation, when the loss at the new point is known
            st["check_previous"] = active & t.accepted
            st["previous_loss"] = model.loss.clone()
            st["previous_predicted"] = t.predicted.clone()
            st["previous_short"] = small
            st["previous_step"] = relative_step
            st["previous_model_small"] = model_small
        code = self._stall_tests(st, model, code, theta0, t, active, batched)
        st["stop_code"] = code
        if "check_previous" in st:
            st["check_previous"] = st["check_previous"] & (code == 0)
        return code

    def _gauss_newton_small(
        self, model: QuadraticModel, theta0: Tensor, t: _Trials, d: Tensor, radius: Tensor, small: Tensor, batched: bool
    ) -> tuple[Tensor, Tensor]:
        """Whether the model's Gauss-Newton step (pinned components removed) is short as well, and
        whether its predicted reduction is small; returns the narrowed ``small`` and ``model_small``."""
        # a step can be short, or reduce the loss little, because it is damped or cut, not because θ
        # has converged: the model's Gauss-Newton step (pinned components removed) must be as short,
        # and its predicted reduction as small, for xtol and ftol to fire
        gn, reduction = self._gauss_newton(model, theta0, t, batched)
        small = small & ((d * gn).norm(dim=-1) <= radius)
        model_small = reduction <= self.opt.defaults["ftol"] * model.loss
        return small, model_small

    def _gauss_newton(self, model: QuadraticModel, theta0: Tensor, t: _Trials, batched: bool) -> tuple[Tensor, Tensor]:
        """The model's Gauss-Newton step at ``theta0`` (pinned components removed) and its predicted reduction."""
        batch = model.loss.shape[0]
        key = t.pinned.cpu().numpy().tobytes()
        masked = t.masked_models.get(key) or la.masked(model, (~t.pinned).to(model.grad.dtype))
        if isinstance(model.factor, JacobianOperator):
            self.opt._scatter(theta0, batched, batch)
        gn = la.solve_least_squares(masked)
        self.opt._scatter(t.theta, batched, batch)
        return gn, la.reduction(masked, gn)

    def _stall_tests(
        self, st: dict, model: QuadraticModel, code: Tensor, theta0: Tensor, t: _Trials, active: Tensor, batched: bool
    ) -> Tensor:
        """Count the failed steps and apply the step_collapse, zero_step and no_progress tests to the
        problems whose step failed; a stall where the model's Gauss-Newton step predicts less than the
        rounding of the loss is the convergence ``"roundoff"`` instead; returns the stop codes ``(B,)``."""
        before = code.clone()
        failed = active & ~t.accepted
        st["n_failed"] = torch.where(failed, st["n_failed"] + 1, torch.zeros_like(st["n_failed"]))
        theta_norm = theta0.norm(dim=-1)
        floor = max(self.opt.defaults["xtol"], torch.finfo(model.grad.dtype).eps)
        collapsed = failed & (code == 0) & ~t.zero_step & (t.last_step.norm(dim=-1) <= floor * (floor + theta_norm))
        code = torch.where(collapsed, torch.full_like(code, STOP_TESTS.index("step_collapse")), code)
        if "start_cosine" in st:
            st["stop_value"] = torch.where(collapsed, st["start_cosine"].to(st["stop_value"]), st["stop_value"])
        zero_hit = failed & (code == 0) & t.zero_step
        code = torch.where(zero_hit, torch.full_like(code, STOP_TESTS.index("zero_step")), code)
        stuck = failed & (code == 0) & (st["n_failed"] >= self.opt.stall_after)
        code = torch.where(stuck, torch.full_like(code, STOP_TESTS.index("no_progress")), code)
        if self.opt.short_step_stall and self.opt.evaluates_trials:
            # accepted steps that no longer move θ (xtol did not fire: the Gauss-Newton step is not short)
            d = column_scale(model)
            scaled_step, scaled_theta = (d * (t.theta - theta0)).norm(dim=-1), (d * theta0).norm(dim=-1)
            short = active & t.accepted & (code == 0) & (scaled_step <= floor * (floor + scaled_theta))
            count = st.get("n_short", torch.zeros_like(st["n_failed"])).to(st["n_failed"])
            st["n_short"] = torch.where(short, count + 1, torch.zeros_like(count))
            crawled = short & (st["n_short"] >= self.opt.stall_after)
            code = torch.where(crawled, torch.full_like(code, STOP_TESTS.index("step_collapse")), code)
            rel = scaled_step / scaled_theta.clamp_min(torch.finfo(model.grad.dtype).tiny)
            st["stop_value"] = torch.where(crawled, rel.to(st["stop_value"]), st["stop_value"])
        stalled = (code != before) & ~is_converged(code)
        if bool(stalled.any()) and not isinstance(model.factor, JacobianOperator):
            gn, reduction = self._gauss_newton(model, theta0, t, batched)
            # a zero Gauss-Newton step predicts nothing because the model has no curvature, not because the
            # loss is at its floor (that is "zero_step")
            floor_hit = stalled & (gn != 0).any(-1) & roundoff_hit(reduction, model.loss)
            code = torch.where(floor_hit, torch.full_like(code, code_of("roundoff")), code)
            relative = reduction / model.loss.clamp_min(torch.finfo(model.grad.dtype).tiny)
            st["stop_value"] = torch.where(floor_hit, relative.to(st["stop_value"]), st["stop_value"])
            code = self._confirmed(st, model, code, floor_hit)
        if model.untrusted is not None:  # steps stopped on a model that says it describes itself, not the loss
            untrusted = (code != before) & ~is_converged(code) & model.untrusted.to(code.device).reshape(code.shape)
            code = torch.where(untrusted, torch.full_like(code, code_of("model_untrusted")), code)
        return code

    def status_fields(self, st: dict, batched: bool) -> dict:
        codes = st.get("last_stop_code", torch.zeros_like(st["last_decision"])).tolist()
        values = st.get("stop_value", torch.zeros(len(codes))).tolist()
        decisions = st["last_decision"].tolist()
        failed = st["n_failed"].tolist() if "n_failed" in st else [0] * len(codes)
        short = st["n_short"].tolist() if "n_short" in st else [0] * len(codes)
        ranks = list(zip(st["stop_rank"].tolist(), st["start_rank"].tolist())) if "stop_rank" in st else None
        status, tests, messages = [], [], []
        for i, (c, v, d, n, k) in enumerate(zip(codes, values, decisions, failed, short)):
            if STOP_TESTS[c] == "degenerate" and ranks is not None:
                v = ranks[i]
            test = STOP_TESTS[c]
            status.append(status_of(c))
            tests.append(test)
            messages.append(self._message(test, v, d, int(n), crawled=int(k) >= self.opt.stall_after))
        if batched:
            return {"status": tuple(status), "stop_test": tuple(tests), "message": tuple(messages)}
        return {"status": status[0], "stop_test": tests[0], "message": messages[0]}

    def _message(self, test: str | None, value: Any, decision: int, n_failed: int, crawled: bool = False) -> str:
        if test is not None:
            return stop_message(test, value, self.opt.tolerances(), crawled=crawled)
        name = type(self.opt).__name__
        if decision == ACCEPTED:
            return f"{name}: step accepted"
        return (
            f"{name}: step rejected, every trial failed to lower the loss ({plural(n_failed, 'step')} in a row; "
            f"stalled after {self.opt.stall_after}); θ kept"
        )
