"""Tuning from logged data: read recorded experiments, validate them, take one step per experiment, write gains.

A *recording* is one closed-loop experiment on a real (or any) system: the
sample times, the states the controller saw (measured or estimated), the
references, the controls applied, and the gains that were used. The
sensitivities run along the logged states with the *nominal model's*
Jacobians (:func:`~difftune_torch.sensitivity.propagate_sensitivities`), so no
simulator of the real system is needed.

File formats (both ordinary, both documented in ``docs/noise_and_logged_data.md``):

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
array) and the row; nothing is written until every recording is valid.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .controllers.base import Controller
from .loss import TrackingLoss
from .sensitivity import propagate_sensitivities
from .systems.base import System

_REF_COLUMN = re.compile(r"^ref\.(?P<key>[A-Za-z_][\w]*)(\[(?P<index>\d+)\])?$")


class RecordingError(ValueError):
    """A malformed recording: the message names the file, the column and the row."""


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

    @classmethod
    def from_trajectory(cls, trajectory, gains: Tensor, trial: int = 0, name: str | None = None) -> "Recording":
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


def _flat_columns(prefix: str, value: Tensor) -> list[str]:
    width = int(np.prod(value.shape[1:])) if value.ndim > 1 else 1
    return [f"{prefix}[{j}]" for j in range(width)]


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


def read_recordings(
    path: str | Path, state_dim: int, control_dim: int, gain_names: Sequence[str]
) -> list[Recording]:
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


def _read_csv(path: Path, n: int, m: int, gain_names: list[str]) -> list[Recording]:
    name = path.name
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise RecordingError(f"{name}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    position = {h: i for i, h in enumerate(header)}
    required = ["experiment", "t"] + [f"x[{i}]" for i in range(n)] + [f"u[{i}]" for i in range(m)]
    required += [f"gain.{g}" for g in gain_names] + [f"ref.state[{i}]" for i in range(n)]
    for column in required:
        if column not in position:
            raise RecordingError(f"{name}: missing column '{column}' (header: {', '.join(header[:8])}, ...)")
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
        raise RecordingError(f"{name}: column 'ref.{both[0]}' and columns 'ref.{both[0]}[j]': "
                             "give a reference entry either one unindexed column or indexed ones")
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
                raise RecordingError(f"{name}: column '{header[c]}', row {r} (line {r + 1}): {text!r} is not a number") from None
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise RecordingError(f"{name}: column '{header[c]}', row {r + 1} (line {r + 2}): {values[r, c]} (NaN or infinite)")
    ids = values[:, position["experiment"]]
    if (ids != np.round(ids)).any():
        r = int(np.argmax(ids != np.round(ids)))
        raise RecordingError(f"{name}: column 'experiment', row {r + 1}: {ids[r]} is not an integer id")
    boundaries = [0] + [i for i in range(1, len(ids)) if ids[i] != ids[i - 1]] + [len(ids)]
    seen = set()
    recordings = []
    for start, end in zip(boundaries[:-1], boundaries[1:]):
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
            )
        )
    return recordings


def _read_npz(path: Path, n: int, m: int, gain_names: list[str]) -> list[Recording]:
    name = path.name
    try:
        data = dict(np.load(path, allow_pickle=False))
    except Exception as error:
        raise RecordingError(f"{name}: not a readable NPZ file: {error}") from error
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
        array = np.asarray(data[key], dtype=np.float64)
        bad = ~np.isfinite(array)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            rest = f", column {where[2:]}" if len(where) > 2 else ""
            raise RecordingError(
                f"{name}: array '{key}', experiment {where[0]}" + (f", row {where[1]}" if len(where) > 1 else "")
                + f"{rest}: NaN or infinite"
            )
        data[key] = array
    for e in range(E):
        steps = np.diff(data["time"][e])
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0)) + 1
            raise RecordingError(f"{name}: array 'time', experiment {e}, row {k}: time {data['time'][e, k]} does not increase")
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


METHODS = ("gd", "gdm", "gn", "lm")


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


def tune_from_recordings(
    recordings: Sequence[Recording],
    model: System,
    controller: Controller,
    loss: TrackingLoss,
    method: str = "gd",
    lr: float = 1e-3,
    momentum: float = 0.0,
    damping: float = 20.0,
    path_name: str = "recording",
) -> LogTuningResult:
    """One step per recorded experiment, in file order, starting from the first experiment's gains.

    Step ``e`` takes the loss ``L_e``, gradient ``g_e`` and Gram matrix ``G_e`` along
    experiment ``e``'s logged states at *its* gains (the ones that produced the
    data) and updates ``θ ← P(θ + Δ_e)`` with ``Δ = −lr g`` (gd), momentum
    ``v ← momentum v + g, Δ = −lr v`` (gdm), ``Δ = −½ G⁺ g`` (gn) or
    ``Δ = −½ (G + μI)⁻¹ g`` (lm, μ = ``damping``); ``P`` clamps onto the gains'
    bounds. The controller's gains are left at the result.
    """
    if method not in METHODS:
        raise ValueError(f"tune_from_recordings: method must be one of {METHODS}, got {method!r}")
    if controller.num_trials is not None:
        raise ValueError("tune_from_recordings: use a controller with shared (unbatched) gains")
    for rec in recordings:
        if rec.states.shape[-1] != model.state_dim:
            raise RecordingError(f"{path_name}: experiment {rec.name}: {rec.states.shape[-1]} states, the model has {model.state_dim}")
        check_compatible(rec, controller, path_name)
    like = next(iter(controller.gain_parameters()))  # the logs are read on the CPU: go to the gains' device
    dtype, device = like.dtype, like.device
    lower, upper = controller.bounds()
    theta = recordings[0].gains.to(dtype=dtype, device=device).clone()
    initial = theta.clone()
    velocity = torch.zeros_like(theta)
    steps = []
    for rec in recordings:
        used = rec.gains.to(dtype=dtype, device=device)
        controller.set_gains_vector(used)
        states = rec.states.to(dtype=dtype, device=device)
        reference = {k: v.to(dtype=dtype, device=device) for k, v in rec.reference.items()}
        times = rec.time.to(dtype=dtype, device=device)
        sens = propagate_sensitivities(model, controller, states[None], reference, times, loss)
        if bool(sens.diverged[0]):
            raise RecordingError(f"{path_name}: experiment {rec.name}: the loss or its gradient is not finite")
        g, G = sens.grad[0], sens.gram[0]
        with torch.no_grad():
            recomputed = controller(states[:-1], {k: v[:-1] for k, v in reference.items()})
        mismatch = float((recomputed - rec.controls[:-1].to(recomputed)).abs().max())
        if method == "gd":
            delta = -lr * g
        elif method == "gdm":
            velocity = momentum * velocity + g
            delta = -lr * velocity
        elif method == "gn":
            delta = -0.5 * torch.linalg.pinv(G) @ g
        else:
            delta = -0.5 * torch.linalg.solve(G + damping * torch.eye(G.shape[0], dtype=G.dtype, device=G.device), g)
        before = theta.clone()
        theta = torch.minimum(torch.maximum(theta + delta, lower), upper)
        steps.append({
            "experiment": rec.name,
            "samples": int(rec.time.shape[0]),
            "loss": float(sens.loss[0]),
            "rmse": float(sens.rmse[0]),
            "grad_norm": float(g.norm()),
            "gains_used": used.tolist(),
            "gains_before": before.tolist(),
            "gains_after": theta.tolist(),
            "max_control_mismatch": mismatch,
        })
    controller.set_gains_vector(theta)
    return LogTuningResult(controller.gain_names(), initial, theta, steps)


def write_gains(path: str | Path, result: LogTuningResult, controller: Controller, extra: dict | None = None) -> None:
    """Write the new gains as JSON (``gains`` by gain name, ``gains_vector`` flat, ``steps``), atomically."""
    path = Path(path)
    payload = {
        "gain_names": result.gain_names,
        "gains": {k: (v.item() if v.ndim == 0 else v.tolist()) for k, v in controller.unflatten_gains(result.gains).items()},
        "gains_vector": result.gains.tolist(),
        "initial_gains_vector": result.initial_gains.tolist(),
        "steps": result.steps,
        **(extra or {}),
    }
    text = json.dumps(payload, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else v)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.replace(tmp, path)
