"""Tuning from logged data: read recorded experiments, validate them, take one step per experiment, write gains.

A *recording* is one closed-loop experiment on a real (or any) system: the
sample times, the states the controller saw (measured or estimated), the
references, the controls applied, and the gains that were used. The
sensitivities run along the logged states with the *nominal model's*
Jacobians (:func:`~difftune_torch.sensitivity.propagate_sensitivities`), so no
simulator of the real system is needed.

File formats (both ordinary, both documented in ``docs/tutorials/tuning-from-logs.md``):

**CSV** (long format, one row per sample, experiments one after another)::

    experiment, t, x[0] .. x[n-1], u[0] .. u[m-1], ref.<key>[j] ..., gain.<name> ...

``experiment`` is an integer id (rows of one experiment contiguous); ``t`` the
time in seconds, strictly increasing within an experiment; ``x[i]`` the seen
state; ``u[i]`` the control applied from this sample to the next (the last
row's control is not used); ``ref.<key>[j]`` the flattened reference entries the
controller and the loss read (always ``ref.state[0..n-1]``; for the quadrotor
also ``ref.p_d[0..2]``, ``ref.v_d``, ``ref.a_d``, ``ref.j_d``, ``ref.s_d``, ``ref.b1d``,
``ref.b1d_dot``, ``ref.b1d_ddot``), and ``ref.<key>`` without an index for an entry of one
number a sample, read back as ``(N,)`` (the Dubins car's ``dv`` and ``domega``);
``gain.<name>`` the gains used, by flat name (``gain.k_x[0]``), constant within an experiment.

**NPZ** (``numpy.savez``): ``time (E, N)``, ``states (E, N, n)``, ``controls (E, N, m)``,
``gains (E, p)``, ``ref/<key> (E, N, ...)``, and optionally ``gain_names (p,)``
(strings, checked against the controller's). A single experiment may omit the
leading ``E`` axis.

Every problem is reported as a :class:`RecordingError` that names the column (or
array) and the row; nothing is written until every recording is valid. A value must be
finite and its square too (``|v| ≤ √max`` of float64, about 1.3e154): the loss squares
the states, references and controls. A column the format does not know is reported
with a :class:`RecordingWarning` naming it, and otherwise ignored.

Tuning (:func:`tune_from_recordings`) runs any ``torch.optim`` optimizer over the
controller's gains that needs no trial evaluation (a log has no simulator to try a
step on): ``torch.optim.SGD`` (GD, GDM) and the stock optimizers through ``.grad``,
:class:`~difftune_torch.optim.GaussNewton`, :class:`~difftune_torch.optim.LevenbergMarquardt`,
and :class:`~difftune_torch.optim.LineSearch` / :class:`~difftune_torch.optim.BFGS` with
``safeguard=False`` through the closure protocol. A non-finite step, gradient or gain
(or a gain beyond the same ``√max`` a log may hold) stops it with a
:class:`LogTuningError`; :func:`write_gains` refuses such gains too, so a bad result is never written.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import re
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .controllers.base import Controller
from .loss import TrackingLoss
from .optim import LeastSquaresOptimizer, QuadraticModel
from .results import finite_json
from .rollout import DIVERGENCE_THRESHOLD
from .sensitivity import propagate_sensitivities
from .systems.base import System

_REF_COLUMN = re.compile(r"^ref\.(?P<key>[A-Za-z_][\w]*)(\[(?P<index>\d+)\])?$")
#: The largest magnitude whose square is finite in float64: the loss squares states, references, controls.
LARGEST_VALUE = math.sqrt(np.finfo(np.float64).max)


class RecordingError(ValueError):
    """A malformed recording: the message names the file, the column and the row."""


class RecordingWarning(UserWarning):
    """Something in a recording that is ignored (a column the format does not know)."""


class LogTuningError(ValueError):
    """Tuning from a log produced a non-finite step, gradient or gain; nothing should be written."""


@dataclass
class Recording:
    """One recorded experiment: ``time (N,)``, ``states (N, n)``, ``controls (N, m)``,
    ``reference`` entries ``(N, ...)``, ``gains (p,)`` (the gains used)."""

    time: Tensor
    states: Tensor
    controls: Tensor
    reference: dict[str, Tensor]
    gains: Tensor
    name: str = "0"
    #: The CSV data row (1-based, header excluded) of sample 0, so later errors can name the file's row.
    first_row: int | None = None

    def where(self, sample: int) -> str:
        """``experiment E, sample K`` and, for a CSV, the file's ``row R (line R+1)``."""
        text = f"experiment {self.name}, sample {sample}"
        if self.first_row is not None:
            row = self.first_row + sample
            text += f" (row {row}, line {row + 1})"
        return text

    @classmethod
    def from_trajectory(cls, trajectory, gains: Tensor, trial: int = 0, name: str | None = None) -> Recording:
        """The seen states, controls and reference of one trial of a :class:`ClosedLoopTrajectory`,
        copied to the CPU (where logs are written and read)."""
        controls = trajectory.controls[trial]
        controls = torch.cat([controls, controls[-1:]], dim=0)  # the last sample's control repeats the last held one
        gains = gains[trial] if gains.ndim == 2 else gains

        def logged(t: Tensor) -> Tensor:
            return t.detach().to("cpu", copy=True)

        return cls(
            time=logged(trajectory.times),
            states=logged(trajectory.states[trial]),
            controls=logged(controls),
            reference={k: logged(v[trial]) for k, v in trajectory.reference.items()},
            gains=logged(gains),
            name=str(trial) if name is None else name,
        )


# -- writing ----------------------------------------------------------------------------------------


def write_recordings(path: str | Path, recordings: Sequence[Recording], gain_names: Sequence[str]) -> None:
    """Write ``recordings`` as CSV (``.csv``) or NPZ (``.npz``); the inverse of :func:`read_recordings`."""
    path = Path(path)
    if not recordings:
        raise ValueError("write_recordings: nothing to write")
    keys = list(recordings[0].reference)
    if path.suffix == ".npz":
        arrays = {
            "time": np.stack([r.time.numpy() for r in recordings]),
            "states": np.stack([r.states.numpy() for r in recordings]),
            "controls": np.stack([r.controls.numpy() for r in recordings]),
            "gains": np.stack([r.gains.numpy() for r in recordings]),
            "gain_names": np.array(list(gain_names)),
        }
        for key in keys:
            arrays[f"ref/{key}"] = np.stack([r.reference[key].numpy() for r in recordings])
        with open(path, "wb") as handle:
            np.savez(handle, **arrays)
        return
    if path.suffix != ".csv":
        raise ValueError(f"write_recordings: {path.name}: use a .csv or .npz file")
    first = recordings[0]
    header = ["experiment", "t"]
    header += [f"x[{i}]" for i in range(first.states.shape[1])]
    header += [f"u[{i}]" for i in range(first.controls.shape[1])]
    for key in keys:
        per_sample = first.reference[key][0]
        header += [f"ref.{key}"] if per_sample.ndim == 0 else [f"ref.{key}[{j}]" for j in range(per_sample.numel())]
    header += [f"gain.{name}" for name in gain_names]
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for e, rec in enumerate(recordings):
            ref = torch.cat([rec.reference[key].reshape(rec.time.shape[0], -1) for key in keys], dim=1)
            block = torch.cat(
                [rec.time[:, None], rec.states, rec.controls, ref, rec.gains.expand(rec.time.shape[0], -1)], dim=1
            )
            for row in block.tolist():
                writer.writerow([e] + [repr(float(v)) for v in row])


# -- reading and validation ----------------------------------------------------------------------------


def read_recordings(path: str | Path, state_dim: int, control_dim: int, gain_names: Sequence[str]) -> list[Recording]:
    """Read and validate a CSV or NPZ log against the model's dimensions and the controller's gain names."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.suffix == ".npz":
        recordings = _read_npz(path, state_dim, control_dim, list(gain_names))
    elif path.suffix == ".csv":
        recordings = _read_csv(path, state_dim, control_dim, list(gain_names))
    else:
        raise RecordingError(f"{path.name}: unknown format {path.suffix!r} (use .csv or .npz)")
    if not recordings:
        raise RecordingError(f"{path.name}: the file holds no experiments")
    return recordings


def _csv_rows(path: Path) -> list[list[str]]:
    """The rows of a text CSV file (blank lines dropped); a binary or non-UTF-8 file is refused."""
    name = path.name
    raw = path.read_bytes()
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise RecordingError(f"{name}: not a text CSV file (byte {nul} is a NUL byte)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise RecordingError(f"{name}: not a text CSV file (byte {error.start} is not UTF-8 text)") from None
    try:
        return [row for row in csv.reader(io.StringIO(text, newline="")) if row]
    except csv.Error as error:
        raise RecordingError(f"{name}: not a readable CSV file: {error}") from None


def _known_csv_column(header: str, gain_names: list[str]) -> bool:
    if header in ("experiment", "t") or re.fullmatch(r"[xu]\[\d+\]", header) or _REF_COLUMN.match(header):
        return True
    return header.startswith("gain.") and header[5:] in gain_names


def _check_magnitudes(values: np.ndarray, describe) -> None:
    """Refuse the first value whose square overflows float64; ``describe(index)`` names where it is."""
    big = np.abs(values) > LARGEST_VALUE
    if big.any():
        where = tuple(int(i) for i in np.argwhere(big)[0])
        raise RecordingError(
            f"{describe(where)}: {values[where]:g} is too large (|value| > {LARGEST_VALUE:.3g}: "
            "its square, which the loss takes, overflows float64)"
        )


def _read_csv(path: Path, n: int, m: int, gain_names: list[str]) -> list[Recording]:
    name = path.name
    rows = _csv_rows(path)
    if not rows:
        raise RecordingError(f"{name}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    if len(rows) == 1:
        raise RecordingError(f"{name}: only a header row, no data rows (expected at least 2 samples an experiment)")
    position = {h: i for i, h in enumerate(header)}
    duplicated = sorted({h for h in header if header.count(h) > 1})
    if duplicated:
        raise RecordingError(f"{name}: column '{duplicated[0]}' appears more than once in the header")
    required = ["experiment", "t"] + [f"x[{i}]" for i in range(n)] + [f"u[{i}]" for i in range(m)]
    required += [f"gain.{g}" for g in gain_names] + [f"ref.state[{i}]" for i in range(n)]
    for column in required:
        if column not in position:
            raise RecordingError(f"{name}: missing column '{column}' (header: {', '.join(header[:8])}, ...)")
    unknown = [h for h in header if not _known_csv_column(h, gain_names)]
    if unknown:
        warnings.warn(
            f"{name}: ignoring {len(unknown)} column(s) the log format does not know: {', '.join(unknown)}",
            RecordingWarning,
            stacklevel=3,
        )
    extra_x = [h for h in header if re.fullmatch(r"x\[\d+\]", h) and int(h[2:-1]) >= n]
    if extra_x:
        raise RecordingError(f"{name}: column '{extra_x[0]}': wrong shape, the model has {n} states")
    extra_u = [h for h in header if re.fullmatch(r"u\[\d+\]", h) and int(h[2:-1]) >= m]
    if extra_u:
        raise RecordingError(f"{name}: column '{extra_u[0]}': wrong shape, the model has {m} controls")
    ref_columns: dict[str, list[tuple[int, int]]] = {}
    scalar_refs: dict[str, int] = {}  # ref.<key> without an index: one number a sample, read as (N,)
    for i, h in enumerate(header):
        match = _REF_COLUMN.match(h)
        if match and match["index"] is None:
            scalar_refs[match["key"]] = i
        elif match:
            ref_columns.setdefault(match["key"], []).append((int(match["index"]), i))
    both = sorted(set(scalar_refs) & set(ref_columns))
    if both:
        raise RecordingError(
            f"{name}: column 'ref.{both[0]}' and columns 'ref.{both[0]}[j]': "
            "give a reference entry either one unindexed column or indexed ones"
        )
    for key, cols in ref_columns.items():
        indices = sorted(j for j, _ in cols)
        if indices != list(range(len(indices))):
            missing = sorted(set(range(max(indices) + 1)) - set(indices))
            raise RecordingError(f"{name}: missing column 'ref.{key}[{missing[0]}]'")
    if len(ref_columns["state"]) != n:
        raise RecordingError(f"{name}: column 'ref.state[{n}]': wrong shape, the model has {n} states")

    values = np.empty((len(rows) - 1, len(header)), dtype=np.float64)
    for r, row in enumerate(rows[1:], start=1):
        if len(row) != len(header):
            raise RecordingError(f"{name}: row {r} (line {r + 1}): {len(row)} fields, the header has {len(header)}")
        for c, text in enumerate(row):
            try:
                values[r - 1, c] = float(text)
            except ValueError:
                raise RecordingError(
                    f"{name}: column '{header[c]}', row {r} (line {r + 1}): {text!r} is not a number"
                ) from None
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise RecordingError(
            f"{name}: column '{header[c]}', row {r + 1} (line {r + 2}): {values[r, c]} (NaN or infinite)"
        )
    _check_magnitudes(values, lambda rc: f"{name}: column '{header[rc[1]]}', row {rc[0] + 1} (line {rc[0] + 2})")
    ids = values[:, position["experiment"]]
    if (ids != np.round(ids)).any():
        r = int(np.argmax(ids != np.round(ids)))
        raise RecordingError(f"{name}: column 'experiment', row {r + 1}: {ids[r]} is not an integer id")
    boundaries = [0] + [i for i in range(1, len(ids)) if ids[i] != ids[i - 1]] + [len(ids)]
    seen = set()
    recordings = []
    for start, end in itertools.pairwise(boundaries):
        exp_id = int(ids[start])
        if exp_id in seen:
            raise RecordingError(
                f"{name}: column 'experiment', row {start + 1}: experiment {exp_id} appears again "
                "(keep each experiment's rows together)"
            )
        seen.add(exp_id)
        block = values[start:end]
        if block.shape[0] < 2:
            raise RecordingError(f"{name}: experiment {exp_id} (row {start + 1}): need at least 2 samples")
        t = block[:, position["t"]]
        steps = np.diff(t)
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0)) + 1
            raise RecordingError(
                f"{name}: column 't', row {start + k + 1}: time {t[k]} does not increase (previous {t[k - 1]})"
            )
        gains = block[:, [position[f"gain.{g}"] for g in gain_names]]
        changed = np.argwhere(gains != gains[0])
        if changed.size:
            k, g = changed[0]
            raise RecordingError(
                f"{name}: column 'gain.{gain_names[g]}', row {start + k + 1}: the gains used must be constant "
                f"within experiment {exp_id} ({gains[k, g]} vs {gains[0, g]})"
            )
        reference = {
            key: torch.from_numpy(block[:, [i for _, i in sorted(cols)]].copy()) for key, cols in ref_columns.items()
        }
        reference.update({key: torch.from_numpy(block[:, i].copy()) for key, i in scalar_refs.items()})
        recordings.append(
            Recording(
                time=torch.from_numpy(t.copy()),
                states=torch.from_numpy(block[:, [position[f"x[{i}]"] for i in range(n)]].copy()),
                controls=torch.from_numpy(block[:, [position[f"u[{i}]"] for i in range(m)]].copy()),
                reference=reference,
                gains=torch.from_numpy(gains[0].copy()),
                name=str(exp_id),
                first_row=start + 1,
            )
        )
    return recordings


def _npz_where(name: str, key: str, where: tuple[int, ...]) -> str:
    text = f"{name}: array '{key}', experiment {where[0]}"
    if len(where) > 1:
        text += f", row {where[1]}"
    if len(where) > 2:
        text += f", column {where[2:]}"
    return text


def _read_npz(path: Path, n: int, m: int, gain_names: list[str]) -> list[Recording]:
    name = path.name
    with open(path, "rb") as handle:
        magic = handle.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise RecordingError(f"{name}: a single .npy array, not an NPZ archive (write the log with numpy.savez)")
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise RecordingError(
            f"{name}: not a valid NPZ file (an NPZ is a zip archive of .npy arrays, as numpy.savez writes)"
        )
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {}
            for key in archive.files:
                try:
                    data[key] = archive[key]
                except ValueError:
                    raise RecordingError(
                        f"{name}: array '{key}' holds Python objects, not numbers "
                        "(store numeric arrays, and gain_names as strings)"
                    ) from None
    except RecordingError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as error:  # a damaged archive or .npy member
        raise RecordingError(f"{name}: not a valid NPZ file ({type(error).__name__}: {error})") from None
    unknown = sorted(
        k for k in data if k not in ("time", "states", "controls", "gains", "gain_names") and not k.startswith("ref/")
    )
    if unknown:
        warnings.warn(
            f"{name}: ignoring {len(unknown)} array(s) the log format does not know: {', '.join(unknown)}",
            RecordingWarning,
            stacklevel=3,
        )
    for key in ("time", "states", "controls", "gains", "ref/state"):
        if key not in data:
            raise RecordingError(f"{name}: missing array '{key}' (found: {', '.join(sorted(data))})")
    if data["time"].ndim == 1:  # a single experiment without the leading axis
        data = {k: (v if k == "gain_names" else v[None]) for k, v in data.items()}
    if data["time"].ndim != 2:
        raise RecordingError(f"{name}: array 'time': wrong shape {data['time'].shape}, expected (E, N) or (N,)")
    E, N = data["time"].shape
    expected = {"states": (E, N, n), "controls": (E, N, m), "gains": (E, len(gain_names))}
    for key, shape in expected.items():
        if data[key].shape != shape:
            raise RecordingError(f"{name}: array '{key}': wrong shape {data[key].shape}, expected {shape}")
    ref_keys = [k for k in data if k.startswith("ref/")]
    for key in ref_keys:
        if data[key].shape[:2] != (E, N):
            raise RecordingError(f"{name}: array '{key}': wrong shape {data[key].shape}, expected ({E}, {N}, ...)")
    if data["ref/state"].shape != (E, N, n):
        raise RecordingError(f"{name}: array 'ref/state': wrong shape {data['ref/state'].shape}, expected {(E, N, n)}")
    if "gain_names" in data:
        stored = [str(g) for g in data["gain_names"].tolist()]
        if stored != gain_names:
            raise RecordingError(f"{name}: array 'gain_names': {stored} do not match the controller's {gain_names}")
    for key in ["time", "states", "controls", "gains"] + ref_keys:
        try:
            array = np.asarray(data[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise RecordingError(f"{name}: array '{key}': {data[key].dtype} values are not numbers") from None
        bad = ~np.isfinite(array)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise RecordingError(f"{_npz_where(name, key, where)}: NaN or infinite")
        _check_magnitudes(array, lambda where, key=key: _npz_where(name, key, where))
        data[key] = array
    for e in range(E):
        steps = np.diff(data["time"][e])
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0)) + 1
            raise RecordingError(
                f"{name}: array 'time', experiment {e}, row {k}: time {data['time'][e, k]} does not increase"
            )
    return [
        Recording(
            time=torch.from_numpy(data["time"][e].copy()),
            states=torch.from_numpy(data["states"][e].copy()),
            controls=torch.from_numpy(data["controls"][e].copy()),
            reference={k[4:]: torch.from_numpy(data[k][e].copy()) for k in ref_keys},
            gains=torch.from_numpy(data["gains"][e].copy()),
            name=str(e),
        )
        for e in range(E)
    ]


# -- tuning -----------------------------------------------------------------------------------------------


@dataclass
class LogTuningResult:
    """The new gains and, per recorded experiment, what its step saw."""

    gain_names: list[str]
    initial_gains: Tensor
    gains: Tensor
    steps: list[dict] = field(default_factory=list)


def check_compatible(recording: Recording, controller: Controller, path_name: str = "recording") -> None:
    """Evaluate the controller on the first sample, so that a missing reference entry or a gain
    outside its bounds is reported now, naming the column."""
    lower, upper = controller.bounds()
    gains = recording.gains.to(lower)
    outside = torch.nonzero((gains < lower) | (gains > upper)).flatten()
    if outside.numel():
        g = int(outside[0])
        raise RecordingError(
            f"{path_name}: column 'gain.{controller.gain_names()[g]}', experiment {recording.name}: "
            f"{float(gains[g])} lies outside [{float(lower[g])}, {float(upper[g])}]"
        )
    ref0 = {k: v[0].to(lower.device) for k, v in recording.reference.items()}
    try:
        controller.control_with_gains(recording.states[0].to(lower), ref0, gains)
    except KeyError as error:
        key = error.args[0]
        raise RecordingError(
            f"{path_name}: missing column 'ref.{key}[0]' (the controller reads reference entry {key!r})"
        ) from None


def check_log_optimizer(optimizer: torch.optim.Optimizer, controller: Controller) -> None:
    """Refuse an optimizer that cannot tune from a log: one over other parameters than the
    controller's gains, or one that tests its steps by evaluating the loss at trial gains
    (a log holds no simulator to evaluate them with)."""
    own = {id(p) for p in controller.gain_parameters()}
    if any(id(p) not in own for group in optimizer.param_groups for p in group["params"]):
        raise ValueError(
            "tune_from_recordings: the optimizer holds a parameter that is not one of the "
            "controller's gains (build it on controller.gain_param_groups())"
        )
    if isinstance(optimizer, LeastSquaresOptimizer) and optimizer.evaluates_trials:
        raise ValueError(
            f"tune_from_recordings: {type(optimizer).__name__} tests each step by simulating the trial gains, "
            "which a log cannot do; use one without trial evaluations (SGD, GaussNewton, LevenbergMarquardt, "
            "or LineSearch/BFGS with safeguard=False)"
        )


def _locate_non_finite(
    rec: Recording,
    model: System,
    controller: Controller,
    loss: TrackingLoss,
    states: Tensor,
    reference: dict[str, Tensor],
    times: Tensor,
    path_name: str,
) -> str:
    """Where along a recording the loss or its gradient stops being finite, in the file's terms:
    the first sample whose state is beyond :data:`~difftune_torch.rollout.DIVERGENCE_THRESHOLD` (a
    blown-up run), whose control is not finite, whose loss term is not, after which the running sum
    of the loss overflows, or whose state sensitivities are not finite."""
    huge = states.abs() >= DIVERGENCE_THRESHOLD
    if huge.any():
        k, i = (int(v) for v in torch.nonzero(huge)[0])
        return (
            f"{path_name}: {rec.where(k)}: column 'x[{i}]': {float(states[k, i]):.6g} is beyond "
            f"{DIVERGENCE_THRESHOLD:g}, where a run counts as blown up"
        )
    with torch.no_grad():
        controls = controller(states, reference)
        errors = loss.state_errors(states, reference["state"].to(states))
    rows = ~torch.isfinite(controls).all(-1)
    if rows.any():
        k = int(torch.nonzero(rows)[0])
        j = int(torch.nonzero(~torch.isfinite(controls[k]))[0])
        return (
            f"{path_name}: {rec.where(k)}: the controller's control u[{j}] is not finite at this sample's "
            f"state, reference and gains (columns x[..], ref.*, gain.*)"
        )
    index, _ = loss.weighted_indices(states.shape[-1])
    terms = (errors * errors).sum(-1)[:-1]
    if loss.control_weight > 0:
        terms = terms + loss.control_weight * (controls * controls).sum(-1)[:-1]
    running = torch.cumsum(terms, 0)
    if not torch.isfinite(running).all():
        k = int(torch.nonzero(~torch.isfinite(running))[0])
        i = int(index[int(errors[k].abs().argmax())])
        what = "this sample's loss term is" if not torch.isfinite(terms[k]) else "the loss summed up to this sample is"
        return (
            f"{path_name}: {rec.where(k)}: {what} not finite in {states.dtype} "
            f"(columns 'x[{i}]', 'ref.state[{i}]': error {float(errors[k].abs().max()):.3g}; "
            f"control {float(controls[k].abs().max()):.3g})"
        )
    sens = propagate_sensitivities(model, controller, states[None], reference, times, loss, keep_sensitivities=True)
    blown = ~torch.isfinite(sens.state_sensitivities[0]).flatten(1).all(-1)
    if blown.any():
        k = int(torch.nonzero(blown)[0])
        return (
            f"{path_name}: {rec.where(k)}: the state sensitivities dx/dθ overflow here: the closed loop "
            f"linearised along the logged states grows without bound (check the states and the gains used)"
        )
    return (
        f"{path_name}: experiment {rec.name}: the loss is finite but its gradient or Gram matrix is not "
        f"(the sensitivities are too large to square in {states.dtype})"
    )


def tune_from_recordings(
    recordings: Sequence[Recording],
    model: System,
    controller: Controller,
    loss: TrackingLoss,
    optimizer: torch.optim.Optimizer,
    path_name: str = "recording",
) -> LogTuningResult:
    r"""One optimizer step per recorded experiment, in file order, from the first experiment's gains.

    Step ``e`` takes the loss ``L_e``, gradient ``g_e`` and Gram matrix ``G_e``
    along experiment ``e``'s logged states at *its* gains (the ones that produced
    the data) and hands them to ``optimizer`` at the running gains θ: a
    :class:`~difftune_torch.optim.LeastSquaresOptimizer` receives the closure
    ``lambda: QuadraticModel(L_e, g_e, G_e)`` (GN: ``Δ = −½ G⁺ g``; LM:
    ``Δ = −½ (G + μI)⁻¹ g``; LS without safeguard: ``Δ = −α* g``), any other
    ``torch.optim`` optimizer ``g_e`` as ``.grad`` (SGD: ``Δ = −lr g``; with
    momentum ``v ← μ v + g, Δ = −lr v``). The gains are then clamped onto their
    bounds, ``θ ← P(θ + Δ)``.

    ``optimizer`` must be built on ``controller.gain_param_groups()`` and must not
    evaluate trial points (see :func:`check_log_optimizer`). A non-finite loss
    along a recording is a :class:`RecordingError` naming the experiment and the
    sample (and the CSV row); a non-finite step or gain a :class:`LogTuningError`.
    Either way the controller's gains are left as they were before the call;
    on success they are left at the result.
    """
    if controller.num_trials is not None:
        raise ValueError("tune_from_recordings: use a controller with shared (unbatched) gains")
    if not recordings:
        raise ValueError("tune_from_recordings: no recordings")
    check_log_optimizer(optimizer, controller)
    for rec in recordings:
        if rec.states.shape[-1] != model.state_dim:
            raise RecordingError(
                f"{path_name}: experiment {rec.name}: {rec.states.shape[-1]} states, the model has {model.state_dim}"
            )
        check_compatible(rec, controller, path_name)
    like = next(iter(controller.gain_parameters()))  # the logs are read on the CPU: go to the gains' device
    dtype, device = like.dtype, like.device
    on_entry = controller.gains_vector()
    theta = recordings[0].gains.to(dtype=dtype, device=device).clone()
    initial = theta.clone()
    steps = []
    try:
        for rec in recordings:
            steps.append(_log_step(rec, theta, model, controller, loss, optimizer, path_name, dtype, device))
            theta = controller.gains_vector()
    except BaseException:
        controller.set_gains_vector(on_entry)
        raise
    return LogTuningResult(controller.gain_names(), initial, theta, steps)


def _unusable_gains(theta: Tensor) -> Tensor:
    """Gains no log could hold: not finite, or beyond :data:`LARGEST_VALUE` (the reading rule)."""
    return ~torch.isfinite(theta) | (theta.abs() > LARGEST_VALUE)


def _log_step(
    rec: Recording,
    theta: Tensor,
    model: System,
    controller: Controller,
    loss: TrackingLoss,
    optimizer: torch.optim.Optimizer,
    path_name: str,
    dtype: torch.dtype,
    device: torch.device,
) -> dict:
    """Experiment ``rec``'s step from the running gains ``theta``; leaves the controller at the new gains."""
    used = rec.gains.to(dtype=dtype, device=device)
    controller.set_gains_vector(used)
    states = rec.states.to(dtype=dtype, device=device)
    reference = {k: v.to(dtype=dtype, device=device) for k, v in rec.reference.items()}
    times = rec.time.to(dtype=dtype, device=device)
    sens = propagate_sensitivities(model, controller, states[None], reference, times, loss)
    if bool(sens.diverged[0]):
        raise RecordingError(_locate_non_finite(rec, model, controller, loss, states, reference, times, path_name))
    g, G = sens.grad[0], sens.gram[0]
    with torch.no_grad():
        recomputed = controller(states[:-1], {k: v[:-1] for k, v in reference.items()})
    mismatch = float((recomputed - rec.controls[:-1].to(recomputed)).abs().max())
    controller.set_gains_vector(theta)
    if isinstance(optimizer, LeastSquaresOptimizer):
        untrusted = None if sens.trust is None else sens.trust.untrusted[0]
        optimizer.step(lambda: QuadraticModel(sens.loss[0], g, G, untrusted=untrusted))
    else:
        for name, value in controller.unflatten_gains(g).items():
            param = getattr(controller, name)
            param.grad = value.to(param).clone()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    controller.project_()
    after = controller.gains_vector()
    unusable = _unusable_gains(after)
    if unusable.any():
        bad = [controller.gain_names()[i] for i in torch.nonzero(unusable).flatten().tolist()]
        raise LogTuningError(
            f"{path_name}: experiment {rec.name}: {type(optimizer).__name__}'s step gave non-finite gains "
            f"{bad} (|g| = {float(g.norm()):.3g}; check the optimizer's options, e.g. lr)"
        )
    return {
        "experiment": rec.name,
        "samples": int(rec.time.shape[0]),
        "loss": float(sens.loss[0]),
        "rmse": float(sens.rmse[0]),
        "grad_norm": float(g.norm()),
        "step_norm": float((after - theta).norm()),
        "gains_used": used.tolist(),
        "gains_before": theta.tolist(),
        "gains_after": after.tolist(),
        "max_control_mismatch": mismatch,
        "model_trusted": None if sens.trust is None else sens.trust.trusted,
        "spectral_radius_max": None if sens.trust is None else float(sens.trust.spectral_radius_max[0]),
    }


def check_output_path(path: str | Path) -> Path:
    """Check, before computing, that a gains file can be written at ``path``: not a directory,
    and its folder exists (or can be made) and is writable. Raises ``OSError`` naming the path."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory; give a file name, e.g. {path / 'gains.json'}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.parent / f".{path.name}.{os.getpid()}.probe"
        probe.open("x").close()
        probe.unlink()
    except OSError as error:
        raise OSError(f"{path}: cannot write there ({error.strerror or error})") from None
    return path


def write_gains(path: str | Path, result: LogTuningResult, controller: Controller, extra: dict | None = None) -> None:
    """Write the new gains as JSON (``gains`` by gain name, ``gains_vector`` flat, ``steps``), atomically.

    Non-finite gains are refused (``LogTuningError``) and nothing is written. The
    file is created like any other output, with mode ``0666 & ~umask`` (``0644``
    under the usual umask ``022``), through a temporary file in the same folder
    that is renamed over ``path`` and removed if anything fails.
    """
    path = Path(path)
    if _unusable_gains(result.gains).any():
        raise LogTuningError(
            f"{path}: the gains {result.gains.tolist()} are not finite (or beyond "
            f"{LARGEST_VALUE:.3g}); nothing was written"
        )
    payload = {
        "gain_names": result.gain_names,
        "gains": {
            k: (v.item() if v.ndim == 0 else v.tolist()) for k, v in controller.unflatten_gains(result.gains).items()
        },
        "gains_vector": result.gains.tolist(),
        "initial_gains_vector": result.initial_gains.tolist(),
        "steps": result.steps,
        **(extra or {}),
    }
    text = json.dumps(finite_json(payload), indent=2, allow_nan=False)
    check_output_path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    try:
        with open(tmp, "x") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
