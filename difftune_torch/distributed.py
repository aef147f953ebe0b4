"""The trials of one run spread over processes: ``torchrun`` (or ``srun``) and ``torch.distributed``.

Under ``torchrun --nproc_per_node P -m difftune_torch ...`` (the environment sets ``WORLD_SIZE``,
``RANK``, ``MASTER_ADDR``, ...), every process builds the whole problem and the whole
:class:`~difftune_torch.tuner.Tuner`, but simulates and propagates only its shard of the
trials: process ``r`` of ``P`` takes the contiguous trials :func:`shard_bounds` gives it. After
each rollout and each propagation the per-trial results (the trajectories; the loss, ``g``,
``G``, ``R``, ``Qᵀr`` and diagnostics of every trial) are all-gathered in trial order, so every
process holds what one process would have computed and takes the same optimizer step. With
shared gains (``per_trial=false``) the model's ``L``, ``g`` and ``G`` are the sums of the
gathered trials: an all-reduce whose summation order is the single process's, so the gains agree
with a one-process run to round-off. The noise of trial ``i`` depends on ``(seed, i, draw)``
only (:class:`~difftune_torch.estimation.NoiseStream`), so a shard draws what the single
process draws for its trials.

Process 0 chooses the run directory and broadcasts it (Hydra's ``${now:}`` can differ between
processes), and only process 0 writes (results, checkpoint, TensorBoard, figures); every process
reads the checkpoint on ``resume=true``. The backend is ``gloo`` on the CPU and ``nccl`` on CUDA.
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import shutil
import tempfile
from collections.abc import Callable
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from .rollout import ClosedLoopTrajectory, expand_reference, rollout
from .sensitivity import LocalJacobians, Sensitivities, _with_trust, propagate_sensitivities

__all__ = [
    "TrialShards",
    "hydra_overrides",
    "initialise",
    "is_main_process",
    "shard_bounds",
    "shared_run_dir",
    "world_size",
]


def launched() -> bool:
    """Whether this process was started as one of several (``WORLD_SIZE`` > 1 in the environment)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def initialise(device: str | torch.device = "cpu") -> bool:
    """Join the process group the launcher describes (once); ``False`` when there is none to join.

    ``gloo`` for the CPU, ``nccl`` for CUDA (each process on ``cuda:LOCAL_RANK``).
    """
    if dist.is_available() and dist.is_initialized():
        return True
    if not launched():
        return False
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch has no torch.distributed")
    cuda = torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    return True


def world_size() -> int:
    """The number of processes of the run (1 without a process group)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_main_process() -> bool:
    """Whether this process writes the run's outputs (process 0, or the only one)."""
    return rank() == 0


def hydra_overrides() -> list[str]:
    """Extra Hydra overrides for a process other than 0: its own scratch run directory, no saved
    config and no log file (process 0's run directory is the run's; see :func:`shared_run_dir`)."""
    if not launched() or int(os.environ.get("RANK", "0")) == 0:
        return []
    scratch = tempfile.mkdtemp(prefix=f"difftune_rank{os.environ['RANK']}_")
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    return [f"hydra.run.dir={scratch}", "hydra.output_subdir=null", "hydra/job_logging=disabled"]


def shared_run_dir(path: os.PathLike | str) -> str:
    """Process 0's ``path``, on every process (``path`` itself without a process group)."""
    if world_size() == 1:
        return str(path)
    box = [str(path) if is_main_process() else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def shard_bounds(trials: int, processes: int, index: int) -> tuple[int, int]:
    """``[start, stop)`` of the trials process ``index`` of ``processes`` runs: contiguous, sizes differing
    by at most one, the larger ones first."""
    if processes > trials:
        raise ValueError(
            f"config error at 'trials': {trials} trial(s) cannot be shared by {processes} processes "
            "(start at most as many processes as trials)"
        )
    size, extra = divmod(trials, processes)
    start = index * size + min(index, extra)
    return start, start + size + (index < extra)


def all_gather_trials(local: Tensor, counts: list[int]) -> Tensor:
    """The processes' ``local (B_r, ...)`` concatenated in process order, on every process."""
    largest = max(counts)
    padded = local
    if local.shape[0] < largest:
        padded = torch.cat([local, local.new_zeros(largest - local.shape[0], *local.shape[1:])])
    pieces = [torch.empty_like(padded) for _ in counts]
    dist.all_gather(pieces, padded.contiguous())
    return torch.cat([piece[:count] for piece, count in zip(pieces, counts)])


class TrialShards:
    """One process's share of the trials of a Tuner: ``simulate`` and ``propagate`` for the whole batch
    that compute this process's trials and gather the others'.

    ``local`` is the same problem built for this process's trials alone (the builder's
    :func:`~difftune_torch.builder.build_experiment` with ``trials`` the shard's size), with its noise
    stream (if any) offset to the shard's first trial; ``experiment`` the whole problem. Pass
    ``simulate`` and ``propagate`` to the :class:`~difftune_torch.tuner.Tuner` of ``experiment``.
    """

    def __init__(self, experiment: Any, local: Any, bounds: list[tuple[int, int]]) -> None:
        self.experiment = experiment
        self.local = local
        self.counts = [stop - start for start, stop in bounds]
        self.start, self.stop = bounds[rank()]
        self.per_trial = experiment.options.per_trial
        self._noise = getattr(experiment.simulate, "noise", None)
        local_noise = getattr(local.simulate, "noise", None)
        if local_noise is not None:
            local_noise.trial_offset = self.start
        self._jacobians: dict[int, LocalJacobians] = {}

    def _local_gains(self, controller) -> None:
        theta = controller.gains_vector()
        self.local.controller.set_gains_vector(theta[self.start : self.stop] if self.per_trial else theta)

    def _gather(self, tensor: Tensor | None) -> Tensor | None:
        return None if tensor is None else all_gather_trials(tensor, self.counts)

    def simulate(self, controller) -> ClosedLoopTrajectory:
        """The rollout of every trial: this process's simulated, the others' gathered."""
        local = self.local
        self._local_gains(controller)
        if local.simulate is not None:
            if self._noise is not None:  # the whole run's stream is the one checkpointed
                local.simulate.noise.draws = self._noise.draws
            run = local.simulate(local.controller)
            if self._noise is not None:
                self._noise.draws = local.simulate.noise.draws
        else:
            run = rollout(local.plant, local.controller, local.reference, local.x0, local.times, options=local.options)
        reference = expand_reference(run.reference, run.num_trials)
        return ClosedLoopTrajectory(
            times=run.times,
            states=self._gather(run.states),
            controls=self._gather(run.controls),
            reference={key: self._gather(value.contiguous()) for key, value in reference.items()},
            true_states=self._gather(run.true_states),
        )

    def propagate(
        self,
        model,
        controller,
        states: Tensor,
        reference,
        times: Tensor,
        loss,
        chunk_size: int | None = None,
        jacobians: LocalJacobians | None = None,
        **options: Any,
    ) -> Sensitivities:
        """:func:`~difftune_torch.sensitivity.propagate_sensitivities` of every trial: this process's
        trials propagated, every per-trial result gathered."""
        self._local_gains(controller)
        compile = jacobians.compile if jacobians is not None else False
        if id(model) not in self._jacobians:
            self._jacobians[id(model)] = LocalJacobians(model, self.local.controller, compile=compile)
        span = slice(self.start, self.stop)
        reference = expand_reference(reference, states.shape[0])
        mine = propagate_sensitivities(
            model,
            self.local.controller,
            states[span],
            {key: value[span] for key, value in reference.items()},
            times,
            loss,
            chunk_size=chunk_size,
            jacobians=self._jacobians[id(model)],
            **options,
        )
        count = self.stop - self.start
        gathered = {
            field.name: self._gather(value)
            for field in dataclasses.fields(mine)
            if isinstance(value := getattr(mine, field.name), Tensor) and value.ndim and value.shape[0] == count
        }
        whole = dataclasses.replace(mine, **gathered)
        # the trust verdict is per trial too: judged again on every trial's gathered spectral radii
        return _with_trust(whole, model, bool(options.get("warn_untrusted", True)) and is_main_process())


def shard_trials(cfg: Any, experiment: Any, build: Callable[[Any], Any]) -> TrialShards:
    """This process's :class:`TrialShards` of ``experiment`` (built from ``cfg``); ``build`` builds the
    experiment of a config (the builder's ``build_experiment``)."""
    from omegaconf import OmegaConf

    trials = int(cfg.trials)
    bounds = [shard_bounds(trials, world_size(), index) for index in range(world_size())]
    start, stop = bounds[rank()]
    local_cfg = OmegaConf.merge(cfg, {"trials": stop - start, "per_trial": experiment.options.per_trial})
    return TrialShards(experiment, build(local_cfg), bounds)
