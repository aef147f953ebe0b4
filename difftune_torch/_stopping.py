"""The Tuner's stopping: one record per tuning problem, the tests the Tuner adds, the run's status.

A :class:`~difftune_torch.optim.LeastSquaresOptimizer` decides how a step-level run ends (its
``StepInfo.status``, from the table of :mod:`difftune_torch.optim._stopping`); the Tuner adopts
that verdict and adds only what the closed loop adds (the safeguards' stops, the run's ``rtol``
and ``stop_on_rise`` rules, the budgets).  For an optimizer that tests nothing (``torch.optim.SGD``)
the Tuner applies the same tests in the same metric (:func:`gradient_tests`).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .optim import QuadraticModel, solve_least_squares
from .optim._stopping import (
    Tolerances,
    column_scale,
    gradient_cosine,
    plural,
    stop_message,
)

if TYPE_CHECKING:
    from .diagnostics import ModelTrust
    from .tuner import Evaluation, Tuner

#: Default step tolerance of :meth:`Tuner.run`, the optimizers' (in the metric of J's column norms).
XTOL = 1e-8
#: Default projected-gradient tolerance of :meth:`Tuner.run` (on the gradient cosine), the optimizers'.
GTOL = 1e-8
#: Default number of consecutive collapsed steps of a gradient method that make a run "stalled".
STALL_ITERATIONS = 5
#: Default number of halvings of a step after which the closed loop diverges.
MAX_BACKTRACKS = 10
#: A step shorter than this (relative to θ) counts as collapsed even with ``xtol=0``.
COLLAPSE_FLOOR = 1e-12


@dataclass
class Problem:
    """The stopping state of one tuning problem (one trial with per-trial gains, else all trials)."""

    status: str = "running"
    test: str | None = None
    message: str = ""
    #: held at its last good gains for good (a safeguard's stop)
    frozen: bool = False
    #: consecutive collapsed steps (gradient methods)
    collapsed: int = 0

    @property
    def running(self) -> bool:
        return self.status == "running"

    def settle(self, status: str, test: str | None, message: str) -> None:
        self.status, self.test, self.message = status, test, message

    def reopen(self) -> None:
        """Running again (a frozen problem stays as it is), the counts afresh."""
        if not self.frozen:
            self.settle("running", None, "")
        self.collapsed = 0


@dataclass(frozen=True)
class RunSettings:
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

    def tolerances(self) -> Tolerances:
        return Tolerances(self.rtol, self.xtol, self.gtol, self.stall_iterations, ftol_name="rtol")


@dataclass
class Measures:
    """The stopping measures of the projected model at the new gains, per problem ``(P,)``."""

    cosine: Tensor  #: the gradient cosine (the optimizers' gtol measure)
    reducible: Tensor  #: the fraction of the loss the model's Gauss-Newton step removes
    step: Tensor  #: ``(P, p)``: that Gauss-Newton step
    step_scaled: Tensor  #: the step taken, ``‖D s‖ / ‖D θ‖`` (the optimizers' xtol measure)
    gauss_newton_scaled: Tensor  #: the Gauss-Newton step, ``‖D ε‖ / ‖D θ‖``


def measures(model: QuadraticModel, theta: Tensor, step: Tensor, lower: Tensor, upper: Tensor) -> Measures:
    """:class:`Measures` of ``model`` (batched to ``P`` problems) at ``theta (P, p)`` after ``step (P, p)``;
    components on a bound that the gradient pushes outward are left out, as the optimizers do."""
    grad = model.grad
    pinned = ((theta <= lower.to(theta)) & (grad > 0)) | ((theta >= upper.to(theta)) & (grad < 0))
    free = (~pinned).to(grad)
    masked = QuadraticModel(model.loss, grad * free, model.gram * free[:, :, None] * free[:, None, :])
    cosine = torch.where(model.loss > 0, gradient_cosine(model, masked.grad), torch.zeros_like(model.loss))
    gauss_newton = solve_least_squares(masked) * free
    reduction = -((masked.grad * gauss_newton).sum(-1) + masked.curvature(gauss_newton))
    tiny = torch.finfo(grad.dtype).tiny
    reducible = torch.where(model.loss > 0, reduction / model.loss.clamp_min(tiny), torch.zeros_like(model.loss))
    d = column_scale(model)
    scale = (d * theta).norm(dim=-1).clamp_min(tiny)
    return Measures(
        cosine, reducible, gauss_newton, (d * step).norm(dim=-1) / scale, (d * gauss_newton).norm(dim=-1) / scale
    )


@dataclass
class Verdict:
    """What a test found for one problem; ``probe``: the message still needs :func:`probe_finding`'s cause."""

    status: str
    test: str
    message: str
    probe: bool = False


def run_rules(rel_actual: float, reducible: float, settings: RunSettings) -> Verdict | None:
    """The run's own rules, for every optimizer: ``stop_on_rise`` and ``rtol`` (the optimizers' ftol test
    with tolerance ``rtol``: a relative reduction in ``[0, rtol)`` the model agrees with)."""
    rtol = settings.rtol
    if settings.stop_on_rise and rtol > 0 and rel_actual < 0:
        return Verdict(
            "stalled",
            "loss_rise",
            f"stalled (loss_rise): relative loss reduction {rel_actual:.3g} below rtol {rtol:g}: the loss rose, "
            "and stop_on_rise stops there",
        )
    if rtol > 0 and 0 <= rel_actual < rtol and reducible < rtol:
        return Verdict("converged", "ftol", stop_message("ftol", rel_actual, settings.tolerances()))
    return None


def gradient_tests(problem: Problem, b: int, m: Measures, rel_actual: float, settings: RunSettings) -> Verdict | None:
    """The optimizers' tests, for a method that has none (``.grad`` steps): gtol, xtol, and the stalls
    ``no_progress`` (a reduction below ``rtol`` with more to gain) and ``step_collapse``."""
    tol = settings.tolerances()
    if float(m.cosine[b]) <= settings.gtol:
        return Verdict("converged", "gtol", stop_message("gtol", float(m.cosine[b]), tol))
    step, gauss_newton = float(m.step_scaled[b]), float(m.gauss_newton_scaled[b])
    if step <= settings.xtol and gauss_newton <= settings.xtol:
        return Verdict("converged", "xtol", stop_message("xtol", step, tol))
    if settings.rtol > 0 and 0 <= rel_actual < settings.rtol:
        return Verdict(
            "stalled",
            "no_progress",
            f"stalled (no_progress): relative loss reduction {rel_actual:.3g} below rtol {settings.rtol:g} while "
            f"the local model predicts it can remove {float(m.reducible[b]):.3g} of the loss",
            probe=True,
        )
    floor = max(settings.xtol, COLLAPSE_FLOOR)
    problem.collapsed = problem.collapsed + 1 if step <= floor and not rel_actual > floor else 0
    if problem.collapsed >= settings.stall_iterations:
        return Verdict(
            "stalled",
            "step_collapse",
            f"stalled (step_collapse): the last {problem.collapsed} steps were shorter than {floor:g} of |theta| "
            f"while the model's Gauss-Newton step is {gauss_newton:.3g} of it",
            probe=True,
        )
    return None


#: stalls of a least-squares optimizer whose cause the Tuner probes along the model's step
PROBED_STALLS = ("no_progress", "step_collapse")


def probe_finding(loss: float, base: float, least_squares: bool) -> str:
    """What a short step along the model's Gauss-Newton step says stopped the steps."""
    if not math.isfinite(loss):
        found = "a step of 1e-3 |theta| along the model's Gauss-Newton step makes the loop diverge"
    elif loss > base:
        found = "a step of 1e-3 |theta| along the model's Gauss-Newton step raises the loss"
    elif least_squares:
        return (
            "a step of 1e-3 |theta| along the model's Gauss-Newton step lowers the loss: the optimizer's steps "
            "stopped short of what the model allows (its line search or damping cut them)"
        )
    else:
        return (
            "a step of 1e-3 |theta| along the model's Gauss-Newton step lowers the loss: the optimizer's steps "
            "are too short (a larger learning rate, or a second-order method)"
        )
    return (
        f"{found}: a stability cliff of the loop (or of the loss) stopped the steps, which the local model does not see"
    )


def census(problems: list[Problem], skip: str | None = None) -> str:
    """``"3 converged (ftol 2, gtol 1), 1 stalled (stability_limit 1)"``."""
    parts = []
    for status in ("converged", "stalled", "diverged", "running"):
        if status == skip:
            continue
        which = [p.test for p in problems if p.status == status]
        if which:
            detail = ", ".join(f"{t} {n}" for t, n in Counter(which).most_common() if t is not None)
            parts.append(f"{len(which)} {status}" + (f" ({detail})" if detail else ""))
    return ", ".join(parts)


def run_status(problems: list[Problem], iterations: int) -> tuple[str, str | None, str]:
    """The run's status, stop test and message from its problems'."""
    single = len(problems) == 1
    frozen = sum(p.frozen for p in problems)
    if all(not p.running for p in problems):
        if any(p.status == "diverged" for p in problems):
            status = "diverged"
        elif all(p.status == "converged" for p in problems):
            status = "converged"
        else:
            status = "stalled"
        stopped = [p.test for p in problems if p.status == status]
        test = Counter(stopped).most_common(1)[0][0] if stopped else None
        if single:
            message = problems[0].message
        else:
            first = next(p.message for p in problems if p.status == status)
            message = f"every trial stopped ({census(problems)}); e.g. {first}"
    else:
        status, test = "max_iterations", None
        message = f"reached {plural(iterations, 'iteration')}"
        if not single and any(not p.running for p in problems):
            message += f"; trials that had stopped: {census(problems, skip='running')}"
    if frozen and not single:
        message += f"; {plural(frozen, 'trial')} frozen at their last good gains"
    return status, test, message


def settle_problems(
    tuner: Tuner,
    record: dict,
    previous: Evaluation,
    current: Evaluation,
    losses: tuple[Tensor, Tensor],
    settings: RunSettings,
    trust: ModelTrust | None,
) -> None:
    """Settle every active problem of ``tuner`` whose stopping test fires (see :meth:`Tuner.run`) after the step
    from ``previous`` to ``current`` (``losses``: the problems' losses before and after); each message is built
    once."""
    before, after = losses
    count = len(tuner.problems)
    theta = current.gains.reshape(count, -1)
    model = _batched(current.sensitivities.quadratic_model(tuner.per_trial))
    m = measures(model, theta, (current.gains - previous.gains).reshape(theta.shape), *tuner.bounds())
    rel_actual = (before - after) / before.clamp_min(torch.finfo(before.dtype).tiny)
    predicted = _per_problem(record.get("predicted_reduction"), before)
    ratio = torch.where(predicted > 0, _per_problem(record.get("actual_reduction"), before) / predicted, math.nan)
    for key, value in (("gain_ratio", ratio), ("gradient_cosine", m.cosine), ("model_reducible", m.reducible)):
        record[key] = value.clone() if tuner.per_trial else float(value[0])
    said = [_per_problem_strings(record.get(k), count) for k in ("status", "stop_test", "message")]
    verdicts = {}
    for b, problem in enumerate(tuner.problems):
        if problem.running:
            untrusted = trust is not None and bool(tuner.problem_mask(trust.untrusted)[b])
            verdict = _verdict(tuner, b, problem, m, float(rel_actual[b]), settings, [s[b] for s in said], untrusted)
            if verdict is not None:
                verdicts[b] = verdict
    findings = _probe(tuner, current, [b for b, v in verdicts.items() if v.probe], m.step, theta)
    for b, verdict in verdicts.items():
        extra = findings.get(b) or (trust.message if verdict.test == "model_untrusted" and trust else "")
        if verdict.test == "gtol" and tuner.kept_bounds is not None:
            kept = " and ".join(tuner.kept_limits) or "a limit"
            extra = f"the bounds include {kept} the tuner keeps (it refused a step past it)"
        message = f"iteration {record['iteration']}: {verdict.message}" + (f"; {extra}" if extra else "")
        tuner.problems[b].settle(verdict.status, verdict.test, message)


def _verdict(
    tuner: Tuner,
    b: int,
    problem: Problem,
    m: Measures,
    rel_actual: float,
    settings: RunSettings,
    said: list,
    untrusted: bool,
) -> Verdict | None:
    """How problem ``b`` ends at this iteration, if it does: the optimizer's word, else the run's rules and
    (for a method without tests) the optimizers' tests."""
    status, test, message = said
    if tuner._least_squares and status in ("converged", "stalled"):
        return Verdict(status, test or "no_progress", message, probe=test in PROBED_STALLS)
    verdict = run_rules(rel_actual, float(m.reducible[b]), settings)
    if verdict is None and not tuner._least_squares:
        verdict = gradient_tests(problem, b, m, rel_actual, settings)
    if verdict is not None and verdict.status == "converged" and untrusted:
        return Verdict("stalled", "model_untrusted", stop_message("model_untrusted", None, settings.tolerances()))
    return verdict


def _probe(tuner: Tuner, current: Evaluation, problems: list[int], direction: Tensor, theta: Tensor) -> dict[int, str]:
    """What stopped the steps of ``problems``: one rollout at ``θ + t ε_GN``, ``‖t ε_GN‖ = 10⁻³ ‖θ‖``
    (projected onto the bounds), read by :func:`~difftune_torch._stopping.probe_finding`."""
    length = direction.norm(dim=-1, keepdim=True)
    rows = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    rows[problems] = True
    rows &= length.squeeze(-1) > 0
    if not rows.any():
        return {}
    scale = 1e-3 * theta.norm(dim=-1, keepdim=True) / length.clamp_min(torch.finfo(theta.dtype).tiny)
    lower, upper = (b.to(theta) for b in tuner.controller.bounds())
    probe = torch.where(rows[:, None], torch.minimum(torch.maximum(theta + scale * direction, lower), upper), theta)
    gains = current.gains
    try:
        tuner.controller.set_gains_vector(probe.reshape(gains.shape))
        trajectory = tuner.simulate()
        tuner.num_rollouts += 1
        loss = tuner.problem_loss(tuner.loss(trajectory))
    finally:
        tuner.controller.set_gains_vector(gains)
        tuner._cache = current
    base = tuner.problem_loss(tuner.history[-1].loss)
    findings = {}
    for b in problems:
        if bool(rows[b]):
            finding = probe_finding(float(loss[b]), float(base[b]), tuner._least_squares)
            if not tuner.model.is_plant_step:
                advice = tuner.exact_step_advice
                finding += f"; the model is not the plant's step, so its gradients may be wrong here ({advice})"
            findings[b] = finding
    return findings


def _batched(model: QuadraticModel) -> QuadraticModel:
    """``model`` with a leading problem dimension (``P = 1`` for an unbatched one)."""
    if model.batched:
        return model
    factor = None if model.factor is None else model.factor.unsqueeze(0)
    qtr = None if model.qtr is None else model.qtr.unsqueeze(0)
    untrusted = None if model.untrusted is None else model.untrusted.reshape(1)
    return QuadraticModel(
        model.loss.reshape(1), model.grad.unsqueeze(0), model.gram.unsqueeze(0), factor, qtr, untrusted
    )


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
