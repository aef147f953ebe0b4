"""How a least-squares run ends: the stop tests, their codes and the one message table (private module).

Every optimizer of :mod:`difftune_torch.optim` and the :class:`~difftune_torch.Tuner` (for
the optimizers that test nothing themselves) name a stop with a code of :data:`STOP_TESTS` and
say it with :func:`stop_message`.  The tests are computed in one metric: the gradient cosine
``maxⱼ |(Pg)ⱼ| / (2 ‖r‖ ‖Jⱼ‖)`` (:func:`gradient_cosine`), steps scaled by ``D = diag(‖Jⱼ‖)``
(:func:`column_scale`), reductions relative to the loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ._jacobian import JacobianOperator
from .quadratic_model import QuadraticModel

#: decision codes of a step (``StepInfo.decision`` spells them out)
ACCEPTED, REJECTED, CONVERGED = 0, 1, 2
DECISIONS = ("accepted", "rejected", "converged")
#: stop tests, indexed by the stop code kept in the state (0: not stopped); new codes are appended so
#: that the codes saved in a ``state_dict`` keep their meaning
STOP_TESTS = (
    None,
    "ftol",
    "xtol",
    "gtol",
    "step_collapse",
    "curvature",
    "no_progress",
    "zero_step",
    "flat",
    "degenerate",
    "roundoff",
    "model_untrusted",
)
#: the tests whose firing is a convergence (the others are stall causes)
CONVERGENCE_TESTS = ("ftol", "xtol", "gtol", "roundoff")
CONVERGED_CODES = tuple(STOP_TESTS.index(t) for t in CONVERGENCE_TESTS)
STALL_CAUSES = tuple(t for t in STOP_TESTS[1:] if t not in CONVERGENCE_TESTS)
#: the ``roundoff`` test: the model's Gauss-Newton step predicts a reduction below this many ulps of the loss
ROUNDOFF_ULPS = 10.0


def plural(count: int, noun: str) -> str:
    """``"1 iteration"``, ``"3 iterations"``."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


def code_of(test: str) -> int:
    return STOP_TESTS.index(test)


def is_converged(code: Tensor) -> Tensor:
    """``(B,)``: the stop codes that are a convergence."""
    return torch.isin(code, torch.tensor(CONVERGED_CODES, device=code.device))


def status_of(code: int) -> str:
    return "running" if code == 0 else "converged" if code in CONVERGED_CODES else "stalled"


@dataclass(frozen=True)
class Tolerances:
    """The tolerances a message quotes (``ftol_name``: what the caller calls ftol, e.g. the Tuner's ``rtol``)."""

    ftol: float
    xtol: float
    gtol: float
    stall_after: int
    ftol_name: str = "ftol"


def column_scale(model: QuadraticModel) -> Tensor:
    """``Dⱼ = ‖Jⱼ‖ = √Gⱼⱼ`` ``(B, p)`` (1 where a column vanishes, and everywhere for a matrix-free model)."""
    if isinstance(model.factor, JacobianOperator):
        return torch.ones_like(model.grad)
    d = model.gram_diagonal().clamp_min(0.0).sqrt()
    return torch.where(d > 0, d, torch.ones_like(d))


def gradient_cosine(model: QuadraticModel, gproj: Tensor) -> Tensor:
    """``maxⱼ |(Pg)ⱼ| / (2 ‖r‖ ‖Jⱼ‖)`` ``(B,)``; 0 where the projected gradient vanishes, inf where the
    column norms are not known (matrix-free) or zero against a non-zero gradient entry."""
    zero = (gproj == 0).all(-1)
    if isinstance(model.factor, JacobianOperator):
        cos = torch.full_like(model.loss, math.inf)
    else:
        cols = model.gram_diagonal().clamp_min(0.0).sqrt()
        denom = 2.0 * model.loss.clamp_min(0.0).sqrt()[:, None] * cols
        ratio = torch.where(
            denom > 0,
            gproj.abs() / torch.where(denom > 0, denom, torch.ones_like(denom)),
            torch.where(gproj == 0, torch.zeros_like(gproj), torch.full_like(gproj, math.inf)),
        )
        cos = ratio.amax(-1)
    return torch.where(zero, torch.zeros_like(cos), cos)


def ftol_hit(actual: Tensor, predicted: Tensor, loss: Tensor, ftol: float) -> Tensor:
    """``actual ≤ ftol·L``, ``|predicted| ≤ ftol·L`` and ``actual ≥ predicted/4`` (the model agreed), ``(B,)``."""
    if ftol == 0:
        return torch.zeros_like(loss, dtype=torch.bool)
    bound = ftol * loss
    # the model must have been right too (gain ratio above ¼, as scipy's least_squares asks): a reduction
    # lost in round-off where the model predicted one is no convergence
    agrees = actual >= 0.25 * predicted
    return torch.isfinite(actual) & (actual >= 0) & agrees & (actual <= bound) & (predicted.abs() <= bound)


def roundoff_hit(gauss_newton_reduction: Tensor, loss: Tensor) -> Tensor:
    """``(B,)``: the model's Gauss-Newton step predicts less than :data:`ROUNDOFF_ULPS` ulps of the loss."""
    eps = torch.finfo(loss.dtype).eps
    return (loss > 0) & (gauss_newton_reduction <= ROUNDOFF_ULPS * eps * loss)


def stop_message(test: str | None, value, tol: Tolerances, *, crawled: bool = False) -> str:
    """The one sentence that says how a problem stopped by ``test`` (``value``: the measure that fired)."""
    if test == "ftol":
        return (
            f"converged (ftol): the last step lowered the loss by {value:.2e} of itself and the model "
            f"predicted no more than {tol.ftol_name}={tol.ftol:g} either"
        )
    if test == "xtol":
        return (
            f"converged (xtol): the last step changed θ by {value:.2e} of ‖θ‖ (scaled by J's column "
            f"norms), within xtol={tol.xtol:g}, and so would the model's Gauss-Newton step"
        )
    if test == "gtol":
        return (
            f"converged (gtol): the projected gradient is orthogonal to the residual to within "
            f"gtol={tol.gtol:g} (largest cosine {value:.2e}; 0 for a zero loss, or a gradient that only pushes "
            "components against their bounds)"
        )
    if test == "roundoff":
        return (
            f"converged (roundoff): the model's Gauss-Newton step predicts a reduction of {value:.2e} of the loss, "
            f"below the rounding of the loss itself ({ROUNDOFF_ULPS:g} ulps): no step can lower it measurably"
        )
    if test == "degenerate":
        rank, start = value if isinstance(value, tuple) else ("?", "?")
        return (
            "stalled (degenerate): a convergence test holds here (the gradient orthogonal to the residual, or "
            f"steps that no longer lower the loss), but J has lost rank on the way (pseudo-rank {rank}, {start} "
            "at the start) at a residual far from zero: the model degenerates here (parameters running off to "
            "an asymptote, an exponential that underflowed), which is no minimum; check θ for huge entries and "
            "start elsewhere"
        )
    if test == "model_untrusted":
        return (
            "stalled (model_untrusted): the steps stopped (a convergence test holds, or the trials no longer "
            "lower the loss) on a model that cannot be trusted here (its closed loop is locally unstable where "
            "the seen states stay bounded, so the gradient describes the model, not the loss)"
        )
    if test == "step_collapse" and crawled:
        return (
            f"stalled (step_collapse): {tol.stall_after} accepted steps in a row moved θ by no more than "
            f"max(xtol, eps) of ‖θ‖ (scaled by J's column norms; the last {value:.2e}) while the model's "
            "Gauss-Newton step is longer: the line search keeps only a vanishing fraction of the direction "
            "(a curved valley, a cliff of the loss, or an ill-conditioned J), so no test confirms convergence"
        )
    if test == "step_collapse":
        return (
            "stalled (step_collapse): the trial steps shrank to nothing without lowering the loss; the "
            "gradient or Jacobian is probably inaccurate (check it against central finite differences) "
            "or the loss is too noisy at this scale; the largest gradient "
            f"cosine at the start point was {value:.2e}, gtol={tol.gtol:g}"
        )
    if test == "curvature":
        return (
            "stalled (curvature): sᵀy ≤ 0 along the last step, the BFGS update is undefined (the loss is "
            "not convex there); DampedBFGS goes on in such cases"
        )
    if test == "no_progress":
        return (
            f"stalled (no_progress): {tol.stall_after} steps in a row had every trial rejected; the "
            "local model does not describe the loss (inaccurate derivatives, noise, or a non-smooth loss)"
        )
    if test == "flat":
        return (
            "stalled (flat): the Jacobian is zero here, the residuals do not depend on θ (a plateau, e.g. "
            "an exponential that underflowed, or a closure that ignores the parameters): no derivative "
            "can point anywhere; start elsewhere"
        )
    if test == "zero_step":
        return (
            "stalled (zero_step): the update rule gives no step, or the bounds cut it to nothing, although "
            "the projected gradient is not zero (no positive curvature along the direction, every singular "
            "value below the cut-off, or a step pointing out of the box)"
        )
    raise ValueError(f"stop_message: unknown stop test {test!r}")
