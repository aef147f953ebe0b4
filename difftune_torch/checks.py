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

import linecache
import math
import os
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
    "ModelCheckError",
    "ModelCheckWarning",
    "ModelCheck",
    "check_model",
    "SensitivityCheck",
    "check_sensitivities",
]

_TORCH_DIR = os.path.dirname(torch.__file__)
_THIS_FILE = os.path.abspath(__file__)
_CONTROLLER_BASE = os.path.abspath(os.path.join(os.path.dirname(__file__), "controllers", "base.py"))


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
    """The innermost traceback frame outside torch and outside this module."""
    frames = traceback.extract_tb(error.__traceback__)
    for frame in reversed(frames):
        path = os.path.abspath(frame.filename)
        if path.startswith(_TORCH_DIR) or path in (_THIS_FILE, _CONTROLLER_BASE):
            continue
        return frame
    return None


def _location(error: BaseException) -> tuple[str | None, str]:
    frame = _user_frame(error)
    if frame is None:
        return None, ""
    line = (frame.line or linecache.getline(frame.filename, frame.lineno or 0)).strip()
    return f"{os.path.relpath(frame.filename)}:{frame.lineno} in {frame.name}: `{line}`", line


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
        problem = f"fails under torch.func (vmap of jacrev), which DiffTune uses for the local Jacobians"
        hint = (
            "write it with torch operations on the last dimension only (`x[..., i]`), without .item(), "
            "in-place writes or Python branches on tensor values; then debug it with "
            "`torch.func.vmap(torch.func.jacrev(fn))` on a few samples"
        )
    return ModelCheckError(function, problem + " (under torch.func.vmap(jacrev(...)))", hint, location, _first_line(error))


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
    "(`x[..., i]`, not `x[i]`), slice with `x[..., a:b]` and stack/cat with `dim=-1`"
)


def _eager(function: str, fn, what: str, hint: str = _GENERIC_HINT):
    try:
        return fn()
    except ModelCheckError:
        raise
    except Exception as error:  # noqa: BLE001 - any failure of user code is reported with its location
        location, _ = _location(error)
        raise ModelCheckError(
            function,
            f"raised {type(error).__name__} when called on {what}",
            hint,
            location,
            _first_line(error),
        ) from error


def _check_output(function: str, out, expected: tuple[int, ...], like: Tensor, what: str, name: str) -> None:
    if not isinstance(out, Tensor):
        raise ModelCheckError(
            function, f"returns {type(out).__name__}, expected a tensor of shape {expected}",
            "return a torch.Tensor, e.g. `torch.stack([...], dim=-1)`",
        )
    if tuple(out.shape) != expected:
        hint = (
            "index components along the last dimension (`x[..., i]`, not `x[i]`) and stack outputs "
            "with `dim=-1`, so that one sample `(n,)` and a batch `(B, n)` both work"
        )
        raise ModelCheckError(
            function, f"returns shape {tuple(out.shape)} for {what}, expected {expected} ({name})", hint
        )
    if out.dtype != like.dtype:
        raise ModelCheckError(
            function, f"returns {out.dtype} for {like.dtype} inputs",
            "create constants with the input's dtype and device: `torch.as_tensor(c).to(x)`, or plain Python floats",
        )


def _reference_batch(reference: ReferenceSamples, indices: Tensor) -> dict[str, Tensor]:
    return {key: value[indices] for key, value in reference.items()}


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
      ``x[..., 0]`` is meant), also with per-trial gains of leading dimension ``B``
      (needed for ``trials > 1``; a warning unless the gains are already batched);
    * neither function modifies its inputs in place;
    * both run under ``vmap(jacrev(...))`` (no ``.item()``, ``float()``,
      ``if`` on tensor values, in-place writes, boolean-mask indexing, NumPy), and
      their Jacobians agree with finite differences (catches ``.detach()``,
      ``.data`` and ``torch.no_grad`` that hide a dependence from autograd);
    * the gains influence the control somewhere (else a warning).

    Raises :class:`ModelCheckError` (a ``ValueError``) naming the function
    (``"CartPole.step"``), the source line and the fix. Returns a
    :class:`ModelCheck` with the warnings given. Leaves the gains untouched.
    """
    started = time.perf_counter()
    given: list[str] = []

    def warn(message: str) -> None:
        if strict:
            raise ModelCheckError(controller_name, message)
        given.append(message)
        warnings.warn(message, ModelCheckWarning, stacklevel=3)

    if not isinstance(system, System):
        raise ModelCheckError(type(system).__name__, "is not a difftune_torch.systems.System",
                              "subclass System and implement rhs(x, u) (and step(x, u, dt) if Euler is not right)")
    if not isinstance(controller, Controller):
        raise ModelCheckError(type(controller).__name__, "is not a difftune_torch.controllers.Controller",
                              "subclass Controller, declare gains with self.add_gain(...) and implement forward(x, ref)")
    step_name = f"{type(system).__name__}.step"
    controller_name = f"{type(controller).__name__}.forward"
    sys_name = type(system).__name__
    ctrl_name = type(controller).__name__

    # -- dimensions -----------------------------------------------------------------------
    for attr in ("state_dim", "control_dim"):
        value = getattr(system, attr, None)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ModelCheckError(sys_name, f"{attr} must be a positive int, got {value!r}",
                                  f"set the class attribute, e.g. `{attr} = 2`")
    n, m = system.state_dim, system.control_dim

    # -- gains ----------------------------------------------------------------------------
    if controller.num_gains == 0:
        stray = [name for name, _ in controller.named_parameters()]
        extra = f" (it has parameters {stray} that were not declared as gains)" if stray else ""
        raise ModelCheckError(
            ctrl_name, f"declares no gains{extra}, so there is nothing to tune",
            "declare each gain in __init__ with `self.add_gain('k_p', 1.0, lower=0.1)` and read it as `self.k_p`",
        )
    gain_ids = {id(p) for p in controller.gain_parameters()}
    stray = [name for name, p in controller.named_parameters() if id(p) not in gain_ids]
    if stray:
        warn(f"{ctrl_name}: parameters {stray} are not declared with add_gain(), so they are not tuned")
    unbounded = [s.name for s in controller.gain_specs if math.isinf(s.lower) and math.isinf(s.upper)]
    if unbounded:
        warn(
            f"{ctrl_name}: gains {unbounded} have no finite bound; DiffTune projects the gains onto their "
            f"bounds after every step to keep the loop stable. Pass lower= (or upper=) to add_gain "
            f"(e.g. the edge of the stability region), or silence this warning if any value is fine"
        )
    theta_all = controller.gains_vector()
    lower, upper = controller.bounds()
    outside = (theta_all < lower) | (theta_all > upper)
    if outside.any():
        names = controller.gain_names()
        bad = sorted({names[i] for i in torch.nonzero(outside.reshape(-1, len(names)))[:, 1].tolist()})
        raise ModelCheckError(ctrl_name, f"gains {bad} lie outside their bounds",
                              "call controller.project_() or pick initial values inside [lower, upper]")
    theta = theta_all.reshape(-1, controller.num_gains)[0]
    p = theta.numel()

    # -- reference and initial state --------------------------------------------------------
    x0 = torch.as_tensor(x0)
    if x0.shape[-1:] != (n,) or x0.ndim > 2:
        raise ModelCheckError("x0", f"has shape {tuple(x0.shape)}, expected ({n},) or (B, {n}) for {sys_name}")
    x = x0.reshape(-1, n)[0].to(theta)
    dt_tensor = torch.as_tensor(dt, dtype=x.dtype, device=x.device).reshape(-1)[0]
    if isinstance(reference, Reference):
        reference = reference(torch.arange(max(batch + 1, 2), dtype=x.dtype, device=x.device) * dt_tensor)
    if not isinstance(reference, Mapping) or "state" not in reference:
        raise ModelCheckError("reference", "must be a dict of sampled tensors with a 'state' entry",
                              "sample it: `reference = MyReference()(times)`")
    ref_state = reference["state"]
    if ref_state.ndim == 3:  # batched (B, N, ...): check trial 0
        reference = {key: value[0] for key, value in reference.items()}
        ref_state = reference["state"]
    if ref_state.ndim != 2 or ref_state.shape[-1] != n:
        raise ModelCheckError("reference", f"'state' has shape {tuple(ref_state.shape)}, expected (N, {n})",
                              "return the desired state as an (N, n) tensor under the key 'state'")
    num_samples = ref_state.shape[0]
    for key, value in reference.items():
        if not isinstance(value, Tensor) or value.shape[:1] != (num_samples,):
            raise ModelCheckError("reference", f"entry {key!r} is not a tensor with {num_samples} samples")
    reference = {key: value.to(x) if value.is_floating_point() else value for key, value in reference.items()}
    generator = torch.Generator().manual_seed(seed)
    indices = torch.linspace(0, max(num_samples - 2, 0), batch, device=x.device).round().long()
    # drawn on the CPU generator, so that the check's states are the same on every device
    noise = torch.randn(batch, n, generator=generator, dtype=x.dtype).to(x.device) * 1e-2 * (1.0 + x.abs())
    noise[0] = 0.0
    X = x + noise
    refs = _reference_batch(reference, indices)

    def control(xs, rs, th):
        return controller.control_with_gains(xs, rs, th)

    # -- one sample, eagerly ----------------------------------------------------------------
    ref0 = _reference_at(reference, int(indices[0]))
    inputs = {"x": x, **{f"ref[{k!r}]": v for k, v in ref0.items()}}
    before = _snapshot(inputs)
    u = _eager(controller_name, lambda: control(x, ref0, theta), f"one sample (x of shape ({n},))")
    _check_untouched(controller_name, before, inputs)
    _check_output(controller_name, u, (m,), x, f"one sample x of shape ({n},)", f"control_dim of {sys_name}")
    if not torch.isfinite(u).all():
        raise ModelCheckError(controller_name, f"returns non-finite controls {u.tolist()} at x0 = {x.tolist()}",
                              "check for divisions by zero and the initial gains")
    inputs = {"x": x, "u": u}
    before = _snapshot(inputs)
    x_next = _eager(step_name, lambda: system.step(x, u, dt_tensor), f"one sample (x ({n},), u ({m},))")
    _check_untouched(step_name, before, inputs)
    _check_output(step_name, x_next, (n,), x, f"one sample x of shape ({n},)", "state_dim")
    if not torch.isfinite(x_next).all():
        raise ModelCheckError(step_name, f"returns non-finite states {x_next.tolist()} from x0 = {x.tolist()}")

    # -- under torch.func, exactly as the sensitivities call them ------------------------------
    def control_aux(xs, rs, th):
        out = control(xs, rs, th)
        return out, out

    dts = dt_tensor.expand(batch)
    trial_theta = theta.expand(batch, p)
    try:
        (dh_dx, dh_dtheta), U_func = vmap(jacrev(control_aux, argnums=(0, 2), has_aux=True))(X, refs, trial_theta)
    except Exception as error:  # noqa: BLE001
        raise _explain_func_error(error, controller_name) from error
    try:
        df_dx, df_du = vmap(jacrev(system.step, argnums=(0, 1)))(X, U_func, dts)
    except Exception as error:  # noqa: BLE001
        raise _explain_func_error(error, step_name) from error
    if type(system).step_jacobians is not System.step_jacobians:  # hand-derived: must agree with torch.func
        own_name = f"{type(system).__name__}.step_jacobians"
        try:
            own_dx, own_du = vmap(system.step_jacobians)(X, U_func, dts)
        except Exception as error:  # noqa: BLE001
            raise _explain_func_error(error, own_name) from error
        own_tol = 1e-8 if x.dtype == torch.float64 else 1e-4
        for name, own, auto in (("∂x⁺/∂x", own_dx, df_dx), ("∂x⁺/∂u", own_du, df_du)):
            if own.shape != auto.shape:
                raise ModelCheckError(own_name, f"returns {name} of shape {tuple(own.shape[1:])}, step's is "
                                      f"{tuple(auto.shape[1:])}", "return (∂f/∂x (n, n), ∂f/∂u (n, m)) for one sample")
            error = _relative(own, auto)
            if not error <= own_tol:
                raise ModelCheckError(
                    own_name,
                    f"gives {name} that differs from torch.func's Jacobian of step() (relative error {error:.2g})",
                    "fix the hand-derived formula, or delete the override to let torch.func differentiate step()",
                )
    try:  # the real path, once
        LocalJacobians(system, controller)(X, refs, trial_theta, dts)
    except Exception as error:  # noqa: BLE001
        raise _explain_func_error(error, f"{ctrl_name}.forward or {step_name}") from error
    singles_u = torch.stack([control(X[b], _reference_at(refs, b), theta) for b in range(batch)])
    if not torch.allclose(U_func, singles_u, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(controller_name, "gives different controls under torch.func.vmap than when called directly",
                              "avoid Python-side state and branches on tensor values")
    for name, jac, fn in (("∂u/∂x", dh_dx, controller_name), ("∂u/∂θ", dh_dtheta, controller_name),
                          ("∂x⁺/∂x", df_dx, step_name), ("∂x⁺/∂u", df_du, step_name)):
        if not torch.isfinite(jac[0]).all():
            raise ModelCheckError(fn, f"has a non-finite Jacobian {name} at x0 = {x.tolist()}",
                                  "avoid functions that are not differentiable there (sqrt(0), norm of a zero vector, "
                                  "division by zero); add a small epsilon or rewrite the expression")

    # -- a batch, eagerly, against the single samples ---------------------------------------
    U = _eager(controller_name, lambda: control(X, refs, theta), f"a batch (x of shape ({batch}, {n}))", _BATCH_HINT)
    _check_output(controller_name, U, (batch, m), x, f"a batch x of shape ({batch}, {n})", "(B, control_dim)")
    batch_hint = (
        "index along the last dimension (`x[..., i]`, `ref['state'][..., i]`) and reduce with `dim=-1`, "
        "so that every sample of a batch is computed on its own"
    )
    if not torch.allclose(U, singles_u, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(controller_name, "gives different controls for a batch than for its samples one by one",
                              batch_hint)
    singles_x = torch.stack([system.step(X[b], U[b], dt_tensor) for b in range(batch)])
    X_next = _eager(step_name, lambda: system.step(X, U, dt_tensor), f"a batch (x of shape ({batch}, {n}))", _BATCH_HINT)
    _check_output(step_name, X_next, (batch, n), x, f"a batch x of shape ({batch}, {n})", "(B, state_dim)")
    if not torch.allclose(X_next, singles_x, rtol=1e-6, atol=1e-9):
        raise ModelCheckError(step_name, "gives different states for a batch than for its samples one by one",
                              batch_hint)

    # -- per-trial gains (trials > 1) --------------------------------------------------------
    trial_theta = theta.expand(batch, p)
    try:
        U_trials = control(X, refs, trial_theta)
        problem = None if (isinstance(U_trials, Tensor) and U_trials.shape == U.shape
                           and torch.allclose(U_trials, U, rtol=1e-6, atol=1e-9)) else "gives different controls"
    except Exception as error:  # noqa: BLE001
        problem = f"raises {_first_line(error)}"
    if problem is not None:
        message = (
            f"{controller_name} {problem} when every trial has gains of its own (gains with a leading "
            f"dimension B, used with trials > 1): combine gains and states elementwise over the leading "
            f"dimensions, e.g. `self.k_p * e` with e = x[..., 0] - ref['state'][..., 0], or "
            f"`(K * e.unsqueeze(-2)).sum(-1)` for a matrix gain K"
        )
        if controller.num_trials is not None:
            raise ModelCheckError(controller_name, problem + " with per-trial gains", message)
        warn(message)

    # -- Jacobians against finite differences at sample 0 ------------------------------------
    fd_step = torch.finfo(x.dtype).eps ** (1.0 / 3.0)
    tol = 1e-4 if x.dtype == torch.float64 else 5e-2
    ref_b0 = _reference_at(refs, 0)
    with torch.no_grad():
        pairs = (
            ("∂u/∂x", dh_dx[0], _fd_jacobian(lambda v: control(v, ref_b0, theta), X[0], fd_step), controller_name),
            ("∂u/∂θ", dh_dtheta[0], _fd_jacobian(lambda v: control(X[0], ref_b0, v), theta, fd_step), controller_name),
            ("∂x⁺/∂x", df_dx[0], _fd_jacobian(lambda v: system.step(v, U[0], dt_tensor), X[0], fd_step), step_name),
            ("∂x⁺/∂u", df_du[0], _fd_jacobian(lambda v: system.step(X[0], v, dt_tensor), U[0], fd_step), step_name),
        )
    for name, analytic, numeric, fn in pairs:
        error = _relative(analytic, numeric)
        if error > tol:
            raise ModelCheckError(
                fn,
                f"its Jacobian {name} from torch.func differs from finite differences (relative error {error:.2g}): "
                f"part of the computation is hidden from autograd",
                "remove .detach(), .data, torch.no_grad() and round trips through NumPy or Python floats "
                "from step()/rhs()/forward()",
            )
    if not dh_dtheta.abs().amax().gt(0):
        warn(
            f"{controller_name}: the control does not depend on the gains at any checked sample; read the gains as "
            f"parameters (`self.k_p`) in forward(), do not copy them into floats in __init__"
        )
    return ModelCheck(
        system=sys_name,
        controller=ctrl_name,
        state_dim=n,
        control_dim=m,
        gain_names=controller.gain_names(),
        warnings=given,
        seconds=time.perf_counter() - started,
    )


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

    def raise_if_failed(self) -> "SensitivityCheck":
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
        value = propagate_sensitivities(system, controller, trajectory.states, trajectory.reference, times, loss,
                                        chunk_size=chunk_size).loss
        return trajectory, value

    try:
        base = run(theta0)
        sens = propagate_sensitivities(system, controller, base.states, base.reference, times, loss,
                                       keep_sensitivities=True, chunk_size=chunk_size)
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
