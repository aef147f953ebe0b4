"""A :class:`~difftune_torch.Tuner`'s checkpoint: what :meth:`Tuner.state_dict` saves and how it is restored."""

from __future__ import annotations

import random
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np
import torch

from ._stopping import Problem
from .diagnostics import check_model_trust
from .sensitivity import Sensitivities

if TYPE_CHECKING:
    from .tuner import Tuner

#: The fields of :class:`Sensitivities` a checkpoint keeps (the per-step sensitivities are dropped).
SENSITIVITY_FIELDS = ("loss", "state_loss", "rmse", "grad", "gram", "diverged")
#: Optional fields a checkpoint keeps when present (older checkpoints lack them).
OPTIONAL_SENSITIVITY_FIELDS = ("spectral_radius_max", "unstable_fraction", "unstable_growth", "factor", "qtr")


def tuner_state(tuner: Tuner) -> dict:
    """Everything :func:`restore_tuner` needs to continue ``tuner``'s run exactly."""
    current = None
    if tuner._current is not None:
        sens = tuner._current.sensitivities
        kept = [n for n in SENSITIVITY_FIELDS + OPTIONAL_SENSITIVITY_FIELDS if getattr(sens, n) is not None]
        current = {"gains": tuner._current.gains.clone(), **{n: getattr(sens, n).detach().clone() for n in kept}}
    return {
        "gains": tuner.controller.gains_vector(),
        "optimizer": tuner.optimizer.state_dict(),
        "history": {key: [getattr(it, key) for it in tuner.history] for key in ("gains", "loss", "rmse")},
        "current": current,
        "step_info": list(tuner.step_info),
        "initial_info": dict(tuner.initial_info),
        "status": tuner.status,
        "message": tuner.message,
        "stop_test": tuner.stop_test,
        "problems": [asdict(p) for p in tuner.problems],
        "elapsed": tuner._elapsed,
        "kept_bounds": tuner.kept_bounds,
        "kept_limits": list(tuner.kept_limits),
        "counts": {"rollouts": tuner.num_rollouts, "propagations": tuner.num_propagations},
        "rng": _rng_state(),
    }


def restore_tuner(tuner: Tuner, state: dict) -> None:
    """Put ``tuner`` where :func:`tuner_state` left it: the run continues as if it had never stopped."""
    from .tuner import Evaluation, Iterate

    like = tuner.controller.gains_vector()  # a checkpoint is read onto the CPU: back to the gains' device
    device = like.device
    tuner.controller.set_gains_vector(state["gains"].to(like))
    tuner.optimizer.load_state_dict(state["optimizer"])
    hist = state["history"]
    tuner.history = [Iterate(*(t.to(device) for t in row)) for row in zip(hist["gains"], hist["loss"], hist["rmse"])]
    tuner._current = tuner._cache = None
    current = state.get("current")
    if current is not None:
        fields = [n for n in SENSITIVITY_FIELDS + OPTIONAL_SENSITIVITY_FIELDS if n in current]
        sens = Sensitivities(**{n: current[n].to(device) for n in fields})
        sens.trust = check_model_trust(sens, exact_model=tuner.model.is_plant_step)
        tuner._current = tuner._cache = Evaluation(current["gains"].to(device), None, sens)
    tuner.step_info = list(state["step_info"])
    tuner.initial_info = dict(state.get("initial_info", {}))
    tuner.status, tuner.message, tuner.stop_test = state["status"], state["message"], state.get("stop_test")
    tuner.problems = _problems(state.get("problems"))
    if not tuner.problems and tuner.history:  # a checkpoint from before the per-problem tests: start afresh
        tuner._reopen()
        for problem in tuner.problems if tuner.status != "running" else ():
            problem.status = tuner.status
    tuner._elapsed = float(state["elapsed"])
    counts = state.get("counts", {})
    tuner.num_rollouts, tuner.num_propagations = counts.get("rollouts", 0), counts.get("propagations", 0)
    kept = state.get("kept_bounds")
    tuner.kept_bounds = None if kept is None else tuple(b.to(device) for b in kept)
    tuner.kept_limits = list(state.get("kept_limits", ["the stability limit"] if kept is not None else []))
    _set_rng_state(state["rng"])


def _problems(saved) -> list[Problem]:
    """The problems of a checkpoint: a list of records, or (older ones) a dict of per-problem lists."""
    if saved is None:
        return []
    if isinstance(saved, dict):
        keys = ("status", "test", "message", "frozen", "collapsed")
        return [Problem(*row) for row in zip(*(saved.get(k, [0] * len(saved["status"])) for k in keys))]
    return [Problem(**record) for record in saved]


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
