"""Controllers sized and ordered from a MuJoCo model: a joint-space PD and the geometric quadrotor controller."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from torch import Tensor

from ..controllers.base import Controller
from ..controllers.geometric import GeometricController
from ..systems.quadrotor import join_state
from ._engine import TANGENT_JOINTS, joint_name
from .system import MuJoCoSystem

_JOINT_TRANSMISSIONS = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))


def actuator_name(model: mujoco.MjModel, a: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator{a}"


@dataclass(frozen=True)
class JointActuator:
    """Actuator ``actuator`` drives joint ``joint`` (a hinge or slide) with torque ``scale · ctrl`` (plus the
    servo's own force when ``servo``: a position actuator whose ``ctrl`` is a setpoint ``gear · q``)."""

    actuator: int
    joint: int
    gear: float
    scale: float
    servo: bool


def joint_actuators(model: mujoco.MjModel) -> list[JointActuator]:
    """The actuator → joint map of a model whose actuators all drive hinge or slide joints, one each.

    A ``ValueError`` names the actuator whose transmission, joint type or force law the joint PD
    cannot drive (a tendon or site transmission, a ball or free joint, a gain that is not fixed, a
    bias other than a position servo's), and a joint with two actuators.
    """
    out, seen = [], {}
    for a in range(model.nu):
        name = actuator_name(model, a)
        if int(model.actuator_trntype[a]) not in _JOINT_TRANSMISSIONS:
            raise ValueError(
                f"actuator {name!r} has a {mujoco.mjtTrn(int(model.actuator_trntype[a])).name} transmission: "
                "the joint PD drives joint transmissions only"
            )
        j = int(model.actuator_trnid[a, 0])
        kind = TANGENT_JOINTS.get(int(model.jnt_type[j]), str(int(model.jnt_type[j])))
        if kind not in ("hinge", "slide"):
            raise ValueError(
                f"actuator {name!r} drives joint {joint_name(model, j)!r} of type {kind}: "
                "the joint PD drives hinge and slide joints only"
            )
        if j in seen:
            raise ValueError(
                f"actuators {seen[j]!r} and {name!r} both drive joint {joint_name(model, j)!r}: "
                "the joint PD needs one actuator per joint"
            )
        seen[j] = name
        gear, gain = float(model.actuator_gear[a, 0]), float(model.actuator_gainprm[a, 0])
        bias = model.actuator_biasprm[a, :3]
        if int(model.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED) or gear == 0 or gain == 0:
            raise ValueError(f"actuator {name!r}: the joint PD needs a fixed, nonzero gain and gear")
        biastype = int(model.actuator_biastype[a])
        servo = biastype == int(mujoco.mjtBias.mjBIAS_AFFINE) and bias[0] == 0 and bias[1] == -gain
        if biastype != int(mujoco.mjtBias.mjBIAS_NONE) and not servo:
            raise ValueError(
                f"actuator {name!r} has a bias that is neither none (a motor) nor a position servo's "
                "(biasprm = 0, -kp, -kv): the joint PD cannot invert its force"
            )
        out.append(JointActuator(a, j, gear, 1.0 / (gear * gain), servo))
    if not out:
        raise ValueError("the model has no actuators for the joint PD to drive")
    return out


def joint_inertias(model: mujoco.MjModel, qpos: Sequence[float] | np.ndarray, joints: Sequence[int]) -> np.ndarray:
    """``M_J``: the joint-space inertia ``M`` at ``qpos`` (``mj_fullM``, armature included) on the rows and
    columns of ``joints`` (hinge or slide joints, one degree of freedom each)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    inertia = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, inertia)
    dofs = [int(model.jnt_dofadr[j]) for j in joints]
    return inertia[np.ix_(dofs, dofs)]


def initial_joint_gains(count: int, bandwidth: float, damping: float) -> tuple[list[float], list[float]]:
    """The one rule for the joint PD's initial gains, the same for every model and joint::

        k_p = ω²,   k_d = 2 ζ ω        (ω = ``bandwidth`` in rad/s, ζ = ``damping``)

    per unit of inertia (:class:`JointPD`, ``τ = M_J a``), which places the poles of the arm linearised
    at its initial configuration, without gravity and in continuous time, at ``−ζω ± ω√(ζ²−1)`` for
    every joint.
    """
    return [bandwidth**2] * count, [2.0 * damping * bandwidth] * count


class JointPD(Controller):
    """A PD law per actuated joint, in accelerations, mapped onto the model's actuators::

        a_j = k_p,j (q_d,j − q_j) + k_d,j (q̇_d,j − q̇_j),   τ = M_J a,
        ctrl_a = τ_j / (gear_a · gain_a)  [+ gear_a q_d,j]

    for actuator ``a`` driving joint ``j``, with ``M_J`` the joint-space inertia of the actuated joints
    at the model's ``qpos0`` (:func:`joint_inertias`, a constant matrix). The gains ``k_p`` (1/s²) and
    ``k_d`` (1/s) act per unit of inertia and, at ``qpos0``, on decoupled joints: every joint of every
    model starts from the same :func:`initial_joint_gains` (unless given), and the tuning sees gains of
    one scale whose effects on the joints do not mix through the arm's inertia. Each has one entry per
    actuated joint, in the model's joint order, whatever the actuators' order (:attr:`joint_names`). Motors
    (no bias) take the torque; a position servo (``<position>``) takes a setpoint, to which
    ``add_to_setpoints=True`` adds the PD's correction (its own stiffness acts besides);
    ``False`` refuses such models. Reads ``q_d`` and ``qd_d`` ``(..., J)`` from the reference
    (:class:`~difftune_torch.mujoco.JointSines`).
    """

    def __init__(
        self,
        system: MuJoCoSystem,
        k_p: float | Sequence[float] | None = None,
        k_d: float | Sequence[float] | None = None,
        bandwidth: float = 4.0 * math.pi,
        damping: float = 1.0,
        lower: float = 0.0,
        upper: float = math.inf,
        add_to_setpoints: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(system, MuJoCoSystem):
            raise TypeError(f"JointPD needs a MuJoCoSystem, got {type(system).__name__}")
        if not bandwidth > 0 or not damping > 0:
            raise ValueError(f"JointPD: bandwidth and damping must be positive, got {bandwidth}, {damping}")
        model = system.model
        actuators = joint_actuators(model)
        if any(a.servo for a in actuators) and not add_to_setpoints:
            servos = [actuator_name(model, a.actuator) for a in actuators if a.servo]
            raise ValueError(f"JointPD: actuators {servos} are position servos; add_to_setpoints=True drives them")
        joints = sorted(a.joint for a in actuators)
        self.joint_names = [joint_name(model, j) for j in joints]
        default_p, default_d = initial_joint_gains(len(joints), bandwidth, damping)
        self.register_buffer(
            "inertia", torch.as_tensor(joint_inertias(model, model.qpos0, joints)).to(torch.get_default_dtype())
        )
        self.add_gain("k_p", default_p if k_p is None else k_p, lower, upper, shape=(len(joints),))
        self.add_gain("k_d", default_d if k_d is None else k_d, lower, upper, shape=(len(joints),))
        column = {j: i for i, j in enumerate(joints)}
        by_actuator = sorted(actuators, key=lambda a: a.actuator)
        self.register_buffer("joint_of_actuator", torch.tensor([column[a.joint] for a in by_actuator]))
        self.register_buffer("qpos_index", torch.tensor([int(model.jnt_qposadr[j]) for j in joints]))
        self.register_buffer("qvel_index", torch.tensor([model.nq + int(model.jnt_dofadr[j]) for j in joints]))
        scale = [a.scale for a in by_actuator]
        setpoint = [a.gear if a.servo else 0.0 for a in by_actuator]
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.get_default_dtype()))
        self.register_buffer("setpoint", torch.tensor(setpoint, dtype=torch.get_default_dtype()))

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        q, qd = x[..., self.qpos_index], x[..., self.qvel_index]
        acceleration = self.k_p * (ref["q_d"] - q) + self.k_d * (ref["qd_d"] - qd)
        torque = (self.inertia.to(x) * acceleration.unsqueeze(-2)).sum(-1)
        per_actuator = torque[..., self.joint_of_actuator] * self.scale.to(x)
        return per_actuator + ref["q_d"][..., self.joint_of_actuator] * self.setpoint.to(x)


# -- the quadrotor -------------------------------------------------------------------------------

#: MuJoCo's z-up world and body frames (x forward, y left, z up) to the geometric controller's NED-like
#: ones (x forward, y right, z down): a half turn about x, its own inverse.
FLIP = (1.0, -1.0, -1.0)


def quaternion_to_matrix(quat: Tensor) -> Tensor:
    """``R (..., 3, 3)`` of unit-normalised quaternions ``(w, x, y, z)`` ``(..., 4)``."""
    q = quat / quat.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def rotor_mixer(model: mujoco.MjModel, body: int) -> np.ndarray:
    """``W (4, nu)``: the body-frame thrust along z and the moment ``(f_z, M_x, M_y, M_z)`` per unit control
    of every actuator, each a site transmission on ``body`` with no bias (a rotor's thrust and torque)."""
    W = np.zeros((4, model.nu))
    for a in range(model.nu):
        name = actuator_name(model, a)
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_SITE):
            raise ValueError(f"actuator {name!r}: the quadrotor mixer needs rotors as site transmissions")
        site = int(model.actuator_trnid[a, 0])
        if int(model.site_bodyid[site]) != body:
            raise ValueError(f"actuator {name!r} acts on a site of another body than the free body")
        if int(model.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_NONE):
            raise ValueError(f"actuator {name!r} has a bias: a rotor's thrust is gain × ctrl")
        gain = float(model.actuator_gainprm[a, 0])
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.site_quat[site])
        rotation = rotation.reshape(3, 3)
        force = rotation @ model.actuator_gear[a, :3] * gain
        moment = rotation @ model.actuator_gear[a, 3:] * gain + np.cross(model.site_pos[site], force)
        W[:, a] = [force[2], *moment]
    if np.linalg.matrix_rank(W) < 4:
        raise ValueError("the rotors cannot produce every thrust and moment (their mixing matrix has rank < 4)")
    return W


class MuJoCoGeometricController(GeometricController):
    """The geometric controller flying a MuJoCo free body through its rotors.

    The state's free joint ``(p, q, v, ω)`` (MuJoCo: z up, quaternion body → world, ``v`` in
    the world frame, ``ω`` in the body frame) becomes the controller's ``(p, v, Ω, R)`` in its
    frames (``F = diag(1, −1, −1)`` on both sides: ``p_c = F p``, ``v_c = F v``, ``Ω = F ω``,
    ``R_c = F R F``); its thrust ``f`` and moment ``M`` come back as the body wrench
    ``(f, F M)`` and the rotor controls ``ctrl = W⁺ (f, F M)`` (:func:`rotor_mixer`). Mass,
    inertia (principal axes along the body's) and gravity are the model's. The reference is
    the controller's own (:class:`~difftune_torch.mujoco.QuadrotorReferenceInMuJoCo`).
    """

    def __init__(
        self,
        system: MuJoCoSystem,
        k_x: float | Sequence[float] = 16.0,
        k_v: float | Sequence[float] = 5.6,
        k_R: float | Sequence[float] = 8.81,
        k_Omega: float | Sequence[float] = 2.54,
        lower: float = 0.5,
        upper: float = math.inf,
    ) -> None:
        if not isinstance(system, MuJoCoSystem):
            raise TypeError(f"MuJoCoGeometricController needs a MuJoCoSystem, got {type(system).__name__}")
        model = system.model
        free = [j for j in range(model.njnt) if TANGENT_JOINTS.get(int(model.jnt_type[j])) == "free"]
        if len(free) != 1:
            raise ValueError(f"MuJoCoGeometricController needs a model with one free joint, it has {len(free)}")
        body = int(model.jnt_bodyid[free[0]])
        if not np.allclose(np.abs(model.body_iquat[body]), [1, 0, 0, 0], atol=1e-9):
            raise ValueError("MuJoCoGeometricController: the body's principal axes must be its frame's axes")
        gravity = model.opt.gravity
        if not (gravity[0] == gravity[1] == 0 and gravity[2] < 0):
            raise ValueError(f"MuJoCoGeometricController needs gravity along -z, the model has {gravity.tolist()}")
        super().__init__(
            k_x,
            k_v,
            k_R,
            k_Omega,
            lower=lower,
            upper=upper,
            mass=float(model.body_subtreemass[body]),
            inertia=model.body_inertia[body].tolist(),
            gravity=float(-gravity[2]),
        )
        W = rotor_mixer(model, body)
        self.register_buffer("mixer", torch.as_tensor(np.linalg.pinv(W), dtype=torch.get_default_dtype()))
        self.qpos_address = int(model.jnt_qposadr[free[0]])
        self.qvel_address = model.nq + int(model.jnt_dofadr[free[0]])
        self.register_buffer("flip", torch.tensor(FLIP, dtype=torch.get_default_dtype()))

    def controller_state(self, x: Tensor) -> Tensor:
        """The controller's ``(p, v, Ω, R)`` (18 numbers) of a MuJoCo state."""
        qa, va = self.qpos_address, self.qvel_address
        flip = self.flip.to(x)
        R = quaternion_to_matrix(x[..., qa + 3 : qa + 7])
        R_c = flip[:, None] * R * flip
        return join_state(flip * x[..., qa : qa + 3], flip * x[..., va : va + 3], flip * x[..., va + 3 : va + 6], R_c)

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        out = self.evaluate(self.controller_state(x), ref)
        wrench = torch.cat([out["f"][..., None], self.flip.to(x) * out["M"]], dim=-1)
        return (self.mixer.to(x) * wrench.unsqueeze(-2)).sum(-1)
