"""The MuJoCo plant: one ``MjData`` per trial, stepped in a thread pool, the control held over a sample."""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import Tensor

from ..controllers.base import Controller
from ..rollout import Plant, per_sample_reference
from ..trajectories.base import ReferenceSamples
from .system import MuJoCoSystem


class MuJoCoPlant(Plant):
    """The closed loop on MuJoCo: trial ``b`` has its own ``MjData`` (and its own ``MjModel`` when the
    system has ``trial_models``), advanced by ``substeps`` ``mj_step``\\ s per sample with the control
    held; the trials are stepped by the system's thread pool.

    Every sample starts MuJoCo's constraint solver cold (``qacc_warmstart = 0``), as
    :meth:`MuJoCoSystem.step` does, so the plant's step and the model's are the same function
    bit for bit. A trial that MuJoCo reports as blown up (``mjWARN_BADQACC``, ``BADQPOS``,
    ``BADQVEL``, ``BADCTRL``: MuJoCo then resets the state and carries on) gets NaN states from
    that sample on, which the Tuner reads as divergence. The sample interval must be
    ``substeps × timestep``.
    """

    def __init__(self, system: MuJoCoSystem) -> None:
        if not isinstance(system, MuJoCoSystem):
            raise TypeError(f"MuJoCoPlant needs a MuJoCoSystem, got {type(system).__name__}")
        self.system = system
        self.engine = system.engine
        self._datas: list[mujoco.MjData] = []

    def trial_model(self, b: int, trials: int) -> mujoco.MjModel:
        models = self.engine.models
        if len(models) > 1 and len(models) != trials:
            raise ValueError(f"MuJoCoPlant: the system has models for {len(models)} trials, the run has {trials}")
        return models[b] if len(models) > 1 else models[0]

    def datas(self, trials: int) -> list[mujoco.MjData]:
        """One ``MjData`` per trial (kept between runs)."""
        if len(self._datas) != trials:
            self._datas = [mujoco.MjData(self.trial_model(b, trials)) for b in range(trials)]
        return self._datas

    def _step_trials(self, x: np.ndarray | None, u: np.ndarray, out: np.ndarray, dead: np.ndarray) -> None:
        """Step every trial from its data (or from ``x`` where given) under ``u``, into ``out``."""
        trials = u.shape[0]
        datas = self.datas(trials)
        engine = self.engine

        def work(start: int, stop: int) -> None:
            for b in range(start, stop):
                if dead[b]:
                    out[b] = np.nan
                    continue
                data = datas[b]
                data.qacc_warmstart[:] = 0.0
                if x is not None:
                    engine.load(data, x[b], u[b])
                else:
                    data.ctrl[:] = u[b]
                engine.advance(self.trial_model(b, trials), data, out[b])
                dead[b] = not np.isfinite(out[b]).all()

        engine.map_rows(trials, work)

    def advance(self, x: Tensor, u: Tensor, t0: Tensor, t1: Tensor) -> Tensor:
        self.engine.check_interval(np.asarray([float(t1 - t0)]))
        xs, us = x.detach().cpu().double().numpy(), u.detach().cpu().double().numpy()
        out = np.empty_like(xs)
        dead = ~np.isfinite(xs).all(axis=1)
        self._step_trials(xs, us, out, dead)
        return torch.from_numpy(out).to(x)

    def run_closed_loop(
        self, controller: Controller, reference: ReferenceSamples, x: Tensor, times: Tensor
    ) -> tuple[Tensor, Tensor]:
        self.engine.check_interval(times.diff().detach().cpu().double().numpy())
        per_step = per_sample_reference(reference)
        trials, n = x.shape
        states = np.empty((trials, times.shape[0], n))
        states[:, 0] = x.detach().cpu().double().numpy()
        dead = ~np.isfinite(states[:, 0]).all(axis=1)
        controls = []
        for k in range(times.shape[0] - 1):
            u = controller(x, per_step[k])
            controls.append(u)
            start = states[:, 0] if k == 0 else None  # later samples go on from each trial's MjData
            self._step_trials(start, u.detach().cpu().double().numpy(), states[:, k + 1], dead)
            x = torch.from_numpy(states[:, k + 1]).to(x)
        return torch.from_numpy(states).to(x), torch.stack(controls, dim=1)
