"""How a problem is run: the trial count, per-trial gains and compilation, with one owner.

:class:`RunOptions` is read from the config once (:meth:`RunOptions.from_config`, by the
builder) and handed to the parts that need it: the rollout, the EKF loop and the
:class:`~difftune_torch.tuner.Tuner`.  A part built by hand without it derives it once, with
:meth:`RunOptions.infer`, from the tensors it is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import Tensor

from .controllers.base import Controller
from .trajectories.base import ReferenceSamples


@dataclass(frozen=True)
class RunOptions:
    """``trials`` closed loops are simulated together (the batch ``B``); with ``per_trial`` each
    has its own gains (``B`` tuning problems, :meth:`Controller.batch_gains
    <difftune_torch.controllers.base.Controller.batch_gains>`), else they share the gains and
    their losses add up.  ``compile`` compiles the closed loop (plant or EKF loop) and the
    sensitivities' Jacobians.
    """

    trials: int = 1
    per_trial: bool = False
    compile: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"RunOptions: trials must be an integer >= 1, got {self.trials!r}")
        for name in ("per_trial", "compile"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RunOptions: {name} must be a bool, got {getattr(self, name)!r}")

    @classmethod
    def from_config(cls, cfg: Any) -> RunOptions:
        """``trials``, ``per_trial`` and ``compile`` of the run config ``cfg``; with ``per_trial`` unset
        (null), gains are per trial whenever there are several trials."""
        trials = int(cfg.trials)
        per_trial = cfg.get("per_trial")
        per_trial = trials > 1 if per_trial is None else bool(per_trial)
        return cls(trials=trials, per_trial=per_trial, compile=bool(cfg.compile))

    @classmethod
    def infer(
        cls, controller: Controller, x0: Tensor, reference: ReferenceSamples, compile: bool = False
    ) -> RunOptions:
        """The options a problem built by hand implies: ``trials`` the common leading dimension of ``x0``
        ``(B, n)``, the reference ``(B, N, ...)`` and the controller's per-trial gains (1 when all are
        shared; :func:`batch_size_of`), ``per_trial`` whether the controller's gains are per trial."""
        trials = batch_size_of(x0, reference, controller, x0.shape[-1])
        return cls(trials=trials, per_trial=controller.num_trials is not None, compile=bool(compile))

    def checked(self, controller: Controller, x0: Tensor, reference: ReferenceSamples) -> RunOptions:
        """``self``, after checking that the controller and the tensors fit: gains per trial exactly when
        :attr:`per_trial` (for :attr:`trials` trials), and ``x0`` and the reference either shared or
        with :attr:`trials` rows.  A ``ValueError`` says what disagrees."""
        gains = "shared gains" if controller.num_trials is None else f"gains for {controller.num_trials} trial(s)"
        if (controller.num_trials is not None) != self.per_trial or controller.num_trials not in (None, self.trials):
            raise ValueError(
                f"{self} does not fit the controller, which has {gains} "
                "(controller.batch_gains(trials) gives every trial its own gains)"
            )
        rows = {"x0": x0.shape[0] if x0.ndim == 2 else 1}
        ref_state = reference["state"]
        rows["the reference"] = ref_state.shape[0] if ref_state.ndim == 3 else 1
        for name, count in rows.items():
            if count not in (1, self.trials):
                raise ValueError(f"{self}: {name} has {count} trials")
        return self


def batch_size_of(x0: Tensor, reference: ReferenceSamples, controller: Controller, state_dim: int) -> int:
    """The common trial count implied by ``x0``, the reference and the controller's gains."""
    candidates = {1}
    if x0.ndim == 2:
        candidates.add(x0.shape[0])
    ref_state = reference["state"]
    if ref_state.ndim == 3:
        candidates.add(ref_state.shape[0])
    if controller.num_trials is not None:
        candidates.add(controller.num_trials)
    if len(candidates - {1}) > 1:
        raise ValueError(
            f"inconsistent trial counts: x0 {tuple(x0.shape)}, reference {tuple(ref_state.shape)}, "
            f"controller gains for {controller.num_trials} trials"
        )
    if x0.shape[-1] != state_dim:
        raise ValueError(f"x0 has {x0.shape[-1]} entries, the system has {state_dim} states")
    return max(candidates)
