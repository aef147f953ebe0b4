"""The ``results.json`` payload of a run: what was tuned, how it ended, and the histories."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from .controllers.base import Controller
from .tuner import TuningResult

__all__ = ["deployability_summary", "results_summary", "rmse_unit", "write_results"]


def results_summary(cfg: DictConfig, experiment, result: TuningResult) -> dict[str, Any]:
    """The results.json payload of ``result``, a run of ``experiment`` configured by ``cfg``.

    Losses and RMSEs are means over the trials; with per-trial gains and several
    trials, their spread (``*_std``) and the gains' mean and std are added.
    """
    controller = experiment.controller
    per_trial = experiment.options.per_trial
    loss = result.loss_history if per_trial else result.total_loss_history.unsqueeze(-1)
    rmse = result.rmse_history
    out: dict[str, Any] = {
        "experiment": experiment.name,
        "optimizer": cfg.optimizer.name,
        "iterations": result.iterations,
        "status": result.status,
        "stop_test": result.stop_test,
        "message": result.message,
        "frozen_trials": result.frozen_trials,
        "gain_names": result.gain_names,
        "initial_rmse": _mean(rmse[0]),
        "final_rmse": _mean(rmse[-1]),
        "rmse_history": [_mean(r) for r in rmse],
        "loss_history": [_mean(v) for v in loss],
        "initial_gains": _named(controller, result.initial_gains),
        "gains": _named(controller, result.final_gains),
        "rmse_unit": rmse_unit(experiment),
        "wall_time_s": result.wall_time_s,
        "trials": cfg.trials,
        "seed": cfg.seed,
        "steps": _step_counts(result.step_info),
        "rollouts": result.num_rollouts,
        "propagations": result.num_propagations,
    }
    if per_trial and loss.shape[-1] > 1:
        out["loss_history_mean"] = [_mean(v) for v in loss]
        out["loss_history_std"] = [float(v.std()) for v in loss]
        final = result.final_gains
        out["gains_mean"] = _named(controller, final.mean(0))
        out["gains_std"] = _named(controller, final.std(0))
        out["final_rmse_std"] = float(rmse[-1].std())
    return out


def write_results(summary: dict[str, Any], path: Path) -> Path:
    """``summary`` as indented JSON; non-finite floats are written as strings (``"nan"``, ``"inf"``)."""
    path = Path(path)
    text = json.dumps(finite_json(summary), indent=2)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # written whole, then renamed: never a partial file
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def rmse_unit(experiment) -> str | None:
    """The unit of the RMSE: that of the loss-weighted states when they share one
    (``System.state_units``), else None (no unit printed)."""
    model = experiment.model
    units = tuple(getattr(model, "state_units", ()) or ())
    if len(units) != model.state_dim:
        return None
    index, _ = experiment.loss.weighted_indices(model.state_dim)
    found = {units[i] for i in index.tolist()}
    return found.pop() if len(found) == 1 and "" not in found else None


def _step_counts(step_info: list[dict]) -> dict[str, int]:
    """How many steps were accepted, rejected, or found converged (per trial, summed)."""
    counts = {"accepted": 0, "rejected": 0, "converged": 0}
    for record in step_info:
        decision = record.get("decision", "accepted")
        for d in (decision,) if isinstance(decision, str) else decision:
            counts[d] = counts.get(d, 0) + 1
    return counts


def _mean(value: torch.Tensor) -> float:
    return float(value.double().mean())


def _named(controller: Controller, theta: torch.Tensor) -> dict[str, Any]:
    """``{gain name: value}``; vector gains become lists, per-trial gains lists per trial."""
    out = {}
    for name, value in controller.unflatten_gains(theta).items():
        value = value.detach().cpu()
        out[name] = value.item() if value.ndim == 0 else value.tolist()
    return out


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by its string ('inf', 'nan'): strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def deployability_summary(cfg: DictConfig, experiment, initial_gains: torch.Tensor, final_gains: torch.Tensor) -> dict:
    """What tells whether the tuned gains survive the real system, measured on the nominal plant.

    ``initial_rmse_nominal`` / ``final_rmse_nominal`` (the nominal plant's RMSE, beside an
    ensemble's mean); ``margins.initial`` / ``margins.final`` (:func:`~difftune_torch.margins.stability_margins`,
    unless ``logging.margins`` is off); ``heldout.initial`` / ``heldout.final`` with
    ``experiment.ensemble.heldout``; ``members`` (the members tuned together). Per-trial gains
    are measured at their mean over the trials.
    """
    from .delayed_plant import delayed_rollout
    from .margins import shared_copy, stability_margins, tracking_rmse

    nominal = experiment.nominal
    if nominal is None:
        return {}
    initial = initial_gains.reshape(-1, initial_gains.shape[-1]).double().mean(0).to(initial_gains)
    final = final_gains.reshape(-1, final_gains.shape[-1]).double().mean(0).to(final_gains)
    out: dict[str, Any] = {}
    with torch.no_grad():
        for key, gains in (("initial_rmse_nominal", initial), ("final_rmse_nominal", final)):
            controller = shared_copy(nominal.controller, gains)
            trajectory = delayed_rollout(
                nominal.plant, controller, nominal.reference, nominal.x0, nominal.times, nominal.delay
            )
            out[key] = float(tracking_rmse(nominal.loss, trajectory)[0])
        if cfg.logging.get("margins", True):
            common = (nominal.plant, nominal.controller, nominal.reference, nominal.x0, nominal.times, nominal.loss)
            compile = experiment.options.compile
            before = stability_margins(*common, gains=initial, model=nominal.model, compile=compile)
            after = stability_margins(
                *common, gains=final, model=nominal.model, initial_rmse=before.rmse, compile=compile
            )
            out["margins"] = {"initial": before.as_dict(), "final": after.as_dict()}
        if experiment.heldout is not None:
            out["heldout"] = {"initial": experiment.heldout(initial), "final": experiment.heldout(final)}
    if experiment.members is not None:
        out["members"] = [member.as_dict() for member in experiment.members]
    return out
