"""The Tuner's safeguards: guards that admit or refuse the step just taken, and the halving they share.

A guard looks at a :class:`GuardTrial` (the evaluations before and after a step, per tuning
problem) and says which problems it refuses (:meth:`Guard.refuses`) and, in its
:attr:`Guard.crossed` phrase, what a refused step did.  :func:`backtrack` halves the refused
problems' steps toward their previous gains, one guard after the other, up to
``max_backtracks`` halvings in all; what is still refused then is frozen (per-trial gains) or
undone, ending the run (shared gains), with the guard's :attr:`Guard.cause` as the stop test.
A new guard (a delay margin, say) is one more :class:`Guard` in the list the Tuner passes.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .diagnostics import SUSTAINED_FRACTION

if TYPE_CHECKING:
    from .tuner import Evaluation, Tuner

#: What a step across the model's stability margin did.
MARGIN_CROSSED = (
    "took the loop across the model's stability margin (the loss rose and the spectral radius of "
    "the closed-loop step Jacobians went above 1 along bounded states)"
)


@dataclass
class GuardTrial:
    """A step a guard judges: the accepted iterate ``before``, the gains taken ``after``, the tuner."""

    tuner: Tuner
    before: Evaluation
    after: Evaluation
    active: Tensor  #: ``(P,)``: the problems still tuning (only these can be refused)


class Guard(abc.ABC):
    """Admits or refuses, per problem, a step the optimizer took."""

    #: the stop test of a problem whose shortest step this guard still refuses
    cause: str = "stability_limit"
    #: whether :meth:`refuses` reads the sensitivities at ``after`` (they are propagated for it)
    needs_sensitivities: bool = False
    #: what a refused step did, after "the step" (for messages)
    crossed: str = ""
    #: whether a refused direction becomes a bound the Tuner keeps (the problem goes on) instead of a stop
    keeps_limit: bool = False
    #: the limit such a guard keeps, for messages ("the stability limit")
    limit: str = ""

    @abc.abstractmethod
    def refuses(self, trial: GuardTrial) -> Tensor:
        """``(P,)``: the problems whose step this guard does not admit (each subclass says which)."""


class DivergenceGuard(Guard):
    """Refuses a step after which the closed loop blows up (a non-finite loss along the rollout)."""

    crossed = "made the closed loop blow up"

    def refuses(self, trial: GuardTrial) -> Tensor:
        return trial.tuner.unusable(trial.after)


class MarginGuard(Guard):
    """Refuses a step that raises the loss *and* takes the model's closed loop from trusted to locally
    unstable along bounded states (:func:`~difftune_torch.diagnostics.check_model_trust`): a step into
    instability that has not blown up yet.  A step that lowers the loss is always admitted."""

    needs_sensitivities = True
    crossed = MARGIN_CROSSED

    def refuses(self, trial: GuardTrial) -> Tensor:
        tuner = trial.tuner
        before, after = trial.before.sensitivities.trust, trial.after.sensitivities.trust
        if before is None or after is None:
            return torch.zeros_like(trial.active)
        rose = ~(
            tuner.problem_loss(trial.after.sensitivities.loss) <= tuner.problem_loss(trial.before.sensitivities.loss)
        )
        return tuner.problem_mask(after.untrusted) & ~tuner.problem_mask(before.untrusted) & rose


class StabilityLimitGuard(Guard):
    """For a model that is the plant's exact step (:attr:`System.is_plant_step`): refuses a step after which
    the loop itself is locally unstable on most of the run (``ρ(A_k) > 1`` on at least
    :data:`~difftune_torch.diagnostics.SUSTAINED_FRACTION` of the samples) where it was not before.  The
    limit is kept: the gains the step moved stay, from then on, on the stable side of where it was refused."""

    needs_sensitivities = True
    keeps_limit = True
    limit = "the stability limit"
    crossed = (
        "took the loop past its stability limit (the spectral radius of the plant's closed-loop step above 1 "
        "on most samples)"
    )

    def refuses(self, trial: GuardTrial) -> Tensor:
        tuner = trial.tuner
        before, after = trial.before.sensitivities.unstable_fraction, trial.after.sensitivities.unstable_fraction
        if not tuner.model.is_plant_step or before is None or after is None:
            return torch.zeros_like(trial.active)

        def unstable(fraction: Tensor) -> Tensor:
            return tuner.problem_mask(~(fraction < SUSTAINED_FRACTION))  # a diverged trial (NaN) counts

        return unstable(after) & ~unstable(before)


@dataclass
class Refusal:
    """What :func:`backtrack` left refused: the problems, the guard that refused them, the halvings made."""

    problems: Tensor
    guard: Guard | None
    backtracks: int
    #: ``(P,)``: problems whose step a guard that keeps its limit refused (they go on, at the gains admitted)
    kept: Tensor | None = None
    #: ``(P, p)``: the refused steps of those problems (the directions the kept limit closes)
    kept_steps: Tensor | None = None
    #: the :attr:`Guard.limit` of each guard that kept a limit
    kept_limits: list[str] = field(default_factory=list)


def backtrack(tuner: Tuner, previous: Evaluation, guards: list[Guard], max_backtracks: int) -> Refusal:
    """Halve the steps each guard refuses (every guard in turn, ``max_backtracks`` halvings in all)."""
    active = tuner.active_mask(previous.gains.device)
    backtracks = 0
    count = active.shape[0]
    kept = torch.zeros_like(active)
    kept_steps = torch.zeros_like(previous.gains.reshape(count, -1))
    kept_limits: list[str] = []
    for guard in guards:
        while True:
            after = tuner.evaluate(sensitivities=guard.needs_sensitivities)
            refused = guard.refuses(GuardTrial(tuner, previous, after, active)) & active
            theta = tuner.controller.gains_vector()
            step = theta - previous.gains
            if guard.keeps_limit:
                first = refused & ~kept
                kept_steps = torch.where(first[:, None], step.reshape(count, -1), kept_steps)
                kept |= refused
                if refused.any() and guard.limit not in kept_limits:
                    kept_limits.append(guard.limit)
            if not refused.any() or backtracks >= max_backtracks:
                break
            moving = refused & (step != 0).reshape(refused.shape[0], -1).any(-1)
            if not moving.any():
                break
            half = previous.gains + 0.5 * step
            if tuner.per_trial:
                half = torch.where(moving[:, None], half, theta)
            tuner.controller.set_gains_vector(half)
            backtracks += 1
        if refused.any() and guard.keeps_limit:  # even the shortest step crosses: stay at the previous gains
            theta = tuner.controller.gains_vector()
            tuner.controller.set_gains_vector(
                torch.where(refused[:, None], previous.gains, theta) if tuner.per_trial else previous.gains
            )
        elif refused.any():
            return Refusal(refused, guard, backtracks, kept, kept_steps, kept_limits)
    return Refusal(torch.zeros_like(active), None, backtracks, kept, kept_steps, kept_limits)


def keep_limit(tuner: Tuner, refusal: Refusal) -> list[int]:
    """Keep the limit a guard found, as ``(P, p)`` bounds in ``tuner.kept_bounds`` (the limit's name in
    ``tuner.kept_limits``); returns the problems it holds.  The bounds: each gain the refused step moved may not pass,
    from now on, the value it has now (the gains admitted), on the side the step went.  A least-squares
    optimizer gets them in its param groups (one gain per group), so that its projected gradient, and its
    ``gtol`` test, see them."""
    theta = tuner.controller.gains_vector().reshape(refusal.kept.shape[0], -1)
    lower, upper = tuner.bounds()
    rows, step = refusal.kept[:, None], refusal.kept_steps
    upper = torch.where(rows & (step > 0), torch.minimum(upper, theta), upper)
    lower = torch.where(rows & (step < 0), torch.maximum(lower, theta), lower)
    if tuner._least_squares:
        controller = tuner.controller
        lows, ups = (controller.unflatten_gains(b if tuner.per_trial else b[0]) for b in (lower, upper))
        names = {id(getattr(controller, name)): name for name in lows}
        for group in tuner.optimizer.param_groups:
            if len(group["params"]) == 1 and id(group["params"][0]) in names:
                name = names[id(group["params"][0])]
                group["lower"], group["upper"] = lows[name].clone(), ups[name].clone()
    tuner.kept_bounds = (lower, upper)
    tuner.kept_limits += [name for name in refusal.kept_limits if name not in tuner.kept_limits]
    return torch.nonzero(refusal.kept).flatten().tolist()


def clamp_to(controller, bounds: tuple[Tensor, Tensor] | None) -> None:
    """Clamp the controller's gains onto ``bounds`` (``(P, p)``; ``None``: nothing to do)."""
    if bounds is None:
        return
    lower, upper = bounds
    theta = controller.gains_vector()
    clamped = torch.minimum(torch.maximum(theta.reshape(lower.shape), lower), upper).reshape(theta.shape)
    if not torch.equal(clamped, theta):
        controller.set_gains_vector(clamped)
