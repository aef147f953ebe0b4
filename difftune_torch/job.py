"""One job's process-wide state: the seeds of python/numpy/torch and the intra-op thread count."""

from __future__ import annotations

import os
import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from ._tuner_checkpoint import _rng_state, _set_rng_state

__all__ = ["default_threads", "job_state", "seed_everything"]


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global generators with ``seed``."""
    random.seed(seed)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def default_threads(trials: int) -> int:
    """Intra-op threads when the config leaves them open.

    One trial runs thousands of tiny kernels, where extra threads only add
    overhead; a batch of trials makes the per-sample Jacobians big enough to
    split across every core (the thread study of ``python -m benchmarks.run``). Under ``torchrun`` the
    processes of one node share its cores (``LOCAL_WORLD_SIZE``).
    """
    sharing = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return 1 if trials == 1 else max(1, (os.cpu_count() or 1) // sharing)


@contextmanager
def job_state(seed: int, threads: int) -> Iterator[None]:
    """Seed python/numpy/torch and set the thread count for one job, then restore both.

    Several jobs of a sweep may run one after another in one process (the basic
    launcher); each starts from the same seeded state and leaves the process as
    it found it.
    """
    saved_threads = torch.get_num_threads()
    saved_rng = _rng_state()
    torch.set_num_threads(threads)
    seed_everything(seed)
    try:
        yield
    finally:
        torch.set_num_threads(saved_threads)
        _set_rng_state(saved_rng)
