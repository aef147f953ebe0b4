"""Run by ``torchrun`` from tests/test_distributed.py: the tiny jobs of that test, in one process group.

``python -m torch.distributed.run --standalone --nproc_per_node 2 tests/distributed_jobs.py OUT_DIR``
writes OUT_DIR/<job>/results.json (process 0): per-trial gains over 1 then resumed to 2 iterations,
and shared gains over 2 iterations.
"""

import sys
from pathlib import Path

from difftune_torch import compose
from difftune_torch.runner import run_experiment

#: A tiny noisy problem: uneven shards (3 trials on 2 processes), the EKF's noise streams.
TINY = (
    "experiment=dubins_circle_noisy",
    "optimizer=alm",
    "trials=3",
    "seed=3",
    "experiment.duration=0.5",
    "logging.figures=false",
    "logging.tensorboard=false",
)

JOBS = {
    "per_trial": [("per_trial=true", "iterations=1"), ("per_trial=true", "iterations=2", "resume=true")],
    "shared": [("per_trial=false", "iterations=2")],
}

if __name__ == "__main__":
    out = Path(sys.argv[1])
    for name, runs in JOBS.items():
        for overrides in runs:
            run_experiment(compose(*TINY, *overrides), out / name)
