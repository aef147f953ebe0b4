"""Checks for user-written systems and controllers, run before any long tuning run.

Two public checks:

* :func:`check_model` runs a system's :meth:`~difftune_torch.systems.System.step`
  and a controller's :meth:`~difftune_torch.controllers.Controller.forward` on one
  sample and on a small batch, eagerly and under ``torch.func`` (``vmap`` of
  ``jacrev``, exactly as the sensitivity propagation calls them), and raises a
  :class:`ModelCheckError` that names the function, the source line and the
  problem (``.item()``, ``float()``, ``if`` on a tensor, in-place writes, a wrong
  output shape, ``x[i]`` where ``x[..., i]`` is meant, a hidden ``.detach()``...)
  together with how to fix it. It takes well under a second on small systems,
  so the :class:`~difftune_torch.tuner.Tuner` can run it on first use.

* :func:`check_sensitivities` is a finite-difference self-check of the whole
  sensitivity pipeline on the discrete model: it compares the analytic
  directional derivatives of the loss and of the state trajectory with central
  differences of real rollouts, and returns a :class:`SensitivityCheck`.

Gains without any finite bound produce a :class:`ModelCheckWarning` (an error
with ``strict=True``): DiffTune projects the gains onto their box after every
step, and a box with no finite side gives the projection nothing to keep the
loop stable with. Some gains can legitimately take either sign (feed-forward
terms, off-diagonal LQR entries), which is why this is a warning by default.
"""

from __future__ import annotations

import inspect
import linecache
import math
import os
import re
import time
import traceback
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.func import jacrev, vmap

from .controllers.base import Controller
from .loss import TrackingLoss
from .rollout import DiscretePlant, rollout
from .sensitivity import LocalJacobians, propagate_sensitivities
from .systems.base import System
from .trajectories.base import Reference, ReferenceSamples

__all__ = [
    "ModelCheck",
    "ModelCheckError",
    "ModelCheckWarning",
    "SensitivityCheck",
    "check_model",
    "check_sensitivities",
    "check_tuner_inputs",
]

_TORCH_DIR = os.path.dirname(torch.__file__)
_THIS_FILE = os.path.abspath(__file__)
_PACKAGE_DIR = os.path.dirname(_THIS_FILE) + os.sep


class ModelCheckError(ValueError):
    """A system or controller breaks a rule of the modelling interface.

    ``function`` names the offending function (``"CartPole.step"``), ``problem``
    says what is wrong in plain words, ``hint`` how to fix it and ``location``
    (``"file.py:12 in rhs: <source line>"``) where, when it could be found.
    """

    def __init__(self, function: str, problem: str, hint: str = "", location: str | None = None, cause: str = ""):
        self.function = function
        self.problem = problem
        self.hint = hint
        self.location = location
        lines = [f"{function}: {problem}"]
        if location:
            lines.append(f"  at: {location}")
        if hint:
            lines.append(f"  fix: {hint}")
        if cause:
            lines.append(f"  (torch said: {cause})")
        super().__init__("\n".join(lines))


class ModelCheckWarning(UserWarning):
    """Something that works but is probably not meant (unbounded gains, gains with no effect)."""


@dataclass
class ModelCheck:
    """What :func:`check_model` checked: names, dimensions, the warnings it gave and its run time."""

    system: str
    controller: str
    state_dim: int
    control_dim: int
    gain_names: list[str]
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0


# -- locating and explaining errors ----------------------------------------------------------


def _user_frame(error: BaseException) -> traceback.FrameSummary | None:
    """The innermost traceback frame outside torch and outside this package; else the innermost
    frame of the package outside this module (an error in a built-in system, say)."""
    frames = traceback.extract_tb(error.__traceback__)
    fallback = None
    for frame in reversed(frames):
        path = os.path.abspath(frame.filename)
        if path.startswith(_TORCH_DIR) or path == _THIS_FILE:
            continue
        if path.startswith(_PACKAGE_DIR):
            fallback = fallback or frame
            continue
        return frame
    return fallback


def _in_package(frame: traceback.FrameSummary | None) -> bool:
    return frame is None or os.path.abspath(frame.filename).startswith(_PACKAGE_DIR)


def _describe(filename: str, lineno: int, name: str, line: str) -> str:
    return f"{os.path.relpath(filename)}:{lineno} in {name}: `{line.strip()}`"


def _location(error: BaseException, suspects: Sequence = ()) -> tuple[str | None, str]:
    """Where ``error`` arose, as ``file:line in function: `source```, and the source line.

    When no frame of the user's code is on the traceback (a wrong shape returned by the
    user's ``rhs`` fails later, in the package's ``step``), the line of ``suspects`` (the
    user's functions behind the call) that indexes an argument as ``x[0]`` is named instead.
    """
    frame = _user_frame(error)
    if _in_package(frame):
        suspect = _suspect_location(suspects)
        if suspect is not None:
            return suspect, ""
    if frame is None:
        return None, ""
    line = (frame.line or linecache.getline(frame.filename, frame.lineno or 0)).strip()
    return _describe(frame.filename, frame.lineno, frame.name, line), line


def _suspect_location(functions: Sequence) -> str | None:
    """The first source line of ``functions`` (the user's, not the package's) that indexes an argument
    or a reference entry by a leading integer (``x[0]``, ``ref['state'][1]``) where ``x[..., 0]`` is meant."""
    for function in functions:
        code = getattr(function, "__code__", None)
        if code is None or os.path.abspath(code.co_filename).startswith(_PACKAGE_DIR):
            continue
        try:
            lines, start = inspect.getsourcelines(function)
        except (OSError, TypeError):
            continue
        arguments = [a for a in code.co_varnames[: code.co_argcount] if a != "self"]
        if not arguments:
            continue
        pattern = re.compile(
            rf"(?<![\w.])(?:{'|'.join(map(re.escape, arguments))})(?:\[\s*['\"][^'\"]+['\"]\s*\])?\[\s*-?\d+\s*[\],]"
        )
        for offset, line in enumerate(lines):
            if pattern.search(line.split("#", 1)[0]):
                return _describe(code.co_filename, start + offset, function.__name__, line)
    return None


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


_INPLACE_HINT = (
    "compute new tensors instead of writing into existing ones: `x = x + d` instead of `x += d`, "
    "and build outputs with `torch.stack([a, b], dim=-1)` instead of filling a preallocated "
    "`torch.zeros(...)` with `u[0] = ...`"
)


def _explain_func_error(error: BaseException, function: str) -> ModelCheckError:
    """Turn an error raised under ``vmap(jacrev(...))`` into a plain-words :class:`ModelCheckError`."""
    message = str(error)
    location, line = _location(error)
    compact = line.replace(" ", "")
    if "calling .item()" in message or "data-dependent control flow" in message:
        if ".item(" in compact:
            problem = "calls .item(), which turns a tensor into a Python number that torch.func cannot trace"
            hint = "keep values as tensors: use `x[..., i]` instead of `x[i].item()`"
        elif "torch.tensor(" in compact or "torch.Tensor(" in compact:
            problem = "builds a tensor with torch.tensor([...]) from tensor entries, which copies their values out"
            hint = "use `torch.stack([a, b], dim=-1)` to combine tensor entries"
        elif any(token in compact for token in ("float(", "int(", "math.", "bool(")) and not compact.startswith(
            ("if", "elif", "while")
        ):
            problem = (
                "converts a tensor to a Python number (float(), int(), bool() or a math.* function), "
                "which torch.func cannot trace"
            )
            hint = "use torch functions on tensors: `torch.sin(x[..., 0])`, not `math.sin(float(x[0]))`"
        elif compact.startswith(("if", "elif", "while", "assert")) or any(
            token in f" {line} " for token in (" if ", " and ", " or ", " not ", " while ")
        ):
            problem = (
                "uses data-dependent Python control flow: `if`/`while`/`and`/`or` on a tensor value, "
                "which torch.func cannot trace (the branch differs per sample)"
            )
            hint = (
                "compute both branches and pick with `torch.where(cond, a, b)`; for limits use "
                "`torch.clamp`, `torch.maximum` or `torch.minimum`"
            )
        else:
            problem = (
                "turns a tensor value into Python (.item(), float(), .tolist()) or branches on it "
                "(`if` on a tensor), which torch.func cannot trace"
            )
            hint = "keep everything a tensor; replace branches on tensor values by `torch.where(cond, a, b)`"
    elif "inplace" in message or "in-place" in message:
        problem = "writes into a tensor in place, which torch.func cannot differentiate or batch"
        hint = _INPLACE_HINT
    elif "boolean mask" in message or "dynamic shape" in message or "nonzero" in message:
        problem = "indexes with a boolean mask (or another operation whose output shape depends on the values)"
        hint = "use `torch.where(mask, a, b)` so that the shape does not depend on the data"
    elif "numpy" in message.lower():
        problem = "converts a tensor to NumPy, which torch.func cannot trace"
        hint = "use torch functions throughout (`torch.cos`, not `np.cos`)"
    elif "data pointer" in message or "storage" in message:
        problem = "reads the raw data of a tensor (.tolist(), .numpy(), ctypes, ...), which torch.func cannot trace"
        hint = "keep everything a tensor; index with `x[..., i]`"
    else:
        problem = "fails under torch.func (vmap of jacrev), which DiffTune uses for the local Jacobians"
        hint = (
            "write it with torch operations on the last dimension only (`x[..., i]`), without .item(), "
            "in-place writes or Python branches on tensor values; then debug it with "
            "`torch.func.vmap(torch.func.jacrev(fn))` on a few samples"
        )
    return ModelCheckError(
        function, problem + " (under torch.func.vmap(jacrev(...)))", hint, location, _first_line(error)
    )


# -- helpers ---------------------------------------------------------------------------------


def _snapshot(tensors: Mapping[str, Tensor]) -> dict[str, tuple[int, Tensor]]:
    return {name: (t._version, t.detach().clone()) for name, t in tensors.items()}


def _check_untouched(function: str, before: Mapping[str, tuple[int, Tensor]], tensors: Mapping[str, Tensor]) -> None:
    for name, (version, value) in before.items():
        tensor = tensors[name]
        if tensor._version != version or not torch.equal(tensor.detach(), value):
            raise ModelCheckError(
                function,
                f"modifies its input {name} in place; the rollout and the Jacobians reuse the inputs, "
                f"so this silently corrupts them (and fails under torch.func)",
                _INPLACE_HINT,
            )


_GENERIC_HINT = (
    "see the message below; remember that states are indexed `x[..., i]`, gains read as "
    "attributes (`self.k_p`) and reference entries by key (`ref['state']`)"
)
_BATCH_HINT = (
    "it works on one sample but not on a batch: index components along the last dimension "
    "(`x[..., i]`, `ref['state'][..., i]`, not `x[i]`), slice with `x[..., a:b]`, and stack, cat and reduce "
    "with `dim=-1`, so that one sample `(n,)` and a batch `(B, n)` both work"
)


def _eager(function: str, fn, what: str, hint: str = _GENERIC_HINT, suspects: Sequence = ()):
    try:
        return fn()
    except ModelCheckError:
        raise
    except Exception as error:
        location, _ = _location(error, suspects)
        raise ModelCheckError(
            function,
            f"raised {type(error).__name__} when called on {what}",
            hint,
            location,
            _first_line(error),
        ) from error


def _check_output(
    function: str, out, expected: tuple[int, ...], like: Tensor, what: str, name: str, suspects: Sequence = ()
) -> None:
    if not isinstance(out, Tensor):
        raise ModelCheckError(
            function,
            f"returns {type(out).__name__}, expected a tensor of shape {expected}",
            "return a torch.Tensor, e.g. `torch.stack([...], dim=-1)`",
        )
    if tuple(out.shape) != expected:
        raise ModelCheckError(
            function,
            f"returns shape {tuple(out.shape)} for {what}, expected {expected} ({name})",
            _BATCH_HINT,
            _suspect_location(suspects),
        )
    if out.dtype != like.dtype:
        raise ModelCheckError(
            function,
            f"returns {out.dtype} for {like.dtype} inputs",
            "create constants with the input's dtype and device: `torch.as_tensor(c).to(x)`, or plain Python floats",
        )


def _reference_at(reference: ReferenceSamples, index: int) -> dict[str, Tensor]:
    return {key: value[index] for key, value in reference.items()}


def _fd_jacobian(fn, x: Tensor, step: float) -> Tensor:
    """Central differences of ``fn`` at ``x (k,)``: ``(out, k)``."""
    columns = []
    for i in range(x.numel()):
        h = step * max(1.0, abs(float(x[i])))
        e = torch.zeros_like(x)
        e[i] = h
        columns.append((fn(x + e) - fn(x - e)) / (2 * h))
    return torch.stack(columns, dim=-1)


def _relative(a: Tensor, b: Tensor) -> float:
    scale = max(float(a.abs().max()) if a.numel() else 0.0, float(b.abs().max()) if b.numel() else 0.0)
    if scale == 0.0:
        return 0.0
    return float((a - b).abs().max()) / scale


# -- check_model -----------------------------------------------------------------------------


@dataclass
class _Probe:
    """What the checks of :func:`check_model` share: the objects, their names and the test inputs."""

    system: System
    controller: Controller
    strict: bool
    batch: int
    given: list[str] = field(default_factory=list)
    n: int = 0
    m: int = 0
    theta: Tensor | None = None  #: the gains of trial 0, ``(p,)``
    x: Tensor | None = None  #: the state at x0, ``(n,)``
    dt: Tensor | None = None
    reference: dict[str, Tensor] = field(default_factory=dict)
    X: Tensor | None = None  #: ``batch`` states around x0, the first exactly x0
    refs: dict[str, Tensor] = field(default_factory=dict)  #: their reference samples

    @property
    def sys_name(self) -> str:
        return type(self.system).__name__

    @property
    def ctrl_name(self) -> str:
        return type(self.controller).__name__

    @property
    def step_name(self) -> str:
        return f"{self.sys_name}.step"

    @property
    def controller_name(self) -> str:
        return f"{self.ctrl_name}.forward"

    @property
    def p(self) -> int:
        return self.theta.numel()

    @property
    def trial_theta(self) -> Tensor:
        """The gains of trial 0 repeated for every sample of the batch, ``(batch, p)``."""
        return self.theta.expand(self.batch, self.p)

    def warn(self, function: str, problem: str) -> None:
        """A :class:`ModelCheckWarning` ``"function: problem"``; with ``strict`` a :class:`ModelCheckError`."""
        if self.strict:
            raise ModelCheckError(function, problem)
        message = f"{function}: {problem}"
        self.given.append(message)
        warnings.warn(message, ModelCheckWarning, stacklevel=4)

    def control(self, xs: Tensor, rs: Mapping[str, Tensor], th: Tensor) -> Tensor:
        return self.controller.control_with_gains(xs, rs, th)

    def step_suspects(self) -> list:
        """The user's functions behind ``system.step``: an own ``step``, and ``rhs``."""
        own = [type(self.system).step] if type(self.system).step is not System.step else []
        return own + [type(self.system).rhs]

    def controller_suspects(self) -> list:
        return [type(self.controller).forward]


def _check_types(system: System, controller: Controller) -> None:
    if not isinstance(system, System):
        raise ModelCheckError(
            type(system).__name__,
            "is not a difftune_torch.systems.System",
            "subclass System and implement rhs(x, u) (and step(x, u, dt) if Euler is not right)",
        )
    if not isinstance(controller, Controller):
        raise ModelCheckError(
            type(controller).__name__,
            "is not a difftune_torch.controllers.Controller",
            "subclass Controller, declare gains with self.add_gain(...) and implement forward(x, ref)",
        )


def _check_dimensions(probe: _Probe) -> None:
    for attr in ("state_dim", "control_dim"):
        value = getattr(probe.system, attr, None)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ModelCheckError(
                probe.sys_name,
                f"{attr} must be a positive int, got {value!r}",
                f"set the class attribute, e.g. `{attr} = 2`",
            )
    probe.n, probe.m = probe.system.state_dim, probe.system.control_dim


def _check_gains(probe: _Probe) -> None:
    """Gains declared, every parameter a gain, a finite bound each (else a warning), values inside."""
    controller, name = probe.controller, probe.ctrl_name
    if controller.num_gains == 0:
        stray = [key for key, _ in controller.named_parameters()]
        extra = f" (it has parameters {stray} that were not declared as gains)" if stray else ""
        raise ModelCheckError(
            name,
            f"declares no gains{extra}, so there is nothing to tune",
            "declare each gain in __init__ with `self.add_gain('k_p', 1.0, lower=0.1)` and read it as `self.k_p`",
        )
    gain_ids = {id(p) for p in controller.gain_parameters()}
    stray = [key for key, p in controller.named_parameters() if id(p) not in gain_ids]
    if stray:
        probe.warn(name, f"parameters {stray} are not declared with add_gain(), so they are not tuned")
    unbounded = [s.name for s in controller.gain_specs if math.isinf(s.lower) and math.isinf(s.upper)]
    if unbounded:
        probe.warn(
            name,
            f"gains {unbounded} have no finite bound; DiffTune projects the gains onto their "
            f"bounds after every step to keep the loop stable. Pass lower= (or upper=) to add_gain "
            f"(e.g. the edge of the stability region), or silence this warning if any value is fine",
        )
    theta_all = controller.gains_vector()
    lower, upper = controller.bounds()
    outside = (theta_all < lower) | (theta_all > upper)
    if outside.any():
        names = controller.gain_names()
        bad = sorted({names[i] for i in torch.nonzero(outside.reshape(-1, len(names)))[:, 1].tolist()})
        raise ModelCheckError(
            name,
            f"gains {bad} lie outside their bounds",
            "call controller.project_() or pick initial values inside [lower, upper]",
        )
    probe.theta = theta_all.reshape(-1, controller.num_gains)[0]


def _prepare_inputs(
    probe: _Probe, reference: ReferenceSamples | Reference, x0: Tensor, dt: float | Tensor, seed: int
) -> None:
    """The state at x0, the sample interval, the reference (sampled if need be, trial 0) and the test batch."""
    n, batch = probe.n, probe.batch
    x0 = torch.as_tensor(x0)
    if x0.shape[-1:] != (n,) or x0.ndim > 2:
        raise ModelCheckError("x0", f"has shape {tuple(x0.shape)}, expected ({n},) or (B, {n}) for {probe.sys_name}")
    x = x0.reshape(-1, n)[0].to(probe.theta)
    probe.x = x
    probe.dt = torch.as_tensor(dt, dtype=x.dtype, device=x.device).reshape(-1)[0]
    if isinstance(reference, Reference):
        reference = reference(torch.arange(max(batch + 1, 2), dtype=x.dtype, device=x.device) * probe.dt)
    if not isinstance(reference, Mapping) or "state" not in reference:
        raise ModelCheckError(
            "reference",
            "must be a dict of sampled tensors with a 'state' entry",
            "sample it: `reference = MyReference()(times)`",
        )
    if reference["state"].ndim == 3:  # batched (B, N, ...): check trial 0
        reference = {key: value[0] for key, value in reference.items()}
    ref_state = reference["state"]
    if ref_state.ndim != 2 or ref_state.shape[-1] != n:
        raise ModelCheckError(
            "reference",
            f"'state' has shape {tuple(ref_state.shape)}, expected (N, {n})",
            "return the desired state as an (N, n) tensor under the key 'state'",
        )
    num_samples = ref_state.shape[0]
    for key, value in reference.items():
        if not isinstance(value, Tensor) or value.shape[:1] != (num_samples,):
            raise ModelCheckError("reference", f"entry {key!r} is not a tensor with {num_samples} samples")
    probe.reference = {key: value.to(x) if value.is_floating_point() else value for key, value in reference.items()}
    generator = torch.Generator().manual_seed(seed)
    indices = torch.linspace(0, max(num_samples - 2, 0), batch, device=x.device).round().long()
    # drawn on the CPU generator, so that the check's states are the same on every device
    noise = torch.randn(batch, n, generator=generator, dtype=x.dtype).to(x.device) * 1e-2 * (1.0 + x.abs())
    noise[0] = 0.0
    probe.X = x + noise
    probe.refs = {key: value[indices] for key, value in probe.reference.items()}


def _check_one_sample(probe: _Probe) -> None:
    """Both functions on the sample at x0, eagerly: shapes, dtype, finite values, inputs left alone."""
    x, n, m, name = probe.x, probe.n, probe.m, probe.controller_name
    ref0 = _reference_at(probe.refs, 0)
    inputs = {"x": x, **{f"ref[{k!r}]": v for k, v in ref0.items()}}
    before = _snapshot(inputs)
    u = _eager(name, lambda: probe.control(x, ref0, probe.theta), f"one sample (x of shape ({n},))")
    _check_untouched(name, before, inputs)
    _check_output(name, u, (m,), x, f"one sample x of shape ({n},)", f"control_dim of {probe.sys_name}")
    if not torch.isfinite(u).all():
        raise ModelCheckError(
            name,
            f"returns non-finite controls {u.tolist()} at x0 = {x.tolist()}",
            "check for divisions by zero and the initial gains",
        )
    inputs = {"x": x, "u": u}
    before = _snapshot(inputs)
    x_next = _eager(probe.step_name, lambda: probe.system.step(x, u, probe.dt), f"one sample (x ({n},), u ({m},))")
    _check_untouched(probe.step_name, before, inputs)
    _check_output(probe.step_name, x_next, (n,), x, f"one sample x of shape ({n},)", "state_dim")
    if not torch.isfinite(x_next).all():
        raise ModelCheckError(probe.step_name, f"returns non-finite states {x_next.tolist()} from x0 = {x.tolist()}")


@dataclass
class _Jacobians:
    """The local Jacobians at the test batch, under ``vmap(jacrev(...))``, and the controls they came with."""

    dh_dx: Tensor
    dh_dtheta: Tensor
    df_dx: Tensor
    df_du: Tensor
    U: Tensor


def _check_under_func(probe: _Probe) -> _Jacobians:
    """Both functions under ``vmap(jacrev(...))``, as the sensitivities call them, and the real path once."""

    def control_aux(xs, rs, th):
        out = probe.control(xs, rs, th)
        return out, out

    dts = probe.dt.expand(probe.batch)
    try:
        (dh_dx, dh_dtheta), U = vmap(jacrev(control_aux, argnums=(0, 2), has_aux=True))(
            probe.X, probe.refs, probe.trial_theta
        )
    except Exception as error:
        raise _explain_func_error(error, probe.controller_name) from error
    try:
        df_dx, df_du = vmap(jacrev(probe.system.step, argnums=(0, 1)))(probe.X, U, dts)
    except Exception as error:
        raise _explain_func_error(error, probe.step_name) from error
    jac = _Jacobians(dh_dx, dh_dtheta, df_dx, df_du, U)
    if type(probe.system).step_jacobians is not System.step_jacobians:  # hand-derived: must agree with torch.func
        _check_own_step_jacobians(probe, jac, dts)
    if type(probe.controller).control_jacobians is not Controller.control_jacobians:
        _check_own_control_jacobians(probe, jac)
    try:  # the real path, once
        LocalJacobians(probe.system, probe.controller)(probe.X, probe.refs, probe.trial_theta, dts)
    except Exception as error:
        raise _explain_func_error(error, f"{probe.controller_name} or {probe.step_name}") from error
    for name, value, fn in (
        ("∂u/∂x", dh_dx, probe.controller_name),
        ("∂u/∂θ", dh_dtheta, probe.controller_name),
        ("∂x⁺/∂x", df_dx, probe.step_name),
        ("∂x⁺/∂u", df_du, probe.step_name),
    ):
        if not torch.isfinite(value[0]).all():
            raise ModelCheckError(
                fn,
                f"has a non-finite Jacobian {name} at x0 = {probe.x.tolist()}",
                "avoid functions that are not differentiable there (sqrt(0), norm of a zero vector, "
                "division by zero); add a small epsilon or rewrite the expression",
            )
    return jac


def _check_own_step_jacobians(probe: _Probe, jac: _Jacobians, dts: Tensor) -> None:
    own_name = f"{probe.sys_name}.step_jacobians"
    try:
        own_dx, own_du = vmap(probe.system.step_jacobians)(probe.X, jac.U, dts)
    except Exception as error:
        raise _explain_func_error(error, own_name) from error
    tol = 1e-8 if probe.x.dtype == torch.float64 else 1e-4
    for name, own, auto in (("∂x⁺/∂x", own_dx, jac.df_dx), ("∂x⁺/∂u", own_du, jac.df_du)):
        if own.shape != auto.shape:
            raise ModelCheckError(
                own_name,
                f"returns {name} of shape {tuple(own.shape[1:])}, step's is {tuple(auto.shape[1:])}",
                "return (∂f/∂x (n, n), ∂f/∂u (n, m)) for one sample",
            )
        error = _relative(own, auto)
        if not error <= tol:
            raise ModelCheckError(
                own_name,
                f"gives {name} that differs from torch.func's Jacobian of step() (relative error {error:.2g})",
                "fix the hand-derived formula, or delete the override to let torch.func differentiate step()",
            )


def _check_own_control_jacobians(probe: _Probe, jac: _Jacobians) -> None:
    own_name = f"{probe.ctrl_name}.control_jacobians"
    try:
        own = vmap(probe.controller.control_jacobians)(probe.X, probe.refs, probe.trial_theta)
    except Exception as error:
        raise _explain_func_error(error, own_name) from error
    if not (isinstance(own, tuple) and len(own) == 3):
        raise ModelCheckError(own_name, "must return (u (m,), ∂u/∂x (m, n), ∂u/∂θ (m, p)) for one sample")
    tol = 1e-8 if probe.x.dtype == torch.float64 else 1e-4
    for name, mine, auto in zip(("u", "∂u/∂x", "∂u/∂θ"), own, (jac.U, jac.dh_dx, jac.dh_dtheta)):
        if mine.shape != auto.shape:
            raise ModelCheckError(
                own_name,
                f"returns {name} of shape {tuple(mine.shape[1:])}, forward's is {tuple(auto.shape[1:])}",
                "return (u (m,), ∂u/∂x (m, n), ∂u/∂θ (m, p)) for one sample",
            )
        error = _relative(mine, auto)
        if not error <= tol:
            raise ModelCheckError(
                own_name,
                f"gives {name} that differs from torch.func's (of forward()) (relative error {error:.2g})",
                "fix the hand-derived formula, or delete the override to let torch.func differentiate forward()",
            )


def _check_batch(probe: _Probe, jac: _Jacobians) -> Tensor:
    """Both functions on the batch, eagerly, against the samples one by one; returns the batch's controls."""
    X, refs, theta, batch, n = probe.X, probe.refs, probe.theta, probe.batch, probe.n
    name, step_name = probe.controller_name, probe.step_name
    singles_u = torch.stack([probe.control(X[b], _reference_at(refs, b), theta) for b in range(batch)])
    if not torch.allclose(jac.U, singles_u, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(
            name,
            "gives different controls under torch.func.vmap than when called directly",
            "avoid Python-side state and branches on tensor values",
        )
    what = f"a batch (x of shape ({batch}, {n}))"
    U = _eager(name, lambda: probe.control(X, refs, theta), what, _BATCH_HINT, probe.controller_suspects())
    _check_output(
        name,
        U,
        (batch, probe.m),
        X,
        f"a batch x of shape ({batch}, {n})",
        "(B, control_dim)",
        probe.controller_suspects(),
    )
    if not torch.allclose(U, singles_u, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(
            name,
            "gives different controls for a batch than for its samples one by one",
            _BATCH_HINT,
            _suspect_location(probe.controller_suspects()),
        )
    singles_x = torch.stack([probe.system.step(X[b], U[b], probe.dt) for b in range(batch)])
    X_next = _eager(step_name, lambda: probe.system.step(X, U, probe.dt), what, _BATCH_HINT, probe.step_suspects())
    _check_output(
        step_name, X_next, (batch, n), X, f"a batch x of shape ({batch}, {n})", "(B, state_dim)", probe.step_suspects()
    )
    if not torch.allclose(X_next, singles_x, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(
            step_name,
            "gives different states for a batch than for its samples one by one",
            _BATCH_HINT,
            _suspect_location(probe.step_suspects()),
        )
    return U


def _check_per_trial_gains(probe: _Probe, U: Tensor) -> None:
    """The controller with gains of leading dimension B (``trials > 1``) gives the shared gains' controls."""
    name = probe.controller_name
    try:
        U_trials = probe.control(probe.X, probe.refs, probe.trial_theta)
        same = isinstance(U_trials, Tensor) and U_trials.shape == U.shape
        problem = None if same and torch.allclose(U_trials, U, rtol=1e-6, atol=1e-9) else "gives different controls"
    except Exception as error:  # noqa: BLE001
        problem = f"raises {_first_line(error)}"
    if problem is None:
        return
    message = (
        f"{problem} when every trial has gains of its own (gains with a leading "
        f"dimension B, used with trials > 1): combine gains and states elementwise over the leading "
        f"dimensions, e.g. `self.k_p * e` with e = x[..., 0] - ref['state'][..., 0], or "
        f"`(K * e.unsqueeze(-2)).sum(-1)` for a matrix gain K"
    )
    if probe.controller.num_trials is not None:
        raise ModelCheckError(name, problem + " with per-trial gains", message)
    probe.warn(name, message)


def _check_against_finite_differences(probe: _Probe, jac: _Jacobians, U: Tensor) -> None:
    """The torch.func Jacobians at sample 0 against central differences (catches hidden dependencies)."""
    X, theta, dt, system = probe.X, probe.theta, probe.dt, probe.system
    fd_step = torch.finfo(X.dtype).eps ** (1.0 / 3.0)
    tol = 1e-4 if X.dtype == torch.float64 else 5e-2
    ref_b0 = _reference_at(probe.refs, 0)
    name, step_name = probe.controller_name, probe.step_name
    with torch.no_grad():
        pairs = (
            ("∂u/∂x", jac.dh_dx[0], _fd_jacobian(lambda v: probe.control(v, ref_b0, theta), X[0], fd_step), name),
            ("∂u/∂θ", jac.dh_dtheta[0], _fd_jacobian(lambda v: probe.control(X[0], ref_b0, v), theta, fd_step), name),
            ("∂x⁺/∂x", jac.df_dx[0], _fd_jacobian(lambda v: system.step(v, U[0], dt), X[0], fd_step), step_name),
            ("∂x⁺/∂u", jac.df_du[0], _fd_jacobian(lambda v: system.step(X[0], v, dt), U[0], fd_step), step_name),
        )
    for what, analytic, numeric, fn in pairs:
        error = _relative(analytic, numeric)
        if error > tol:
            raise ModelCheckError(
                fn,
                f"its Jacobian {what} from torch.func differs from finite differences (relative error {error:.2g}): "
                f"part of the computation is hidden from autograd",
                "remove .detach(), .data, torch.no_grad() and round trips through NumPy or Python floats "
                "from step()/rhs()/forward()",
            )


def _check_gain_effects(probe: _Probe, jac: _Jacobians) -> None:
    """Every gain changes the control at some checked sample (else a warning naming the gains)."""
    effect = jac.dh_dtheta.abs().amax(dim=(0, 1))  # (p,): the largest |∂u/∂θ_j| over samples and controls
    idle = [probe.controller.gain_names()[j] for j in torch.nonzero(effect == 0).flatten().tolist()]
    if not idle:
        return
    which = "the control does not depend on any gain" if len(idle) == probe.p else f"gains {idle} have no effect"
    probe.warn(
        probe.controller_name,
        f"{which} at any checked sample (∂u/∂θ = 0), so tuning cannot move them; "
        f"read each gain as a parameter (`self.k_p`) in forward(), do not copy it into a float in __init__, "
        f"or remove it",
    )


def check_model(
    system: System,
    controller: Controller,
    reference: ReferenceSamples | Reference,
    x0: Tensor,
    dt: float | Tensor,
    *,
    strict: bool = False,
    batch: int = 3,
    seed: int = 0,
) -> ModelCheck:
    """Check that ``system`` and ``controller`` follow the modelling rules and work under ``torch.func``.

    ``reference`` is a dict of sampled reference tensors (``(N, ...)`` or
    ``(B, N, ...)``, as the :class:`~difftune_torch.tuner.Tuner` takes it) or a
    :class:`~difftune_torch.trajectories.Reference`, sampled at ``k·dt``.
    ``x0`` is ``(n,)`` or ``(B, n)``; ``dt`` the sample interval.

    What is checked, on one sample at ``x0`` and on ``batch`` perturbed samples:

    * the controller declares gains (with :meth:`Controller.add_gain`), their
      values lie in their bounds and every gain has at least one finite bound
      (else a :class:`ModelCheckWarning`; an error with ``strict=True``);
    * ``forward`` returns ``(m,)`` for one sample and ``(B, m)`` for a batch,
      ``step`` returns ``(n,)`` and ``(B, n)``, with the input's dtype, finite at ``x0``;
    * the batched call equals the per-sample calls (catches ``x[0]`` where
      ``x[..., 0]`` is meant, and points at the line), also with per-trial gains of
      leading dimension ``B`` (needed for ``trials > 1``; a warning unless the gains
      are already batched);
    * neither function modifies its inputs in place;
    * both run under ``vmap(jacrev(...))`` (no ``.item()``, ``float()``,
      ``if`` on tensor values, in-place writes, boolean-mask indexing, NumPy), and
      their Jacobians agree with finite differences (catches ``.detach()``,
      ``.data`` and ``torch.no_grad`` that hide a dependence from autograd);
    * a hand-derived :meth:`System.step_jacobians` or :meth:`Controller.control_jacobians`
      agrees with ``torch.func``'s Jacobians (relative 1e-8 in float64, 1e-4 in float32);
    * every gain influences the control at some checked sample (else a
      :class:`ModelCheckWarning` naming the gains; an error with ``strict=True``).

    Raises :class:`ModelCheckError` (a ``ValueError``) naming the function
    (``"CartPole.step"``), the source line and the fix. Returns a
    :class:`ModelCheck` with the warnings given. Leaves the gains untouched.
    """
    started = time.perf_counter()
    _check_types(system, controller)
    system = system.nominal()
    probe = _Probe(system, controller, strict, batch)
    _check_dimensions(probe)
    _check_gains(probe)
    _prepare_inputs(probe, reference, x0, dt, seed)
    _check_one_sample(probe)
    jac = _check_under_func(probe)
    U = _check_batch(probe, jac)
    _check_per_trial_gains(probe, U)
    _check_against_finite_differences(probe, jac, U)
    _check_gain_effects(probe, jac)
    return ModelCheck(
        system=probe.sys_name,
        controller=probe.ctrl_name,
        state_dim=probe.n,
        control_dim=probe.m,
        gain_names=controller.gain_names(),
        warnings=probe.given,
        seconds=time.perf_counter() - started,
    )


# -- the Tuner's inputs ------------------------------------------------------------------------


def _floating_dtypes(module: torch.nn.Module) -> set[torch.dtype]:
    return {t.dtype for t in (*module.parameters(), *module.buffers()) if t.is_floating_point()}


def check_tuner_inputs(
    model: System,
    controller: Controller,
    reference: ReferenceSamples | Reference,
    times: Tensor | Sequence[float],
    x0: Tensor | Sequence[float],
) -> tuple[ReferenceSamples, Tensor, Tensor]:
    """The :class:`~difftune_torch.tuner.Tuner`'s ``reference``, ``times`` and ``x0`` in the form it computes with.

    All of a run's tensors share one dtype and device, the controller's gains':

    * ``times`` may be a tensor ``(N,)`` or a sequence of numbers (a list, a NumPy
      array), which is converted to the gains' dtype and device; it must hold at
      least two finite, strictly increasing sample times;
    * ``reference`` may be the sampled dict (``{"state": (N, n), ...}`` or
      ``(B, N, ...)``) or a :class:`~difftune_torch.trajectories.Reference`, which is
      sampled at ``times``;
    * ``x0`` (``(n,)`` or ``(B, n)``) may be a sequence too, converted likewise.

    A tensor ``times``, ``x0`` or reference entry of another floating dtype than the
    gains (a float32 ``x0`` with float64 gains), or a model whose parameters have another
    dtype, is a ``ValueError`` naming the argument and both dtypes: mixing them would
    silently compute in the wider one, or fail deep inside a Jacobian.
    """
    like = controller.gains_vector()
    dtype, device = like.dtype, like.device
    hint = f"build every tensor of a run with dtype={dtype} (e.g. `.to({dtype})`)"
    for other in sorted(_floating_dtypes(model) - {dtype}, key=str):
        raise ValueError(
            f"Tuner: {type(model).__name__} has {other} parameters or buffers, the controller's gains "
            f"are {dtype}; {hint}, or `model.to({dtype})`"
        )

    def as_tensor(name: str, value) -> Tensor:
        if isinstance(value, Tensor):
            if value.is_floating_point() and value.dtype != dtype:
                raise ValueError(f"Tuner: {name} is {value.dtype}, the controller's gains are {dtype}; {hint}")
            return value
        try:
            return torch.as_tensor(value, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(
                f"Tuner: {name} must be a tensor or a sequence of numbers, got {type(value).__name__} ({error})"
            ) from None

    times = as_tensor("times", times)
    if times.ndim != 1 or times.shape[0] < 2:
        raise ValueError(
            f"Tuner: times must be one-dimensional with at least 2 samples, got shape {tuple(times.shape)}"
        )
    if not torch.isfinite(times).all() or not (times[1:] > times[:-1]).all():
        raise ValueError(
            "Tuner: times must be finite and strictly increasing "
            "(e.g. difftune_torch.trajectories.sample_times(duration, dt))"
        )
    x0 = as_tensor("x0", x0)
    if isinstance(reference, Reference):
        reference = reference(times)
    if not isinstance(reference, Mapping) or "state" not in reference:
        raise ValueError(
            f"Tuner: reference must be a Reference or its samples, a dict with a 'state' entry, got "
            f"{type(reference).__name__}; sample it at the times: `reference = MyReference()(times)`"
        )
    for key, value in reference.items():
        as_tensor(f"reference[{key!r}]", value)
    return reference, times, x0


# -- check_sensitivities ---------------------------------------------------------------------


@dataclass
class SensitivityCheck:
    """Analytic against finite-difference directional derivatives along ``k`` directions.

    ``directions`` ``(k, p)`` (unit vectors in gain space); ``analytic`` and
    ``finite_difference`` ``(k, B)``: the derivative of each trial's loss along
    each direction, ``gᵀd`` from the sensitivities and
    ``(L(θ+hd) − L(θ−hd)) / 2h`` from two rollouts of the discrete model;
    ``relative_error`` ``(k, B)``. ``trajectory_error`` ``(k,)`` compares the
    state sensitivities ``S_k d`` with the differences of the state trajectories,
    the stronger test: ``max_k ‖S d − Δx/2h‖ / max ‖Δx/2h‖``. ``passed`` says
    whether every error is below ``rtol``.
    """

    directions: Tensor
    analytic: Tensor
    finite_difference: Tensor
    relative_error: Tensor
    trajectory_error: Tensor
    step: float
    rtol: float
    passed: bool

    @property
    def max_error(self) -> float:
        return max(float(self.relative_error.max()), float(self.trajectory_error.max()))

    def __str__(self) -> str:
        verdict = "passed" if self.passed else "FAILED"
        return (
            f"sensitivity check {verdict}: max relative error {self.max_error:.2e} (rtol {self.rtol:g}) over "
            f"{self.directions.shape[0]} directions, step {self.step:.1e}\n"
            f"  loss derivative, analytic:          {self.analytic.flatten().tolist()}\n"
            f"  loss derivative, finite difference: {self.finite_difference.flatten().tolist()}"
        )

    def raise_if_failed(self) -> SensitivityCheck:
        if not self.passed:
            raise AssertionError(str(self))
        return self


def check_sensitivities(
    system: System,
    controller: Controller,
    reference: ReferenceSamples,
    times: Tensor,
    x0: Tensor,
    loss: TrackingLoss,
    *,
    step: float | None = None,
    directions: int | Tensor = 3,
    rtol: float | None = None,
    seed: int = 0,
    chunk_size: int | None = None,
) -> SensitivityCheck:
    """Finite-difference self-check of the sensitivities of ``loss`` on the discrete model.

    Rolls the loop out with :class:`~difftune_torch.rollout.DiscretePlant`
    (``system.step``) at the controller's current gains, propagates the
    sensitivities, and compares them along ``directions`` (a count of random
    unit directions, or a ``(k, p)`` tensor) with central differences of two
    more rollouts per direction at ``θ ± h d``, ``h = step · max(1, ‖θ‖)``
    (default ``step = eps^(1/3)``: 6e-6 in float64). On the discrete model the
    sensitivities are exact, so in float64 the errors are round-off and
    truncation, about 1e-8; the default ``rtol`` is 1e-5 (float64) or 1e-2
    (float32). A failure means a Jacobian is wrong: run :func:`check_model`.

    Costs ``2k + 1`` rollouts; the gains are restored afterwards. Works with
    shared and per-trial gains (each trial's loss against its own derivative).
    """
    theta0 = controller.gains_vector()
    dtype = theta0.dtype
    p = controller.num_gains
    if isinstance(directions, int):
        if directions < 1:
            raise ValueError(f"directions must be >= 1, got {directions}")
        generator = torch.Generator().manual_seed(seed)
        dirs = torch.randn(directions, p, generator=generator, dtype=dtype).to(theta0.device)
    else:
        dirs = torch.as_tensor(directions, dtype=dtype, device=theta0.device).reshape(-1, p)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    if step is None:
        step = torch.finfo(dtype).eps ** (1.0 / 3.0)
    if rtol is None:
        rtol = 1e-5 if dtype == torch.float64 else 1e-2
    h = float(step) * max(1.0, float(theta0.norm(dim=-1).max()))
    plant = DiscretePlant(system)

    def run(theta):
        controller.set_gains_vector(theta)
        return rollout(plant, controller, reference, x0, times)

    def loss_at(theta):  # the controls are recomputed from the gains set now: evaluate right away
        trajectory = run(theta)
        value = propagate_sensitivities(
            system, controller, trajectory.states, trajectory.reference, times, loss, chunk_size=chunk_size
        ).loss
        return trajectory, value

    try:
        base = run(theta0)
        sens = propagate_sensitivities(
            system, controller, base.states, base.reference, times, loss, keep_sensitivities=True, chunk_size=chunk_size
        )
        if sens.diverged.any():
            raise ValueError("check_sensitivities: the closed loop diverges at the current gains")
        analytic, numeric, rel, traj = [], [], [], []
        for d in dirs:
            plus, loss_plus = loss_at(theta0 + h * d)
            minus, loss_minus = loss_at(theta0 - h * d)
            fd = (loss_plus - loss_minus) / (2 * h)
            an = sens.grad @ d
            scale = torch.maximum(an.abs(), fd.abs()).clamp_min(1e-12 * float(sens.grad.norm(dim=-1).max()) + 1e-300)
            analytic.append(an)
            numeric.append(fd)
            rel.append((an - fd).abs() / scale)
            fd_states = (plus.states - minus.states) / (2 * h)
            an_states = sens.state_sensitivities @ d
            denom = float(fd_states.abs().max())
            traj.append(float((an_states - fd_states).abs().max()) / denom if denom > 0 else 0.0)
    finally:
        controller.set_gains_vector(theta0)
    relative_error = torch.stack(rel)
    trajectory_error = torch.tensor(traj, dtype=dtype)
    passed = bool((relative_error <= rtol).all() and (trajectory_error <= rtol).all())
    return SensitivityCheck(
        directions=dirs,
        analytic=torch.stack(analytic),
        finite_difference=torch.stack(numeric),
        relative_error=relative_error,
        trajectory_error=trajectory_error,
        step=h,
        rtol=float(rtol),
        passed=passed,
    )
