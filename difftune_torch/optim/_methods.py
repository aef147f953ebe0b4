"""The update rules (private module; the classes are re-exported by :mod:`difftune_torch.optim`)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor

from . import _linalg as la
from ._base import REJECTED, LeastSquaresOptimizer
from ._stopping import column_scale
from .quadratic_model import QuadraticModel


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"'{name}' must be a non-negative integer, got {value!r}")
    return value


def _positive_float(value: Any, name: str, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"'{name}' must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise ValueError(f"'{name}' must be a {kind} finite number, got {value!r}")
    return v


def _ls_length(model: QuadraticModel, d: Tensor) -> Tensor:
    """α minimising ``L̃(θ + α d) = L + α gᵀd + α² dᵀGd``: ``α = −gᵀd / (2 dᵀGd)``.

    0 where the model has no positive curvature along ``d`` or ``d`` is not a
    descent direction (the caller then sees a zero step)."""
    slope = la.bdot(model.grad, d)
    curv = model.curvature(d)
    ok = (curv > 0) & (slope < 0)
    return torch.where(ok, -slope / (2.0 * torch.where(ok, curv, torch.ones_like(curv))), torch.zeros_like(curv))


def parabola_shrink(slope: Tensor, actual: Tensor, low: float, high: float) -> Tensor:
    """The one line-search shrink: the factor at the minimum of the parabola through ``L(θ)``, the slope
    ``gᵀs`` and the trial loss (``actual = L(θ) − L(θ + s)``), kept in ``[low, high]``; ``high`` where the
    parabola has no minimum in ``(0, s)`` (a non-finite trial, or no descent)."""
    usable = torch.isfinite(actual) & (slope < 0) & (slope + actual < 0)
    interpolated = slope / (2.0 * torch.where(usable, slope + actual, torch.ones_like(slope)))
    return torch.where(usable, interpolated.clamp(low, high), torch.full_like(slope, high))


def _update_scale(model: QuadraticModel, state: dict, auto: bool = False) -> None:
    """Moré's scaling: ``D ← max(D, diag(G))`` componentwise (1 where a column is zero), kept in the state.

    ``auto``: a matrix-free model (no ``diag(G)``) is left unscaled instead of refused."""
    if model.factor is not None and not isinstance(model.factor, Tensor):
        if auto:
            state.pop("scale_diag", None)
            return
        raise ValueError(
            "scaling=True needs diag(JᵀJ), which a matrix-free model does not form; raise "
            "jacobian_limit or use scaling=False"
        )
    diag = model.gram_diagonal()
    diag = torch.where(diag > 0, diag, torch.ones_like(diag))
    state["scale_diag"] = diag if "scale_diag" not in state else torch.maximum(state["scale_diag"].to(diag), diag)


def _scaled_model(model: QuadraticModel, state: dict) -> tuple[QuadraticModel, Tensor | None]:
    """The model in the variables ``δ = D^{½} ε`` and ``D^{-½}`` (``(B, p)``), or the model and ``None``
    without scaling; cached on the model object, since ``D`` is fixed during a step."""
    if "scale_diag" not in state:
        return model, None
    cached = getattr(model, "_scaled", None)
    if cached is None:
        inv = state["scale_diag"].to(model.grad).rsqrt()
        gram = None if model._gram is None else model._gram * inv[:, :, None] * inv[:, None, :]
        factor = None if model.factor is None else model.factor * inv[:, None, :]
        cached = (QuadraticModel(model.loss, model.grad * inv, gram, factor, model.qtr), inv)
        model._scaled = cached
    return cached


def _scaled_norm(v: Tensor, state: dict) -> Tensor:
    """``‖D^{½} v‖`` ``(B,)`` in Moré's scaling kept in the state (``‖v‖`` without scaling)."""
    if "scale_diag" in state:
        v = v * state["scale_diag"].to(v).sqrt()
    return v.norm(dim=-1)


def _initial_radius(theta: Tensor, state: dict, factor: float) -> Tensor:
    """``Δ₀ = factor · ‖D^{½} θ₀‖`` ``(B,)``, ``factor`` where that norm is 0."""
    size = _scaled_norm(theta, state)
    return torch.where(size > 0, factor * size, torch.full_like(size, factor))


def dogleg_step(model: QuadraticModel, radius: Tensor) -> Tensor:
    """Powell's dogleg in the trust region ``‖ε‖ ≤ radius`` ``(B,)``: the Gauss-Newton step if it fits,
    else the point where the path from the Cauchy point (the model's minimiser along ``−g``) to the
    Gauss-Newton step leaves the region, else the Cauchy step cut to the radius (Nocedal & Wright, §4.1)."""
    gn = la.solve_least_squares(model)
    cauchy = _ls_length(model, -model.grad)[:, None] * -model.grad
    gn_norm, c_norm = gn.norm(dim=-1), cauchy.norm(dim=-1)
    d = gn - cauchy
    a, b, c = la.bdot(d, d), 2.0 * la.bdot(cauchy, d), c_norm**2 - radius**2
    disc = (b * b - 4.0 * a * c).clamp_min(0.0)
    tau = torch.where(
        a > 0, (-b + disc.sqrt()) / (2.0 * torch.where(a > 0, a, torch.ones_like(a))), torch.zeros_like(a)
    )
    between = cauchy + tau.clamp(0.0, 1.0)[:, None] * d
    cut = cauchy * (radius / torch.where(c_norm > 0, c_norm, torch.ones_like(c_norm)))[:, None]
    step = torch.where((c_norm >= radius)[:, None], cut, between)
    return torch.where((gn_norm <= radius)[:, None], gn, step)


class _SafeguardedSteps:
    """For leaves with the options ``safeguard`` and ``max_backtracks``: with ``safeguard`` the trial
    points are evaluated and judged, up to ``max_backtracks`` shortened retries per step."""

    defaults: dict

    @property
    def evaluates_trials(self) -> bool:  # type: ignore[override]
        return self.defaults["safeguard"]

    @property
    def max_trials(self) -> int:  # type: ignore[override]
        return self.defaults["max_backtracks"] + 1


class LineSearch(_SafeguardedSteps, LeastSquaresOptimizer):
    r"""Line search along the gradient (DiffTune+ LS, paper eq. 15), safeguarded: a rising step is never taken.

    .. math::
        \alpha^* = \tfrac12\,\frac{g^\top g}{g^\top G g},\qquad
        \theta \leftarrow P(\theta - \alpha^* g),

    where ``α*`` minimises the predicted loss ``L̃(θ − αg)``.  With
    ``safeguard=True`` (default) the trial point is evaluated; if the loss
    rises (or is inf/NaN) the step is rejected and ``α`` shrunk, at most
    ``max_backtracks`` times; if every trial fails θ is kept and the step is
    marked rejected.  The shrink factor is the minimiser of the parabola through
    the loss at θ, its slope ``gᵀs`` along the rejected step ``s`` and the
    loss at the trial (safeguarded quadratic interpolation; Nocedal & Wright,
    *Numerical Optimization*, §3.5):

    .. math::
        r = \operatorname{clip}\Big(\frac{g^\top s}{2\,(g^\top s + \Delta)},\ 0.1,\ 0.5\Big),
        \qquad \alpha \leftarrow r\,\alpha,

    with ``Δ = L(θ) − L(θ + s) < 0`` the actual reduction; an inf/NaN trial
    halves ``α``.

    With ``warm_start=True`` (default, safeguarded only) a step's first trial
    is ``σ α*`` with ``σ = min(1, 2 σ_prev)``, ``σ_prev`` the fraction of
    ``α*`` the previous step accepted (1 at the first step), instead of ``α*``
    itself. Where the gradient or ``G`` are off by a steady factor, as near
    the optimum of a plant that the Jacobians' model only approximates, this
    saves the same backtracks at every step; the fraction doubles back towards
    1 while the full step keeps working (benchmarks/README.md gives the
    rollouts it saved on the quadrotor).
    ``safeguard=False`` is the paper's variant (no trial evaluation, one
    closure call per step).

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        safeguard: test the step and backtrack (default ``True``).
        max_backtracks: reductions of α after the first trial (default 10).
        warm_start: start from twice the last accepted fraction of α*
            (default ``True``; no effect without ``safeguard``).
        lower, upper: default bounds for groups that set none (∓inf).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    #: the interpolated shrink factor is kept in ``[MIN_SHRINK, MAX_SHRINK]`` (N&W §3.5)
    MIN_SHRINK, MAX_SHRINK = 0.1, 0.5

    def __init__(
        self,
        params: Iterable,
        *,
        safeguard: bool = True,
        max_backtracks: int = 10,
        warm_start: bool = True,
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        for name, flag in (("safeguard", safeguard), ("warm_start", warm_start)):
            if not isinstance(flag, bool):
                raise ValueError(f"'{name}' must be a bool, got {flag!r}")  # noqa: TRY004
        _positive_int(max_backtracks, "max_backtracks")
        super().__init__(
            params,
            {
                "safeguard": safeguard,
                "max_backtracks": max_backtracks,
                "warm_start": warm_start,
                "lower": lower,
                "upper": upper,
            },
            **options,
        )

    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        start = torch.ones_like(model.loss)
        if self.defaults["safeguard"] and self.defaults["warm_start"] and "accepted_factor" in state:
            start = (2.0 * state["accepted_factor"].to(start)).clamp(max=1.0)
        state["length_factor"] = start

    def direction(self, model: QuadraticModel, state: dict) -> Tensor:
        """The search direction ``d`` ``(B, p)``; LS: ``−g``."""
        return -model.grad

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        return self._scaled_step(model, self.direction(model, state), state)

    def _scaled_step(self, model: QuadraticModel, d: Tensor, state: dict) -> Tensor:
        """``α d`` with ``α`` the model's minimiser along ``d`` times the backtracking factor."""
        alpha = _ls_length(model, d) * state["length_factor"]
        step = alpha[:, None] * d
        state["step_length"] = alpha
        state["slope"] = la.bdot(model.grad, step)
        return step

    def judge(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        ok = pending & torch.isfinite(actual) & (actual >= 0)
        slope = state["slope"]
        shrink = parabola_shrink(slope, actual, self.MIN_SHRINK, self.MAX_SHRINK)
        if "accepted_factor" not in state:
            state["accepted_factor"] = torch.ones_like(slope)
        state["accepted_factor"] = torch.where(ok, state["length_factor"], state["accepted_factor"])
        state["length_factor"] = torch.where(pending & ~ok, shrink * state["length_factor"], state["length_factor"])
        return ok

    def finish(self, state: dict, decision: Tensor) -> None:
        if "accepted_factor" in state:
            # every trial failed: the next step (same θ, same model) goes on below the last trial
            failed = decision == REJECTED
            state["accepted_factor"] = torch.where(failed, 0.5 * state["length_factor"], state["accepted_factor"])


class GaussNewton(_SafeguardedSteps, LeastSquaresOptimizer):
    r"""Gauss-Newton step (DiffTune+ GN, paper eq. 13), with a line search and a subspace fallback.

    .. math::
        \varepsilon^* = -\tfrac12\,G^{+} g,\qquad \theta \leftarrow P(\theta + t\,\varepsilon_k),

    ``ε*`` the minimum-norm minimiser of ``L̃`` (:func:`solve_least_squares`).  When the
    model has a factor ``R`` (``G = RᵀR``: ``J`` itself for a residual closure)
    it is solved on ``R`` by its SVD ``R = U Σ Vᵀ``, ``ε* = −V Σ⁺ Uᵀ qtr``, singular values
    at or below ``rcond · σ_max`` dropped (default ``max(k, p)·eps``), so the condition
    number is that of ``J``, not its square; with ``gram`` only, ``G⁺`` is the
    eigen pseudo-inverse, eigenvalues at or below ``rcond · λ_max`` dropped
    (default ``p·eps``).  A singular or ill-conditioned model never crashes or
    yields NaN.

    ``safeguard=True`` (default) globalises the step and stays Gauss-Newton (no damping):

    * **Line search.**  The trial point is evaluated and accepted when it meets the sufficient
      decrease (Armijo) condition in the model's terms, ``L(θ) − L(θ + s) ≥ c₁ (L − L̃(θ + s))``,
      ``c₁ =`` :attr:`SUFFICIENT_DECREASE` (along the Gauss-Newton direction the predicted
      reduction is ``(1 − t/2)`` times the linear term ``−gᵀs``, so this is Armijo's test with a
      constant between ``c₁/2`` and ``c₁``).  Otherwise ``t`` is shrunk by the minimiser of the
      parabola through ``L(θ)``, the slope ``gᵀs`` and the trial loss, kept in ``[0.1, ½]``
      (½ for an inf/NaN trial; Nocedal & Wright §3.5), at most ``max_backtracks`` times.
    * **Step bound.**  A trial step is at most ``max(max_step · ‖Dθ‖, GROWTH · ℓ)`` long, ``‖D·‖``
      the norm scaled by ``J``'s column norms (MINPACK's scaling, which the ``xtol`` test uses) and
      ``ℓ`` the scaled length of the last accepted step (so that steps that work may grow and θ can
      pass through 0), so that one step cannot throw θ far past where the model was taken (e.g.
      onto a plateau where an exponential underflows); no bound where both are 0 or with
      ``max_step=None``.
    * **Subspace fallback** (``subspace=True``; Lindström & Wedin's subspace minimisation, as in
      ELSUNC/ENLSIP).  ``ε_k = −Σ_{i≤k} cᵢ vᵢ`` is the minimiser of the model over the ``k``
      dominant right singular directions (:func:`gauss_newton_spectrum`; ``ε_rank = ε*``).  A
      step starts with ``k`` the pseudo-rank; when a rejected trial would shrink ``t`` below
      :attr:`SUBSPACE_FRACTION` of ``ε_k``, the direction is dominated by small singular values
      that the loss does not follow, and the step goes on along ``ε_{k−1}`` from the step's first
      fraction instead; once ``ε₁`` has failed too, it goes back to ``ε_rank`` and shrinks on from
      where it left it.  Matrix-free (no SVD) the full direction is kept.
    * **Warm start.**  A step's first ``t`` is twice the fraction the previous step accepted (at
      most 1), or half the last one tried after a step whose every trial failed.

    If every trial fails θ is kept and the step is marked rejected.  The spectrum is computed
    once per step and only recombined per trial.  Accepted steps that stop moving θ (shorter
    than the ``xtol`` radius while the Gauss-Newton step is not) for :attr:`stall_after` steps in
    a row end the run as ``"stalled"`` (``"step_collapse"``).

    ``safeguard=False`` is the paper's variant: ``t = 1``, ``k`` the pseudo-rank, no
    acceptance test, one closure call per step; where the model is poor a step
    can raise the loss, or land where it is not finite (the next step then
    raises :class:`NonFiniteLossError`).  ``max_step`` and ``subspace`` need ``safeguard``.

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        rcond: relative cut-off, on singular values of the factor or on eigenvalues
            of ``gram`` (default ``None``: the defaults above).
        safeguard: the line search, step bound and subspace fallback above (default ``True``);
            ``False``: the paper's full step.
        max_backtracks: trials after the first within one step (default 30).
        max_step: bound on a trial step relative to ``‖Dθ‖`` (default 0.2; ``None``: no bound).
        subspace: fall back to fewer singular directions when the line search fails (default ``True``).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    #: ``c₁`` of the sufficient-decrease test
    SUFFICIENT_DECREASE = 1e-4
    #: the interpolated shrink factor of ``t`` is kept in ``[MIN_SHRINK, MAX_SHRINK]``
    MIN_SHRINK, MAX_SHRINK = 0.1, 0.5
    #: a rejected trial that would shrink ``t`` below this fraction of ``ε_k`` drops a direction
    SUBSPACE_FRACTION = 1e-3
    #: the step bound is at least ``GROWTH`` times the scaled length of the last accepted step
    GROWTH = 2.0

    def __init__(
        self,
        params: Iterable,
        *,
        rcond: float | None = None,
        safeguard: bool = True,
        max_backtracks: int = 30,
        max_step: float | None = 0.2,
        subspace: bool = True,
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        if rcond is not None:
            rcond = _positive_float(rcond, "rcond", allow_zero=True)
        for name, flag in (("safeguard", safeguard), ("subspace", subspace)):
            if not isinstance(flag, bool):
                raise ValueError(f"'{name}' must be a bool, got {flag!r}")  # noqa: TRY004
        _positive_int(max_backtracks, "max_backtracks")
        if max_step is not None:
            max_step = _positive_float(max_step, "max_step")
        super().__init__(
            params,
            {
                "rcond": rcond,
                "safeguard": safeguard,
                "max_backtracks": max_backtracks,
                "max_step": max_step,
                "subspace": subspace,
                "lower": lower,
                "upper": upper,
            },
            **options,
        )

    @property
    def short_step_stall(self) -> bool:  # type: ignore[override]
        return self.defaults["safeguard"]

    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        if not self.defaults["safeguard"]:
            return
        start = state.get("next_fraction")
        start = torch.ones_like(model.loss) if start is None else start.to(model.loss).clone()
        state["fraction"], state["first_fraction"] = start, start.clone()
        state.pop("rank", None)
        bound = self.defaults["max_step"]
        if bound is None:
            state.pop("step_bound", None)
        else:
            length = bound * (column_scale(model) * theta).norm(dim=-1)
            if "accepted_length" in state:  # twice the last accepted step: θ may pass through 0 on its way
                length = torch.maximum(length, self.GROWTH * state["accepted_length"].to(length))
            state["step_bound"] = torch.where(length > 0, length, torch.full_like(length, math.inf))

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        if not self.defaults["safeguard"]:
            return la.solve_least_squares(model, self.defaults["rcond"])
        direction = self._direction(model, state)
        fraction = state["fraction"]
        if "step_bound" in state:
            state["scale"] = column_scale(model)
            length = (state["scale"] * direction).norm(dim=-1)
            room = state["step_bound"] / torch.where(length > 0, length, torch.ones_like(length))
            fraction = torch.minimum(fraction, room)
        state["used_fraction"] = fraction
        step = fraction[:, None] * direction
        state["slope"] = la.bdot(model.grad, step)
        return step

    def _direction(self, model: QuadraticModel, state: dict) -> Tensor:
        """``ε_k`` ``(B, p)`` for ``k = state["rank"]`` (the pseudo-rank at a step's first trial); the
        spectrum is kept on the (masked) model object, which lives for one step."""
        spectrum = getattr(model, "_gauss_newton_spectrum", None)
        if spectrum is None:
            spectrum = la.gauss_newton_spectrum(model, self.defaults["rcond"]) if self.defaults["subspace"] else None
            if spectrum is None:  # matrix-free, or no subspace fallback: the full direction only
                spectrum = (la.solve_least_squares(model, self.defaults["rcond"]),)
            model._gauss_newton_spectrum = spectrum
        if len(spectrum) == 1:
            state["rank"] = torch.zeros_like(model.loss, dtype=torch.long)
            return spectrum[0]
        basis, coeff, rank = spectrum
        k = rank if "rank" not in state else torch.minimum(state["rank"].to(rank), rank)
        state["rank"] = k
        kept = torch.arange(coeff.shape[-1], device=coeff.device) < k[:, None]
        return -la.bmv(basis, torch.where(kept, coeff, torch.zeros_like(coeff)))

    def judge(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        ok = pending & torch.isfinite(actual) & (actual >= 0) & (actual >= self.SUFFICIENT_DECREASE * predicted)
        used, slope = state["used_fraction"], state["slope"]
        shrink = parabola_shrink(slope, actual, self.MIN_SHRINK, self.MAX_SHRINK)
        following = torch.where(ok, (2.0 * used).clamp(max=1.0), 0.5 * used)
        previous = state.get("next_fraction")
        previous = torch.ones_like(used) if previous is None else previous.to(used)
        state["next_fraction"] = torch.where(pending, following, previous)
        if "step_bound" in state:
            length = (state["scale"] * state["step"]).norm(dim=-1)
            last = state.get("accepted_length", torch.zeros_like(length)).to(length)
            state["accepted_length"] = torch.where(ok, length, last)
        fraction = shrink * used
        state["fraction"] = torch.where(
            pending & ~ok, self._subspace_fallback(state, pending & ~ok, fraction), fraction
        )
        return ok

    def _subspace_fallback(self, state: dict, failed: Tensor, fraction: Tensor) -> Tensor:
        """Where a failed trial's next fraction is below :attr:`SUBSPACE_FRACTION`: one direction fewer
        (from the step's first fraction), or, once the one-dimensional direction has failed too, back to
        the full direction from the fraction where it was left; returns the next fractions ``(B,)``."""
        rank = state["rank"]
        none = torch.zeros_like(failed)
        dropped, exhausted = state.get("dropped", none), state.get("exhausted", none)
        low = failed & (fraction < self.SUBSPACE_FRACTION) & ~exhausted
        drop, back = low & (rank > 1), low & (rank == 1) & dropped
        state["left_at"] = torch.where(drop & ~dropped, fraction, state.get("left_at", fraction))
        state["dropped"], state["exhausted"] = dropped | drop, exhausted | back
        full = torch.full_like(rank, torch.iinfo(rank.dtype).max)  # clipped to the pseudo-rank by _direction
        state["rank"] = torch.where(drop, rank - 1, torch.where(back, full, rank))
        fraction = torch.where(drop, state["first_fraction"], fraction)
        return torch.where(back, state["left_at"], fraction)

    def finish(self, state: dict, decision: Tensor) -> None:
        step_keys = ("fraction", "first_fraction", "used_fraction", "slope", "rank", "step_bound", "scale")
        for key in (*step_keys, "dropped", "exhausted", "left_at"):
            state.pop(key, None)


class LevenbergMarquardt(LeastSquaresOptimizer):
    r"""Levenberg-Marquardt step with a fixed damping (DiffTune+ LM, the paper's variant).

    .. math::
        \varepsilon = -\tfrac12\,(G + \mu I)^{-1} g,\qquad \theta \leftarrow P(\theta + \varepsilon).

    ``μ = damping`` is a hyperparameter (the paper uses 0.01 on the Dubins car
    and 20 on the quadrotor); there is no acceptance test.  See
    :class:`AdaptiveLevenbergMarquardt` for the hyperparameter-free version.

    With ``scaling=True`` the damping is Moré's, ``μ D`` instead of ``μ I``, with
    ``D = diag(G)`` kept as its running componentwise maximum over the steps
    (J. J. Moré, "The Levenberg-Marquardt algorithm: implementation and
    theory", 1978): the step is then invariant to a rescaling of the parameters.

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        damping: μ > 0 (default 0.01).
        scaling: damp by ``μ diag(G)`` (Moré) instead of ``μ I`` (default ``False``).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    def __init__(
        self,
        params: Iterable,
        *,
        damping: float = 0.01,
        scaling: bool = False,
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        damping = _positive_float(damping, "damping")
        if not isinstance(scaling, bool):
            raise ValueError(f"'scaling' must be a bool, got {scaling!r}")  # noqa: TRY004
        super().__init__(params, {"damping": damping, "scaling": scaling, "lower": lower, "upper": upper}, **options)

    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        if self.defaults["scaling"]:
            _update_scale(model, state)

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        mu = torch.full_like(model.loss, self.defaults["damping"])
        state["damping"] = mu
        scaled, inv = _scaled_model(model, state)
        step = la.solve_damped(scaled, mu)
        return step if inv is None else step * inv


class AdaptiveLevenbergMarquardt(LeastSquaresOptimizer):
    r"""Levenberg-Marquardt that adapts its own damping: hyperparameter-free and monotone.

    Every trial point is evaluated and judged by the gain ratio

    .. math::
        \rho = \frac{L(\theta) - L(\theta+\varepsilon)}{L(\theta) - \tilde L(\theta+\varepsilon)},

    at most ``max_trials`` trials per step; if all fail θ is kept and the step is marked rejected (the
    next step goes on from the state the last trial left).  Accepted steps never raise the loss.  The
    step is one of four (``trust_region`` and ``dogleg``; ``D`` below is Moré's scaling, ``D = I``
    without it).

    **Trust region, scipy trf's rules** (``trust_region="trf"``; the default ``"auto"`` on a dense
    model, i.e. a ``J``, ``R`` or ``G`` at hand): the Levenberg-Marquardt step
    ``ε = −½ (G + λD)⁻¹ g`` in the region ``‖D^{½} ε‖ ≤ Δ``, as scipy's
    ``least_squares(method="trf")`` takes it without bounds (:func:`trf_trust_region_step`): the
    Gauss-Newton step (``λ = 0``) where ``G`` has full rank and that step fits, else ``λ`` from the
    secular equation ``‖D^{½} ε(λ)‖ = Δ`` to 1 % (at most 10 Newton iterations, warm-started from the
    previous ``λ``) and the step rescaled to length Δ exactly.  With ``ℓ = ‖D^{½} ε‖`` and ``ρ`` as
    above (``ρ = 1`` when neither reduction is positive but both are 0, else 0 where the predicted one
    is not positive): ``ρ < ¼`` sets ``Δ ← ¼ ℓ``; ``ρ > ¾`` with ``ℓ > 0.95 Δ`` sets ``Δ ← 2Δ``; then
    ``λ ← λ · Δ_old / Δ_new``.  The trial is accepted when the loss fell (``L(θ+ε) < L(θ)``, whatever
    ``ρ``; ``eta`` is not used); an inf/NaN trial loss sets ``Δ ← ¼ ℓ`` and keeps ``λ``.
    ``Δ₀ = ‖D^{½} θ₀‖`` (1 where that is 0), ``λ₀ = 0``.  ``λ`` and ``Δ`` are kept in
    ``state["damping"]`` and ``state["radius"]``; ``tau`` is not used.  scipy's ``trf`` scales by
    ``x_scale = 1`` by default, hence ``scaling=False`` here.

    **Gain-ratio damping** (``trust_region=False``; ``"auto"`` on a matrix-free model, where the
    trust-region subproblem, solved on the spectrum of the factor or of ``G``, is not at hand): step
    ``ε = −½ (G + μD)⁻¹ g``.  ``ρ > η``: accept, ``μ ← μ·max(1/3, 1 − (2ρ − 1)³)``, ``ν ← 2``.
    Otherwise (including an inf/NaN trial loss): reject, ``μ ← μ·ν``, ``ν ← 2ν``, and try again within
    the same step (μ keeps its grown value for the next step).  This is Nielsen's rule (H. B. Nielsen,
    "Damping parameter in Marquardt's method", IMM-REP-1999-05; Madsen, Nielsen, Tingleff, "Methods for
    non-linear least squares problems", 2004).  ``μ₀ = τ · max diag(D^{-½} G D^{-½})`` with
    ``τ = 1e-3`` (same references; ``τ`` with Moré's scaling, ``τ · max diag(G)`` without; matrix-free
    ``τ · σ_max²`` by power iteration), which makes it invariant to the scale of the loss.  To change
    the damping rule, subclass and override :meth:`update_damping`.

    **MINPACK's trust region** (``trust_region="minpack"`` or ``True``): Moré's trust-region
    Levenberg-Marquardt as in MINPACK's ``lmder``: ``λ`` from the secular equation to 10 %
    (:func:`trust_region_lm_step`), or the Gauss-Newton step (``λ = 0``) where that is no longer than
    ``1.1 Δ``.  With ``ℓ = ‖D^{½} ε‖``: ``ρ ≤ ¼`` sets ``Δ ← t · min(Δ, 10 ℓ)`` and ``λ ← λ / t``, ``t``
    the minimiser of the parabola through ``L(θ)``, the slope ``gᵀε`` and ``L(θ + ε)`` as a fraction of
    the step, kept in ``[0.1, ½]`` (``½`` when the loss did not rise, ``0.1`` when it rose a hundredfold
    or is not finite); ``ρ ≥ ¾``, or any ``ρ > ¼`` with ``λ = 0``, sets ``Δ ← 2ℓ`` and ``λ ← λ/2``; the
    step is accepted when ``ρ > η``.  ``Δ₀ = TRUST_RADIUS_FACTOR · ‖D^{½} θ₀‖`` (1 where that is 0), cut
    to the length of the first trial step as MINPACK does; the factor is 1, scipy ``trf``'s ``Δ₀``
    (MINPACK's ``factor`` is 100).

    **Dogleg** (``dogleg=True``): Powell's dogleg (:func:`dogleg_step`) in ``‖D^{½} ε‖ ≤ Δ``;
    ``ρ < ¼`` shrinks ``Δ`` to ``¼ ‖D^{½} ε‖``, ``ρ > ¾`` on the boundary doubles it (Nocedal & Wright,
    Algorithm 4.1), the step is accepted when ``ρ > η``; ``Δ₀`` is the length of the first Gauss-Newton
    step (1 if that is zero).

    The explicit trust regions (``"trf"``, ``"minpack"``) refuse a matrix-free model.  Which step a
    problem took last is ``STEP_RULES[state["step_rule"]]``; where ``"auto"`` meets a model of the other
    kind (dense after matrix-free, or back) that rule starts afresh.

    Scaling (default ``False``): Moré's ``D = diag(G)`` (running componentwise maximum), as in
    :class:`LevenbergMarquardt`, makes the steps invariant to a rescaling of the parameters, as
    MINPACK's ``lmder`` and scipy's ``least_squares(method="lm")`` scale them.  ``"auto"`` scales wherever
    ``diag(G)`` is at hand (a dense ``J``, ``R`` or ``G``) and leaves a matrix-free model unscaled;
    ``True`` refuses a matrix-free model.

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        tau: ``μ₀`` of the gain-ratio damping, relative to ``max diag(G)`` (default 1e-3).
        eta: acceptance threshold on ρ of the damping, MINPACK's region and the dogleg (default 1e-3).
        max_trials: trial evaluations per step (default 10).
        scaling: Moré's scaling by ``diag(G)``: ``False`` (default), ``"auto"`` or ``True``.
        dogleg: a dogleg trust-region step (default ``False``; with ``trust_region`` False or ``"auto"``).
        trust_region: ``"auto"`` (default: ``"trf"`` on a dense model, the gain-ratio damping on a
            matrix-free one), ``"trf"``, ``"minpack"`` (``True``) or ``False`` (the gain-ratio damping).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    evaluates_trials = True
    #: ``Δ₀ = TRUST_RADIUS_FACTOR · ‖D^{½} θ₀‖`` for ``trust_region="minpack"`` (scipy trf's 1; MINPACK's 100)
    TRUST_RADIUS_FACTOR = 1.0
    #: the radius rules of ``trust_region``: MINPACK ``lmder``'s, or scipy ``least_squares(method="trf")``'s
    TRUST_REGION_RULES = ("minpack", "trf")
    #: the steps :meth:`prepare` chooses from (``state["step_rule"]`` is the index of this step's)
    STEP_RULES = ("damping", "dogleg", "minpack", "trf")

    def __init__(
        self,
        params: Iterable,
        *,
        tau: float = 1e-3,
        eta: float = 1e-3,
        max_trials: int = 10,
        scaling: bool | str = False,
        dogleg: bool = False,
        trust_region: bool | str = "auto",
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        tau = _positive_float(tau, "tau")
        eta = _positive_float(eta, "eta", allow_zero=True)
        if eta >= 1:
            raise ValueError(f"'eta' must be in [0, 1), got {eta!r}")
        if _positive_int(max_trials, "max_trials") < 1:
            raise ValueError("'max_trials' must be at least 1")
        if not isinstance(scaling, bool) and scaling != "auto":
            raise ValueError(f"'scaling' must be True, False or 'auto', got {scaling!r}")
        if not isinstance(dogleg, bool):
            raise ValueError(f"'dogleg' must be a bool, got {dogleg!r}")  # noqa: TRY004
        if trust_region is True:
            trust_region = "minpack"
        if trust_region is not False and trust_region not in ("auto", *self.TRUST_REGION_RULES):
            raise ValueError(
                f"'trust_region' must be 'auto', 'trf', 'minpack', True (= 'minpack') or False, got {trust_region!r}"
            )
        if dogleg and trust_region in self.TRUST_REGION_RULES:
            raise ValueError("'dogleg' and 'trust_region' are two different steps: set at most one of them")
        super().__init__(
            params,
            {
                "tau": tau,
                "eta": eta,
                "max_trials": max_trials,
                "scaling": scaling,
                "dogleg": dogleg,
                "trust_region": trust_region,
                "lower": lower,
                "upper": upper,
            },
            **options,
        )

    @property
    def max_trials(self) -> int:  # type: ignore[override]
        return self.defaults["max_trials"]

    def _rule(self, model: QuadraticModel) -> str:
        """The step of this model: ``"dogleg"``, ``"trf"``, ``"minpack"`` or ``"damping"`` (the gain-ratio
        damping); ``trust_region="auto"`` gives ``"trf"`` on a dense model and ``"damping"`` on a matrix-free
        one (the trust-region subproblem is solved on the spectrum of the factor or of ``G``)."""
        if self.defaults["dogleg"]:
            return "dogleg"
        rule = self.defaults["trust_region"]
        if rule == "auto":
            return "damping" if la._is_operator(model.factor) else "trf"
        return rule or "damping"

    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        if self.defaults["scaling"]:  # "auto" or True
            _update_scale(model, state, auto=self.defaults["scaling"] == "auto")
        rule = self._rule(model)
        # an int in the state (load_state_dict keeps ints, not strings)
        code = self.STEP_RULES.index(rule)
        if state.get("step_rule", code) != code:  # "auto" met a model of the other kind: start that rule afresh
            for key in ("radius", "damping", "nu", "trust_first_trial", "loss_now"):
                state.pop(key, None)
        state["step_rule"] = code
        if rule == "dogleg":
            if "radius" not in state:
                scaled, _ = _scaled_model(model, state)
                first = la.solve_least_squares(scaled).norm(dim=-1)
                state["radius"] = torch.where(first > 0, first, torch.ones_like(first))
        elif rule == "trf":
            self._prepare_trf(model, theta, state)
        elif rule == "minpack":
            self._prepare_trust_region(model, theta, state)
        elif "damping" not in state:
            scaled, _ = _scaled_model(model, state)
            if la._is_operator(scaled.factor):  # matrix-free: σ_max² ≥ max Gⱼⱼ
                diag = la.largest_singular_value_squared(scaled.factor)
            else:
                diag = scaled.gram_diagonal().amax(-1)
            tiny = torch.finfo(model.loss.dtype).tiny
            state["damping"] = (self.defaults["tau"] * diag).clamp_min(tiny**0.5)
            state["nu"] = torch.full_like(model.loss, 2.0)

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        scaled, inv = _scaled_model(model, state)
        rule = self.STEP_RULES[state["step_rule"]]
        if rule == "dogleg":
            step = dogleg_step(scaled, state["radius"])
        elif rule == "trf":
            step, lam = la.trf_trust_region_step(scaled, state["radius"], state["damping"])
            state["damping"] = lam
        elif rule == "minpack":
            step, lam = la.trust_region_lm_step(scaled, state["radius"], state["damping"])
            state["damping"] = lam
            state["slope"] = la.bdot(scaled.grad, step)
        else:
            step = la.solve_damped(scaled, state["damping"])
        return step if inv is None else step * inv

    def _judge_dogleg(self, state: dict, rho: Tensor, ok: Tensor, pending: Tensor) -> None:
        length = _scaled_norm(state["step"], state)
        radius = state["radius"]
        shrink = ~(rho >= 0.25)
        grow = (rho > 0.75) & (length >= 0.99 * radius)
        new = torch.where(shrink, 0.25 * length, torch.where(grow, 2.0 * radius, radius))
        tiny = torch.finfo(radius.dtype).tiny ** 0.5
        state["radius"] = torch.where(pending, new.clamp_min(tiny), radius)

    def _refuse_matrix_free(self, model: QuadraticModel) -> None:
        if model.factor is not None and not isinstance(model.factor, Tensor):
            rule = self.defaults["trust_region"]
            raise ValueError(
                f"trust_region={rule!r} needs a dense model (J, R or G) for the secular equation; this one is "
                "matrix-free: raise jacobian_limit or use the damped step (trust_region=False)"
            )

    def _prepare_trf(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        self._refuse_matrix_free(model)
        if "radius" not in state:
            state["radius"] = _initial_radius(theta, state, 1.0)
            state["damping"] = torch.zeros_like(model.loss)

    def _judge_trf(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        """scipy ``trf``'s rules for the trial with step length ``ℓ = ‖D^{½} ε‖``: accept when the loss
        fell; the new radius and the warm-started ``λ ← λ Δ/Δ_new``; a non-finite trial only shrinks Δ."""
        length = _scaled_norm(state["step"], state)
        radius, lam = state["radius"], state["damping"]
        finite = torch.isfinite(actual)
        ratio = torch.where(
            predicted > 0,
            actual / torch.where(predicted > 0, predicted, torch.ones_like(predicted)),
            ((predicted == 0) & (actual == 0)).to(actual.dtype),
        )
        grow = (ratio > 0.75) & (length > 0.95 * radius)
        new_radius = torch.where(ratio < 0.25, 0.25 * length, torch.where(grow, 2.0 * radius, radius))
        new_radius = torch.where(finite, new_radius, 0.25 * length)
        tiny = torch.finfo(radius.dtype).tiny ** 0.5
        new_radius = new_radius.clamp_min(tiny)
        new_lam = torch.where(finite, lam * radius / new_radius, lam)
        state["radius"] = torch.where(pending, new_radius, radius)
        state["damping"] = torch.where(pending, new_lam, lam)
        return pending & finite & (actual > 0)

    def _prepare_trust_region(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        self._refuse_matrix_free(model)
        state["loss_now"] = model.loss.clone()
        if "radius" not in state:
            state["radius"] = _initial_radius(theta, state, self.TRUST_RADIUS_FACTOR)
            state["damping"] = torch.zeros_like(model.loss)
            state["trust_first_trial"] = torch.ones_like(model.loss, dtype=torch.bool)

    def _judge_trust_region(self, state: dict, rho: Tensor, actual: Tensor, pending: Tensor) -> None:
        """MINPACK's radius update (``lmder``) from the ratio ``ρ`` of the trial with step length
        ``‖D^{½} ε‖``."""
        length = _scaled_norm(state["step"], state)
        radius = torch.where(
            state["trust_first_trial"] & pending, torch.minimum(state["radius"], length), state["radius"]
        )
        state["trust_first_trial"] = state["trust_first_trial"] & ~pending
        lam, slope, loss = state["damping"], state["slope"], state["loss_now"].to(actual)
        # the minimiser of the parabola through L(θ), its slope gᵀε and L(θ + ε), as a fraction of the step
        temp = torch.where(
            actual >= 0,
            torch.full_like(actual, 0.5),
            0.5 * slope / torch.where(slope + actual < 0, slope + actual, -1.0),
        )
        poor = ~torch.isfinite(actual) | (loss - actual >= 100.0 * loss) | ~(temp >= 0.1)
        temp = torch.where(poor, torch.full_like(temp, 0.1), temp.clamp(max=0.5))
        shrink = ~(rho > 0.25)
        grow = ~shrink & ((rho >= 0.75) | (lam == 0))
        new_radius = torch.where(shrink, temp * torch.minimum(radius, 10.0 * length), radius)
        new_radius = torch.where(grow, 2.0 * length, new_radius)
        new_lam = torch.where(shrink, lam / temp, torch.where(grow, 0.5 * lam, lam))
        tiny = torch.finfo(radius.dtype).tiny ** 0.5
        state["radius"] = torch.where(pending, new_radius.clamp_min(tiny), state["radius"])
        state["damping"] = torch.where(pending, new_lam, lam)

    def update_damping(self, mu: Tensor, nu: Tensor, rho: Tensor, accepted: Tensor) -> tuple[Tensor, Tensor]:
        """New ``(μ, ν)`` (all ``(B,)``) from the gain ratio ``ρ`` and the decision (Nielsen's rule)."""
        r = torch.where(accepted, rho, torch.zeros_like(rho))
        shrink = torch.clamp(1.0 - (2.0 * r - 1.0) ** 3, min=1.0 / 3.0)
        new_mu = torch.where(accepted, mu * shrink, mu * nu)
        new_nu = torch.where(accepted, torch.full_like(nu, 2.0), 2.0 * nu)
        return new_mu, new_nu

    def judge(self, state: dict, predicted: Tensor, actual: Tensor, pending: Tensor) -> Tensor:
        rule = self.STEP_RULES[state["step_rule"]]
        if rule == "trf":
            return self._judge_trf(state, predicted, actual, pending)
        good = (predicted > 0) & torch.isfinite(actual)
        rho = torch.where(
            good,
            actual / torch.where(good, predicted, torch.ones_like(predicted)),
            torch.full_like(predicted, -math.inf),
        )
        ok = pending & good & (rho > self.defaults["eta"]) & (actual >= 0)
        if rule == "dogleg":
            self._judge_dogleg(state, rho, ok, pending)
            return ok
        if rule == "minpack":
            self._judge_trust_region(state, rho, actual, pending)
            return ok
        mu, nu = self.update_damping(state["damping"], state["nu"], rho, ok)
        huge = torch.finfo(mu.dtype).max ** 0.5
        tiny = torch.finfo(mu.dtype).tiny ** 0.5
        state["damping"] = torch.where(pending, mu.clamp(tiny, huge), state["damping"])
        state["nu"] = torch.where(pending, nu.clamp(max=huge), state["nu"])
        return ok


class BFGS(LineSearch):
    r"""BFGS with the DiffTune+ line-search step length (the paper's variant).

    Direction ``d = −H g`` with ``H`` the inverse-Hessian estimate; step length
    from the LS formula with ``g`` replaced by ``d`` (the minimiser of
    ``L̃(θ + αd) = L + α gᵀd + α² dᵀGd``):

    .. math::
        \alpha = -\frac{g^\top d}{2\,d^\top G d},\qquad \theta \leftarrow P(\theta + \alpha d).

    At the next step, with ``s = θ_new − θ_old`` and ``y = g_new − g_old``,
    ``H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ``, ``ρ = 1/(sᵀy)``.  ``H₀ = I``
    (so the first step is the LS step) and just before the first update ``H``
    is rescaled to ``(sᵀy / yᵀy) I`` (Shanno–Phua; Nocedal & Wright eq. 6.20).

    When the curvature ``sᵀy ≤ 0`` the BFGS update is undefined; this variant
    then stops like the paper's: the problem is marked ``state["terminated"]``,
    its status is "stalled" with stop test "curvature" (not "converged": the
    loss is not at a minimum there) and no further steps are taken.  See
    :class:`DampedBFGS` for a version that keeps going.  No acceptance test
    (``safeguard=False``) by default, as in the paper.

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        safeguard: evaluate the trial point and shrink α while the loss rises,
            as :class:`LineSearch` does (default ``False``).
        max_backtracks: reductions of α (default 10).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    def __init__(
        self,
        params: Iterable,
        *,
        safeguard: bool = False,
        max_backtracks: int = 10,
        warm_start: bool = True,
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        super().__init__(
            params,
            safeguard=safeguard,
            max_backtracks=max_backtracks,
            warm_start=warm_start,
            lower=lower,
            upper=upper,
            **options,
        )

    def _curvature_pair(self, state: dict, s: Tensor, y: Tensor, sy: Tensor, update: Tensor) -> tuple[Tensor, Tensor]:
        """Return the mask of problems to update and the ``y`` to use; terminate on ``sᵀy ≤ 0``."""
        bad = update & ~(sy > 0)
        state["terminated"] = state["terminated"] | bad
        self.mark_stalled(state, bad, "curvature")
        return update & ~bad, y

    def prepare(self, model: QuadraticModel, theta: Tensor, state: dict) -> None:
        super().prepare(model, theta, state)
        batch, p = model.grad.shape
        if "inv_hessian" not in state:
            eye = torch.eye(p, dtype=theta.dtype, device=theta.device)
            state["inv_hessian"] = eye.expand(batch, p, p).clone()
            state["n_updates"] = torch.zeros(batch, dtype=torch.long, device=theta.device)
            state["terminated"] = torch.zeros(batch, dtype=torch.bool, device=theta.device)
        elif "prev_theta" in state:
            s = theta - state["prev_theta"]
            y = model.grad - state["prev_grad"]
            update = (s != 0).any(-1) & ~state["terminated"]
            sy = la.bdot(s, y)
            update, y = self._curvature_pair(state, s, y, sy, update)
            if update.any():
                sy = la.bdot(s, y)
                safe_sy = torch.where(update, sy, torch.ones_like(sy))
                H = state["inv_hessian"]
                first = update & (state["n_updates"] == 0)
                if first.any():
                    yy = la.bdot(y, y)
                    gamma = torch.where(
                        first & (yy > 0), safe_sy / torch.where(yy > 0, yy, torch.ones_like(yy)), torch.ones_like(yy)
                    )
                    eye = torch.eye(p, dtype=H.dtype, device=H.device)
                    H = torch.where(first[:, None, None], gamma[:, None, None] * eye, H)
                rho = 1.0 / safe_sy
                eye = torch.eye(p, dtype=H.dtype, device=H.device)
                left = eye - rho[:, None, None] * s[:, :, None] * y[:, None, :]
                newH = left @ H @ left.transpose(-1, -2) + rho[:, None, None] * s[:, :, None] * s[:, None, :]
                newH = la.symmetrize(newH)
                state["inv_hessian"] = torch.where(update[:, None, None], newH, state["inv_hessian"])
                state["n_updates"] = state["n_updates"] + update.long()
        state["prev_theta"] = theta.clone()
        state["prev_grad"] = model.grad.clone()

    def direction(self, model: QuadraticModel, state: dict) -> Tensor:
        d = -la.bmv(state["inv_hessian"], model.grad)
        # H is positive definite in exact arithmetic; fall back to −g if round-off says otherwise
        descent = la.bdot(model.grad, d) < 0
        return torch.where(descent[:, None], d, -model.grad)

    def compute_step(self, model: QuadraticModel, state: dict) -> Tensor:
        d = self.direction(model, state)
        # pinned components were zeroed in g (and hence in G); zero them in d too
        d = torch.where(model.grad == 0, torch.zeros_like(d), d)
        return self._scaled_step(model, d, state)


class DampedBFGS(BFGS):
    r"""BFGS with Powell damping and a safeguarded LS step: never stops early.

    As :class:`BFGS`, but when the curvature is weak or negative the secant
    pair is damped (Powell 1978; Nocedal & Wright, Procedure 18.2): with
    ``B = H⁻¹``,

    .. math::
        \phi = \begin{cases}1 & s^\top y \ge 0.2\,s^\top B s\\
        \dfrac{0.8\,s^\top B s}{s^\top B s - s^\top y} & \text{otherwise}\end{cases},
        \qquad y \leftarrow \phi\,y + (1-\phi)\,B s,

    which keeps ``sᵀy ≥ 0.2 sᵀBs > 0`` and ``H`` positive definite.  The trial
    point is evaluated and α shrunk while the loss rises, as in :class:`LineSearch`
    (``safeguard=True``, at most ``max_backtracks`` times); if every trial fails, ``H`` is reset
    to ``I`` so the next step is an LS step.

    Args:
        params: parameters or param groups (groups may set ``lower``/``upper``).
        max_backtracks: reductions of α (default 10).
        warm_start: as in :class:`LineSearch` (default ``True``).
        **options: the base's options (``ftol``, ``xtol``, ``gtol``, ``robust``,
            ``weights``, ``projection``; see :class:`LeastSquaresOptimizer`).
    """

    def __init__(
        self,
        params: Iterable,
        *,
        max_backtracks: int = 10,
        warm_start: bool = True,
        lower: Any = -math.inf,
        upper: Any = math.inf,
        **options: Any,
    ):
        LineSearch.__init__(
            self,
            params,
            safeguard=True,
            max_backtracks=max_backtracks,
            warm_start=warm_start,
            lower=lower,
            upper=upper,
            **options,
        )

    def _curvature_pair(self, state: dict, s: Tensor, y: Tensor, sy: Tensor, update: Tensor) -> tuple[Tensor, Tensor]:
        H = state["inv_hessian"]
        Bs = torch.linalg.solve(H, s.unsqueeze(-1)).squeeze(-1)
        sBs = la.bdot(s, Bs)
        weak = sy < 0.2 * sBs
        denom = torch.where(weak, sBs - sy, torch.ones_like(sy))
        phi = torch.where(weak, 0.8 * sBs / denom, torch.ones_like(sy))
        y = phi[:, None] * y + (1.0 - phi)[:, None] * Bs
        update = update & (la.bdot(s, y) > 0) & torch.isfinite(y).all(-1)
        return update, y

    def finish(self, state: dict, decision: Tensor) -> None:
        super().finish(state, decision)
        failed = decision == REJECTED
        if failed.any():
            p = state["inv_hessian"].shape[-1]
            eye = torch.eye(p, dtype=state["inv_hessian"].dtype, device=state["inv_hessian"].device)
            state["inv_hessian"] = torch.where(failed[:, None, None], eye, state["inv_hessian"])
            state["n_updates"] = torch.where(failed, torch.zeros_like(state["n_updates"]), state["n_updates"])
