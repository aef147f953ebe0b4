"""TensorBoard logging of a tuning run: one scalar set per iteration.

Tags (``step`` = iteration, 0 = the initial gains):

- ``tracking/loss``, ``tracking/rmse``: the loss and RMSE (the mean over trials
  when each trial has gains of its own; then also ``tracking/loss_std``, ``tracking/rmse_std``);
- ``gains/<name>``: every gain element by name (``gains/k_p``, ``gains/k_x[0]``, ...; trial mean);
- ``optimizer/lr``, ``optimizer/momentum`` (stock optimizers), ``optimizer/step_length``
  (LS, BFGS), ``optimizer/damping`` (LM variants), ``optimizer/step_norm``;
- ``reduction/predicted`` (the local quadratic model's ``L − L̃(θ+ε)``),
  ``reduction/actual`` (``L(θ) − L(θ+ε)``), ``reduction/ratio``;
- ``steps/accepted`` (1 or 0; the fraction with per-trial steps), ``steps/accepted_total``,
  ``steps/rejected_total``;
- ``diagnostics/spectral_radius_max``, ``diagnostics/unstable_fraction`` (the model-trust
  diagnostic), ``diagnostics/gain_ratio``, ``diagnostics/gradient_cosine``,
  ``diagnostics/model_reducible`` (the stopping measures); the text ``run/status`` names the
  status and the test that ended the run;
- ``margins/delay_margin_samples``, ``margins/gain_margin_lower``, ``margins/gain_margin_upper``,
  ``margins/spectral_radius_max``: the stability margins of the initial (step 0) and the tuned
  gains (the last step), measured on the nominal plant at the end of the run.

Reductions and losses are those the optimizer minimises (summed over trials
that share the gains).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from .tuner import Tuner

_OPTIMIZER_KEYS = ("lr", "momentum", "step_length", "damping", "step_norm", "backtracks")
#: The model-trust diagnostic and the stopping measures of every step record (see Tuner.run).
_DIAGNOSTIC_KEYS = ("spectral_radius_max", "unstable_fraction", "gain_ratio", "gradient_cosine", "model_reducible")


def _scalar(value: Any) -> float | None:
    """A loggable float (the mean of a per-trial tensor), or ``None``."""
    if value is None or isinstance(value, str):
        return None
    if isinstance(value, torch.Tensor):
        if value.numel() == 0:
            return None
        value = value.double().nanmean() if value.is_floating_point() else value.double().mean()
        return float(value)
    if isinstance(value, (bool, int, float)):
        return float(value)
    if isinstance(value, (tuple, list)) and value and all(isinstance(v, str) for v in value):
        return None
    return None


def _accepted(record: dict) -> float | None:
    decision = record.get("decision")
    if isinstance(decision, str):
        return 1.0 if decision == "accepted" else 0.0
    if isinstance(decision, (tuple, list)) and decision:
        return sum(d == "accepted" for d in decision) / len(decision)
    return _scalar(record.get("accepted"))


class Recorder:
    """Writes the TensorBoard scalars of a run into ``log_dir``; a no-op when disabled.

    ``purge_step`` (on resume) tells TensorBoard to drop events of an earlier
    writer at that step and later, so a resumed run shows no duplicates.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self, log_dir: Path | None, enabled: bool = True, purge_step: int | None = None, flush_secs: int = 10
    ) -> None:
        self.writer = None
        self._accepted_total = 0.0
        self._rejected_total = 0.0
        if enabled and log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step, flush_secs=flush_secs)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add(self, tag: str, value: float | None, step: int) -> None:
        if value is not None and math.isfinite(value):
            self.writer.add_scalar(tag, value, step)

    def restore_totals(self, tuner: Tuner) -> None:
        """Recount accepted/rejected steps from ``tuner.step_info`` (after a resume)."""
        self._accepted_total = self._rejected_total = 0.0
        for record in tuner.step_info:
            accepted = _accepted(record)
            if accepted is not None:
                self._accepted_total += accepted
                self._rejected_total += 1.0 - accepted

    def log_iteration(self, tuner: Tuner, iteration: int) -> None:
        if self.writer is None:
            return
        it = tuner.history[iteration]
        per_trial = tuner.per_trial
        loss = it.loss if per_trial else it.loss.sum(-1)
        self._add("tracking/loss", _scalar(loss), iteration)
        self._add("tracking/rmse", _scalar(it.rmse), iteration)
        if per_trial and it.loss.numel() > 1:
            self._add("tracking/loss_std", float(it.loss.double().std()), iteration)
            self._add("tracking/rmse_std", float(it.rmse.double().std()), iteration)
        gains = it.gains if it.gains.ndim == 1 else it.gains.double().mean(0)
        for name, value in zip(tuner.controller.gain_names(), gains.tolist()):
            self._add(f"gains/{name}", value, iteration)
        if tuner.status not in ("running", "not_started"):  # which test ended the run
            self.writer.add_text("run/status", f"{tuner.status} ({tuner.stop_test}): {tuner.message}", iteration)
        if iteration == 0 or not tuner.step_info:
            for key in _DIAGNOSTIC_KEYS:
                self._add(f"diagnostics/{key}", _scalar(tuner.initial_info.get(key)), iteration)
            return
        record = tuner.step_info[-1]
        for key in _OPTIMIZER_KEYS:
            self._add(f"optimizer/{key}", _scalar(record.get(key)), iteration)
        for key in _DIAGNOSTIC_KEYS:
            self._add(f"diagnostics/{key}", _scalar(record.get(key)), iteration)
        predicted = _scalar(record.get("predicted_reduction"))
        actual = _scalar(record.get("actual_reduction"))
        self._add("reduction/predicted", predicted, iteration)
        self._add("reduction/actual", actual, iteration)
        if predicted is not None and actual is not None and predicted != 0:
            self._add("reduction/ratio", actual / predicted, iteration)
        accepted = _accepted(record)
        if accepted is not None:
            self._accepted_total += accepted
            self._rejected_total += 1.0 - accepted
            self._add("steps/accepted", accepted, iteration)
            self._add("steps/accepted_total", self._accepted_total, iteration)
            self._add("steps/rejected_total", self._rejected_total, iteration)

    def log_margins(self, margins: dict | None, iteration: int) -> None:
        """The ``margins`` of results.json (``initial``/``final``) at steps 0 and ``iteration``."""
        if self.writer is None or not margins:
            return
        for step, key in ((0, "initial"), (iteration, "final")):
            values = margins[key]
            gain = values.get("gain_margin") or {}
            for tag, value in (
                ("delay_margin_samples", values.get("delay_margin_samples")),
                ("gain_margin_lower", gain.get("lower")),
                ("gain_margin_upper", gain.get("upper")),
                ("spectral_radius_max", values.get("spectral_radius_max")),
            ):
                self._add(f"margins/{tag}", _scalar(value), step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
