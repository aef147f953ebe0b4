"""The NumPy side: MuJoCo's step and its transition Jacobians on rows of states, in a thread pool.

A state is ``x = (qpos, qvel, act)`` (``nq + nv + na`` numbers) and a control ``u = ctrl``
(``nu``). MuJoCo's own derivatives (:func:`mujoco.mjd_transitionFD`) are taken in the
tangent coordinates ``(dq, dv, da)`` (``2 nv + na``), where a quaternion of a free or ball
joint moves by a rotation vector in its body frame (``q ⊕ δ = q ⊗ exp(δ/2)``, what
:func:`mujoco.mj_integratePos` does). :class:`TangentMaps` turns them into Jacobians of the
state's own numbers, so that the sensitivities and the finite differences of a rollout see
the same function.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

#: The warnings by which MuJoCo reports (and silently resets) a simulation that blew up.
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)

#: The joint types whose positions :class:`TangentMaps` maps to the tangent space and back.
TANGENT_JOINTS = {
    int(mujoco.mjtJoint.mjJNT_FREE): "free",
    int(mujoco.mjtJoint.mjJNT_BALL): "ball",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
}


def joint_name(model: mujoco.MjModel, j: int) -> str:
    """The joint's name, or ``joint<j>`` for an unnamed one."""
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"


class TangentMaps:
    """``Q(x)`` (tangent × state) and ``P(x)`` (state × tangent) of a model's state layout.

    With ``q = (w, v)`` a quaternion block and ``δ`` its rotation vector::

        Q: δ = 2 [−v | w I − v^] dq / ‖q‖²     (the step depends on q only through q/‖q‖)
        P: dq = ½ [−vᵀ ; w I + v^] δ           (at the unit quaternions the step returns)

    and the identity on every other coordinate, so that ``∂x⁺/∂x = P(x⁺) A Q(x)`` and
    ``∂x⁺/∂u = P(x⁺) B`` for MuJoCo's tangent-space ``A``, ``B``.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        nq, nv, na = model.nq, model.nv, model.na
        self.n, self.nt = nq + nv + na, 2 * nv + na
        quats: list[tuple[int, int]] = []  # (qpos address, dof address) of every quaternion
        linear: list[tuple[int, int]] = []  # (qpos index, tangent index) of every plain coordinate
        for j in range(model.njnt):
            kind = int(model.jnt_type[j])
            if kind not in TANGENT_JOINTS:
                raise ValueError(
                    f"joint {joint_name(model, j)!r} has type {kind}, which the tangent maps do not cover "
                    f"(supported: {sorted(TANGENT_JOINTS.values())})"
                )
            qa, da = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
            if TANGENT_JOINTS[kind] == "free":
                linear += [(qa + i, da + i) for i in range(3)]
                quats.append((qa + 3, da + 3))
            elif TANGENT_JOINTS[kind] == "ball":
                quats.append((qa, da))
            else:
                linear.append((qa, da))
        linear += [(nq + i, nv + i) for i in range(nv + na)]  # qvel and act
        self.quats = quats
        base_q = np.zeros((self.nt, self.n))
        base_p = np.zeros((self.n, self.nt))
        for i, t in linear:
            base_q[t, i] = 1.0
            base_p[i, t] = 1.0
        self.base_q, self.base_p = base_q, base_p

    def _blocks(self, quat: np.ndarray, inverse: bool) -> np.ndarray:
        """``(R, 3, 4)`` blocks of Q (``inverse``) or ``(R, 4, 3)`` blocks of P for quaternions ``(R, 4)``."""
        w, v = quat[:, 0], quat[:, 1:]
        hat = np.zeros((quat.shape[0], 3, 3))
        hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
        hat[:, 1, 0], hat[:, 2, 0], hat[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
        eye = w[:, None, None] * np.eye(3)
        if inverse:
            scale = 2.0 / (quat * quat).sum(-1)
            return scale[:, None, None] * np.concatenate([-v[:, :, None], eye - hat], axis=2)
        return 0.5 * np.concatenate([-v[:, None, :], eye + hat], axis=1)

    def to_tangent(self, x: np.ndarray) -> np.ndarray:
        """``Q(x)`` for rows ``x (R, n)``: ``(R, nt, n)``."""
        out = np.repeat(self.base_q[None], x.shape[0], axis=0)
        for qa, da in self.quats:
            out[:, da : da + 3, qa : qa + 4] = self._blocks(x[:, qa : qa + 4], inverse=True)
        return out

    def from_tangent(self, x: np.ndarray) -> np.ndarray:
        """``P(x)`` for rows ``x (R, n)``: ``(R, n, nt)``."""
        out = np.repeat(self.base_p[None], x.shape[0], axis=0)
        for qa, da in self.quats:
            out[:, qa : qa + 4, da : da + 3] = self._blocks(x[:, qa : qa + 4], inverse=False)
        return out


class Engine:
    """``models`` stepped ``substeps`` times per sample on rows of states, in a pool of ``workers`` threads.

    ``models[0]`` is the nominal model; with more than one model, a call on ``R`` rows
    splits them into ``len(models)`` equal, consecutive blocks (trial-major, as the
    plant's ``(B, n)`` states and the sensitivities' ``B·T`` rows are laid out), block
    ``b`` on ``models[b]``; a row count that is not a multiple of it runs on ``models[0]``.
    """

    def __init__(
        self,
        models: Sequence[mujoco.MjModel],
        substeps: int,
        fd_eps: float,
        workers: int | None = None,
        fd_centered: bool = True,
    ) -> None:
        self.models = list(models)
        self.substeps = int(substeps)
        self.fd_eps = float(fd_eps)
        self.fd_centered = bool(fd_centered)
        model = self.models[0]
        self.nq, self.nv, self.na, self.nu = model.nq, model.nv, model.na, model.nu
        self.n = self.nq + self.nv + self.na
        self.timestep = float(model.opt.timestep)
        self.maps = TangentMaps(model)
        self.workers = max(1, int(workers if workers is not None else (os.cpu_count() or 1)))
        self._local = threading.local()
        self._pool: ThreadPoolExecutor | None = None

    # -- data and threads ------------------------------------------------------------

    def data(self, index: int) -> mujoco.MjData:
        """This thread's ``MjData`` of ``models[index]``."""
        datas = getattr(self._local, "datas", None)
        if datas is None:
            datas = self._local.datas = {}
        if index not in datas:
            datas[index] = mujoco.MjData(self.models[index])
        return datas[index]

    def map_rows(self, rows: int, work: Callable[[int, int], None]) -> None:
        """``work(start, stop)`` over ``rows`` split into one consecutive piece per worker thread."""
        pieces = min(self.workers, rows)
        if pieces <= 1:
            work(0, rows)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="mujoco")
        bounds = np.linspace(0, rows, pieces + 1).round().astype(int)
        for future in [self._pool.submit(work, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]:
            future.result()

    def model_index(self, row: int, rows: int) -> int:
        count = len(self.models)
        if count == 1 or rows % count:
            return 0
        return row // (rows // count)

    def check_interval(self, dt: np.ndarray) -> None:
        interval = self.substeps * self.timestep
        if dt.size and not np.allclose(dt, interval, rtol=1e-9, atol=1e-12):
            bad = float(dt.flat[int(np.argmax(np.abs(dt - interval)))])
            raise ValueError(
                f"MuJoCoSystem: a sample interval of {bad:g} s, but substeps × timestep = "
                f"{self.substeps} × {self.timestep:g} s = {interval:g} s"
            )

    # -- one row ---------------------------------------------------------------------

    def load(self, data: mujoco.MjData, x: np.ndarray, u: np.ndarray) -> None:
        """The state and control into ``data``, its clock at 0 (the step is that of a time-invariant model)."""
        nq, nv = self.nq, self.nv
        data.time = 0.0
        data.qpos[:] = x[:nq]
        data.qvel[:] = x[nq : nq + nv]
        if self.na:
            data.act[:] = x[nq + nv :]
        data.ctrl[:] = u

    def read(self, data: mujoco.MjData, out: np.ndarray) -> None:
        nq, nv = self.nq, self.nv
        out[:nq] = data.qpos
        out[nq : nq + nv] = data.qvel
        if self.na:
            out[nq + nv :] = data.act

    def advance(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``substeps`` of ``mj_step`` from the loaded state into ``out``; NaN if MuJoCo reported a blow-up."""
        for kind in DIVERGENCE_WARNINGS:
            data.warning[kind].number = 0
        for _ in range(self.substeps):
            mujoco.mj_step(model, data)
        if any(data.warning[kind].number for kind in DIVERGENCE_WARNINGS):
            out[:] = np.nan
        else:
            self.read(data, out)

    # -- transition Jacobians of one mj_step -----------------------------------------

    def transition(self, model: mujoco.MjModel, data: mujoco.MjData, A: np.ndarray, B: np.ndarray) -> None:
        """``A``, ``B`` of one ``mj_step`` at the data's state, in tangent coordinates: MuJoCo's
        :func:`mujoco.mjd_transitionFD` (central or forward differences), or :meth:`tangent_differences`
        (central) where MuJoCo has none (RK4)."""
        if int(model.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4):
            self.tangent_differences(model, data, A, B)
        else:
            mujoco.mjd_transitionFD(model, data, self.fd_eps, self.fd_centered, A, B, None, None)

    def tangent_differences(self, model: mujoco.MjModel, data: mujoco.MjData, A: np.ndarray, B: np.ndarray) -> None:
        """Central differences of one ``mj_step`` in the tangent coordinates, as ``mjd_transitionFD`` takes
        them (which MuJoCo does not offer for RK4): a position moves by :func:`mujoco.mj_integratePos`, the
        outputs are compared by :func:`mujoco.mj_differentiatePos`; a control outside its ``ctrlrange``
        gets a zero column and one at a bound a one-sided difference, as MuJoCo clamps it."""
        nq, nv, na, eps = self.nq, self.nv, self.na, self.fd_eps
        x0 = np.empty(self.n)
        self.read(data, x0)
        u0 = data.ctrl.copy()
        outputs = {}

        def stepped(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            self.load(data, x, u)
            data.qacc_warmstart[:] = 0.0
            mujoco.mj_step(model, data)
            out = np.empty(self.n)
            self.read(data, out)
            return out

        def tangent(plus: np.ndarray, minus: np.ndarray, scale: float) -> np.ndarray:
            dq = np.empty(nv)
            mujoco.mj_differentiatePos(model, dq, scale, minus[:nq], plus[:nq])
            return np.concatenate([dq, (plus[nq:] - minus[nq:]) / scale])

        for i in range(2 * nv + na):
            pair = []
            for sign in (1.0, -1.0):
                x = x0.copy()
                if i < nv:
                    velocity = np.zeros(nv)
                    velocity[i] = sign
                    mujoco.mj_integratePos(model, x[:nq], velocity, eps)
                else:
                    x[nq + i - nv] += sign * eps
                pair.append(stepped(x, u0))
            A[:, i] = tangent(pair[0], pair[1], 2.0 * eps)
        for k in range(self.nu):
            low, high = model.actuator_ctrlrange[k]
            limited = bool(model.actuator_ctrllimited[k])
            value = u0[k]
            up = bool(not limited or value + eps <= high)
            down = bool(not limited or value - eps >= low)
            if limited and not low <= value <= high:
                up = down = False
            if not (up or down):
                B[:, k] = 0.0
                continue
            u_plus, u_minus = u0.copy(), u0.copy()
            u_plus[k] += eps if up else 0.0
            u_minus[k] -= eps if down else 0.0
            key = "nominal"
            if not (up and down) and key not in outputs:
                outputs[key] = stepped(x0, u0)
            plus = stepped(x0, u_plus) if up else outputs[key]
            minus = stepped(x0, u_minus) if down else outputs[key]
            B[:, k] = tangent(plus, minus, (int(up) + int(down)) * eps)
        self.load(data, x0, u0)
        data.qacc_warmstart[:] = 0.0

    # -- rows ------------------------------------------------------------------------

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``x⁺ (R, n)`` of rows ``x (R, n)``, ``u (R, nu)`` (a fresh warm start on every row)."""
        rows = x.shape[0]
        out = np.empty_like(x)

        def work(start: int, stop: int) -> None:
            for r in range(start, stop):
                index = self.model_index(r, rows)
                data = self.data(index)
                data.qacc_warmstart[:] = 0.0
                self.load(data, x[r], u[r])
                self.advance(self.models[index], data, out[r])

        self.map_rows(rows, work)
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``∂x⁺/∂x (R, n, n)``, ``∂x⁺/∂u (R, n, nu)`` of the rows, in the state's own coordinates.

        Over the substeps ``A = A_s ⋯ A_1`` and ``B = Σ_i A_s ⋯ A_{i+1} B_i``, each factor from
        :meth:`transition` (central differences) at the substep's state.
        """
        rows, nt = x.shape[0], self.maps.nt
        A = np.empty((rows, nt, nt))
        B = np.empty((rows, nt, self.nu))
        after = np.empty_like(x)

        def work(start: int, stop: int) -> None:
            a_i, b_i = np.zeros((nt, nt)), np.zeros((nt, self.nu))
            for r in range(start, stop):
                index = self.model_index(r, rows)
                model, data = self.models[index], self.data(index)
                data.qacc_warmstart[:] = 0.0
                self.load(data, x[r], u[r])
                a, b = np.eye(nt), np.zeros((nt, self.nu))
                for _ in range(self.substeps):
                    self.transition(model, data, a_i, b_i)
                    a, b = a_i @ a, a_i @ b + b_i
                    mujoco.mj_step(model, data)
                A[r], B[r] = a, b
                self.read(data, after[r])

        self.map_rows(rows, work)
        P = self.maps.from_tangent(after)
        return P @ A @ self.maps.to_tangent(x), P @ B

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
