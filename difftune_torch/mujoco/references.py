"""References sampled in a MuJoCo model's state layout."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..trajectories.base import Reference, ReferenceSamples
from ..trajectories.quadrotor import QuadrotorReference
from ._engine import TANGENT_JOINTS, joint_name
from .controllers import FLIP, joint_actuators
from .system import MuJoCoSystem


class JointSines(Reference):
    """One sine per actuated joint about the initial configuration::

        q_d,j(t) = q0_j + A_j sin(2π f_j t),    f_j = frequency · (1 + i/2)

    for the ``i``-th actuated joint in the model's joint order, ``A_j = amplitude`` (rad for a
    hinge, m for a slide), or less where a joint range leaves less room: at most half the
    distance from ``q0_j`` to the nearer limit. Samples ``q_d``, ``qd_d`` ``(N, J)`` for
    :class:`~difftune_torch.mujoco.JointPD` and ``"state"`` ``(N, n)``: ``q0`` with the
    actuated joints at ``q_d``, their velocities at ``q̇_d``, everything else at rest.
    """

    def __init__(self, system: MuJoCoSystem, amplitude: float = 0.5, frequency: float = 0.25) -> None:
        if not isinstance(system, MuJoCoSystem):
            raise TypeError(f"JointSines needs a MuJoCoSystem, got {type(system).__name__}")
        if not amplitude > 0 or not frequency > 0:
            raise ValueError(f"JointSines: amplitude and frequency must be positive, got {amplitude}, {frequency}")
        model = system.model
        joints = sorted(a.joint for a in joint_actuators(model))
        self.qpos0 = system.initial_state()
        self.qpos_index = [int(model.jnt_qposadr[j]) for j in joints]
        self.qvel_index = [model.nq + int(model.jnt_dofadr[j]) for j in joints]
        amplitudes = []
        for j, index in zip(joints, self.qpos_index):
            room = amplitude
            if model.jnt_limited[j]:
                low, high = model.jnt_range[j]
                q0 = float(self.qpos0[index])
                room = min(amplitude, 0.5 * float(min(q0 - low, high - q0)))
            if not room > 0:
                raise ValueError(f"JointSines: joint {joint_name(model, j)!r} starts at a limit of its range")
            amplitudes.append(room)
        self.amplitudes = amplitudes
        self.frequencies = [frequency * (1.0 + i / 2.0) for i in range(len(joints))]

    def sample(self, t: Tensor) -> ReferenceSamples:
        amplitude = torch.tensor(self.amplitudes, dtype=t.dtype, device=t.device)
        omega = 2.0 * math.pi * torch.tensor(self.frequencies, dtype=t.dtype, device=t.device)
        phase = t[:, None] * omega
        q0 = self.qpos0.to(t)[self.qpos_index]
        q_d = q0 + amplitude * torch.sin(phase)
        qd_d = amplitude * omega * torch.cos(phase)
        state = self.qpos0.to(t).expand(t.shape[0], -1).clone()
        state[:, self.qpos_index] = q_d
        state[:, self.qvel_index] = qd_d
        return {"state": state, "q_d": q_d, "qd_d": qd_d}


class QuadrotorReferenceInMuJoCo(Reference):
    """A quadrotor reference (:mod:`difftune_torch.trajectories.quadrotor`, the controller's NED-like
    frame) for a MuJoCo free body: the controller's entries as they are, and ``"state"`` in the
    model's layout (the free joint at ``F p_d`` with the initial orientation, moving at ``F v_d``;
    ``F = diag(1, −1, −1)``; the rest at the initial state), for a loss on the position."""

    def __init__(self, system: MuJoCoSystem, reference: QuadrotorReference) -> None:
        if not isinstance(system, MuJoCoSystem):
            raise TypeError(f"QuadrotorReferenceInMuJoCo needs a MuJoCoSystem, got {type(system).__name__}")
        if not isinstance(reference, QuadrotorReference):
            raise TypeError(f"QuadrotorReferenceInMuJoCo needs a QuadrotorReference, got {type(reference).__name__}")
        model = system.model
        free = [j for j in range(model.njnt) if TANGENT_JOINTS.get(int(model.jnt_type[j])) == "free"]
        if len(free) != 1:
            raise ValueError(f"QuadrotorReferenceInMuJoCo needs a model with one free joint, it has {len(free)}")
        self.reference = reference
        self.qpos_address = int(model.jnt_qposadr[free[0]])
        self.qvel_address = model.nq + int(model.jnt_dofadr[free[0]])
        self.x0 = system.initial_state()

    def sample(self, t: Tensor) -> ReferenceSamples:
        samples = dict(self.reference(t))
        flip = torch.tensor(FLIP, dtype=t.dtype, device=t.device)
        state = self.x0.to(t).expand(t.shape[0], -1).clone()
        qa, va = self.qpos_address, self.qvel_address
        state[:, qa : qa + 3] = flip * samples["p_d"]
        state[:, va : va + 3] = flip * samples["v_d"]
        samples["state"] = state
        return samples
