"""The runner's names in one place (kept for existing imports).

The code lives by what it does: building a problem in :mod:`.builder`, the run
loop in :mod:`.runner`, the results.json payload in :mod:`.results`, figures in
:mod:`.figures`, seeds and threads in :mod:`.job`.
"""

from .builder import Experiment, build_experiment, build_optimizer, build_tuner, compose
from .figures import write_figures
from .job import default_threads, job_state, seed_everything
from .results import results_summary, write_results
from .runner import run_experiment

__all__ = [
    "Experiment",
    "build_experiment",
    "build_optimizer",
    "build_tuner",
    "compose",
    "default_threads",
    "job_state",
    "results_summary",
    "run_experiment",
    "seed_everything",
    "write_figures",
    "write_results",
]
