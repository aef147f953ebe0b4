"""A MuJoCo model as a :class:`~difftune_torch.systems.System`: its step is ``mj_step``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
import torch
from torch import Tensor

from ..systems.base import System
from ._engine import TANGENT_JOINTS, Engine, joint_name
from ._ops import MjStep, jacobians_op, register

#: The packaged models (``difftune_torch/mujoco/models``), by file name.
MODELS_DIR = Path(__file__).resolve().parent / "models"

_QUAT = ("qw", "qx", "qy", "qz")


def model_path(xml: str | Path) -> Path:
    """``xml`` as a path: a packaged model's file name (``"arm.xml"``) or a path of one's own."""
    path = Path(xml).expanduser()
    if not path.exists() and path.parent == Path(".") and (MODELS_DIR / path.name).is_file():
        return MODELS_DIR / path.name
    return path


def load_model(xml: str | Path) -> mujoco.MjModel:
    """The ``MjModel`` of an MJCF file (a packaged model's name or a path); a ``ValueError`` naming the
    path and MuJoCo's message when it does not load."""
    path = model_path(xml)
    if not path.is_file():
        packaged = sorted(p.name for p in MODELS_DIR.glob("*.xml"))
        raise ValueError(f"no MuJoCo model at {str(path)!r} (packaged: {packaged})")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as error:  # mujoco raises ValueError with the parser's message
        raise ValueError(f"MuJoCo cannot load {str(path)!r}: {str(error).strip()}") from error


def state_layout(model: mujoco.MjModel) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Names and units of the state ``(qpos, qvel, act)``.

    A hinge or slide joint ``j`` gives ``j`` and ``j_vel``; a free joint ``j.x, j.y, j.z,
    j.qw, .., j.qz`` and ``j_vel.vx, .., j_vel.wz`` (linear velocity in the world frame, angular
    in the body frame, as MuJoCo stores them); a ball joint ``j.qw .. j.qz`` and ``j_vel.wx ..``;
    an actuator's activation ``<actuator>_act``.
    """
    positions, velocities, pos_units, vel_units = [], [], [], []
    for j in range(model.njnt):
        name, kind = joint_name(model, j), TANGENT_JOINTS.get(int(model.jnt_type[j]))
        if kind == "free":
            positions += [f"{name}.{c}" for c in ("x", "y", "z", *_QUAT)]
            velocities += [f"{name}_vel.{c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]
            pos_units += ["m"] * 3 + [""] * 4
            vel_units += ["m/s"] * 3 + ["rad/s"] * 3
        elif kind == "ball":
            positions += [f"{name}.{c}" for c in _QUAT]
            velocities += [f"{name}_vel.{c}" for c in ("wx", "wy", "wz")]
            pos_units += [""] * 4
            vel_units += ["rad/s"] * 3
        else:
            positions.append(name)
            velocities.append(f"{name}_vel")
            pos_units.append("m" if kind == "slide" else "rad")
            vel_units.append("m/s" if kind == "slide" else "rad/s")
    acts = []
    for a in range(model.nu):
        if model.actuator_actadr[a] >= 0:
            label = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator{a}"
            acts += [f"{label}_act"] * int(model.actuator_actnum[a])
    return tuple(positions + velocities + acts), tuple(pos_units + vel_units + [""] * len(acts))


def quaternion_blocks(model: mujoco.MjModel) -> list[int]:
    """The qpos address of every quaternion (free and ball joints)."""
    out = []
    for j in range(model.njnt):
        kind = TANGENT_JOINTS.get(int(model.jnt_type[j]))
        if kind == "free":
            out.append(int(model.jnt_qposadr[j]) + 3)
        elif kind == "ball":
            out.append(int(model.jnt_qposadr[j]))
    return out


class MuJoCoSystem(System):
    """``x⁺ = mj_step(x, u)`` (``substeps`` times) for the state ``x = (qpos, qvel, act)``, control ``ctrl``.

    :meth:`step` runs MuJoCo and works under ``torch.func`` (``vmap``, ``jacrev``, ``jacfwd``):
    its derivatives are :meth:`step_jacobians`, MuJoCo's :func:`mujoco.mjd_transitionFD`
    (central differences of step ``fd_eps``; forward ones, at half the cost, with
    ``fd_centered=False``) at every substep, chained (``A = A_s ⋯ A_1``),
    and mapped from MuJoCo's tangent coordinates to the state's own numbers (quaternions of
    free and ball joints included). An actuator whose control lies outside its ``ctrlrange``
    is clamped by MuJoCo and gets a zero column in ``∂x⁺/∂u``. A step that MuJoCo reports as
    blown up (``mjWARN_BADQACC`` and the like, after which it resets the state) returns NaN.

    ``trial_models`` gives every trial a model of its own (masses differing, say): see
    :class:`~difftune_torch.mujoco._engine.Engine` for how rows are assigned to them;
    ``model`` stays the nominal one. ``workers`` threads step the rows (default: the CPU
    count); MuJoCo runs outside Python's GIL.

    The step *is* the plant's (:class:`~difftune_torch.mujoco.MuJoCoPlant`), so the
    sensitivities are the exact derivatives of the simulated loss (``is_plant_step``), up to
    the finite differences of ``mjd_transitionFD``: on models with dry friction or contacts,
    where the step is not smooth, they are the derivative of a smoothed step.
    """

    is_plant_step = True

    def __init__(
        self,
        model: mujoco.MjModel | str | Path,
        substeps: int = 1,
        fd_eps: float = 1e-6,
        workers: int | None = None,
        trial_models: Sequence[mujoco.MjModel] | None = None,
        fd_centered: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(model, mujoco.MjModel):
            model = load_model(model)
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"MuJoCoSystem: substeps must be an integer >= 1, got {substeps!r}")
        if not fd_eps > 0:
            raise ValueError(f"MuJoCoSystem: fd_eps must be positive, got {fd_eps!r}")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ValueError(f"MuJoCoSystem: workers must be None or an integer >= 1, got {workers!r}")
        models = [model, *(trial_models or ())]
        for other in models[1:]:
            if (other.nq, other.nv, other.na, other.nu) != (model.nq, model.nv, model.na, model.nu):
                raise ValueError("MuJoCoSystem: every trial model needs the nominal model's nq, nv, na and nu")
        self.model = model
        self.trial_models = list(trial_models) if trial_models else None
        self._settings = (substeps, fd_eps, workers, fd_centered)
        self._nominal: MuJoCoSystem | None = None
        self.engine = Engine(self.trial_models or [model], substeps, fd_eps, workers, fd_centered)
        self._handle = register(self.engine)
        self.substeps = int(substeps)
        self.state_dim = self.engine.n
        self.control_dim = model.nu
        self.state_names, self.state_units = state_layout(model)
        self.quaternions = quaternion_blocks(model)

    def nominal(self) -> MuJoCoSystem:
        """Without ``trial_models``: itself; with them, the same system on the nominal model alone (every row
        on ``model``), which :func:`~difftune_torch.checks.check_model` probes."""
        if self.trial_models is None:
            return self
        if self._nominal is None:
            substeps, fd_eps, workers, fd_centered = self._settings
            self._nominal = MuJoCoSystem(self.model, substeps, fd_eps, workers, None, fd_centered)
        return self._nominal

    @property
    def sample_interval(self) -> float:
        """``substeps × timestep``: the one sample interval the step takes."""
        return self.substeps * float(self.model.opt.timestep)

    def initial_state(self) -> Tensor:
        """``(qpos0, 0, 0)``: the model's reference configuration at rest."""
        x = np.concatenate([self.model.qpos0, np.zeros(self.model.nv + self.model.na)])
        return torch.as_tensor(x, dtype=torch.get_default_dtype())

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        raise TypeError(
            "MuJoCoSystem has no continuous right-hand side: MuJoCo steps it (step(), MuJoCoPlant), "
            "an ODE plant cannot integrate it"
        )

    def _interval(self, x: Tensor, dt: float | Tensor) -> Tensor:
        return dt if isinstance(dt, Tensor) else torch.tensor(float(dt), dtype=x.dtype, device=x.device)

    def step(self, x: Tensor, u: Tensor, dt: float | Tensor) -> Tensor:
        return MjStep.apply(x, u, self._interval(x, dt), self._handle)

    def step_jacobians(self, x: Tensor, u: Tensor, dt: Tensor) -> tuple[Tensor, Tensor]:
        return jacobians_op(x, u, self._interval(x, dt), self._handle)

    def state_difference(self, x: Tensor, x_desired: Tensor) -> Tensor:
        """``x − x_d``, except that every quaternion block ``(qw, qx, qy, qz)`` gets ``(0, sin θ · a)``:
        the rotation ``q_d⁻¹ q`` by angle θ about axis ``a`` in the body frame (``vee`` of the skew part
        of ``R_dᵀ R``; ``2 w v`` of the relative quaternion ``(w, v)``, the same for ``q`` and ``−q``).

        For :class:`~difftune_torch.loss.TrackingLoss`'s ``difference``.
        """
        diff = x - x_desired
        if not self.quaternions:
            return diff
        pieces, last = [], 0
        for qa in self.quaternions:
            q = x[..., qa : qa + 4] / x[..., qa : qa + 4].norm(dim=-1, keepdim=True)
            qd = x_desired[..., qa : qa + 4] / x_desired[..., qa : qa + 4].norm(dim=-1, keepdim=True)
            w = (qd * q).sum(-1, keepdim=True)  # the scalar part of q_d* ⊗ q
            wd, vd, v = qd[..., :1], qd[..., 1:], q[..., 1:]
            vec = wd * v - q[..., :1] * vd - torch.linalg.cross(vd, v)
            pieces += [diff[..., last:qa], torch.zeros_like(w), 2.0 * w * vec]
            last = qa + 4
        pieces.append(diff[..., last:])
        return torch.cat(pieces, dim=-1)
