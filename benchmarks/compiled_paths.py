"""The choices inside ``compile=True``, measured on the quadrotor (N = 4001), float64, 1 thread.

    python -m benchmarks.compiled_paths [--batches 1 100] [--blocks 128 512 2048] [--repeats 5] [--duration 10]

Run from the repository root. ``--duration 0.25 --batches 1 --blocks 128 --repeats 1`` is a quick smoke run.

1. The closed loop: eager (torchdiffeq, one odeint call), the compiled step called from a
   Python loop (the path taken where torch has no ``scan``), and the whole loop as one
   compiled ``scan`` (the default), per batch; states compared with the eager loop's.
2. ``LocalJacobians(compile=True)`` for several ``block_rows``, on the rows of one
   batch-1 run (4000) and of ten copies of it (40 000), against the eager vmapped Jacobians.

Medians of ``--repeats`` runs after one warm-up run (which includes the compilation).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from difftune_torch import _scan_loops
from difftune_torch.rollout import rollout
from difftune_torch.sensitivity import LocalJacobians

from . import problems


def median_time(fn, repeats: int) -> tuple[float, float]:
    """(warm-up seconds, median seconds of ``repeats`` runs)."""
    start = time.perf_counter()
    fn()
    warmup = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return warmup, statistics.median(times)


def closed_loops(problem, batch: int, repeats: int) -> None:
    experiment = problem.build(batch, "cpu")
    controller, times, reference, x0 = experiment.controller, experiment.times, experiment.reference, experiment.x0
    eager = rollout(experiment.plant, controller, reference, x0, times).states
    steps = problem.num_samples - 1
    scan = _scan_loops.scan

    def compiled():  # a plant of its own per path: each caches its compiled program
        return problem.build(batch, "cpu", True, "compile=true").plant

    paths = [
        ("eager", experiment.plant, scan),
        ("compiled step, Python loop", compiled(), None),
        ("compiled scan (default)", compiled(), scan),
    ]
    baseline = None
    for label, plant, scan_operator in paths:

        def run(plant=plant, scan_operator=scan_operator):
            _scan_loops.scan = scan_operator  # which compiled path the loop takes is read per call
            try:
                return rollout(plant, controller, reference, x0, times)
            finally:
                _scan_loops.scan = scan

        warmup, median = median_time(run, repeats)
        baseline = baseline or median
        diff = (run().states - eager).abs().max().item()
        print(
            f"B={batch:<4} {label:<28} {median * 1e3:9.1f} ms  {median / steps * 1e6:7.1f} µs/sample  "
            f"{baseline / median:5.2f}× eager  max |Δ state| {diff:.1e}  (warm-up {warmup:.1f} s)"
        )


def jacobian_blocks(problem, blocks: list[int], repeats: int) -> None:
    experiment = problem.build(1, "cpu")
    controller, times = experiment.controller, experiment.times
    run = rollout(experiment.plant, controller, experiment.reference, experiment.x0, times)
    for copies in (1, 10):
        x = run.states[0, :-1].repeat(copies, 1)
        ref = {key: value[0, :-1].repeat(copies, *([1] * (value.ndim - 2))) for key, value in run.reference.items()}
        theta = controller.gains_vector().expand(x.shape[0], -1)
        dt = times.diff().repeat(copies)
        rows = x.shape[0]
        eager = LocalJacobians(experiment.model, controller)
        _, eager_s = median_time(lambda: eager(x, ref, theta, dt), repeats)
        want = eager(x, ref, theta, dt)
        print(f"{rows} rows  eager (vmap)            {eager_s / rows * 1e6:6.2f} µs/row")
        for block in blocks:
            compiled = LocalJacobians(experiment.model, controller, compile=True, block_rows=block)
            warmup, median = median_time(lambda: compiled(x, ref, theta, dt), repeats)
            diff = max((a - b).abs().max().item() for a, b in zip(compiled(x, ref, theta, dt), want))
            print(
                f"{rows} rows  compiled, block_rows={block:<5} {median / rows * 1e6:6.2f} µs/row  "
                f"{eager_s / median:5.2f}× eager  max |Δ| {diff:.1e}  (warm-up {warmup:.1f} s)"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 100])
    parser.add_argument("--blocks", type=int, nargs="+", default=[128, 512, 2048])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--duration", type=float, default=None, help="seconds of the circle (default: the preset's)")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    problem = problems.quadrotor(args.duration)
    print(f"torch {torch.__version__}, 1 thread, float64 (quadrotor, N = {problem.num_samples})")
    for batch in args.batches:
        closed_loops(problem, batch, args.repeats)
    jacobian_blocks(problem, args.blocks, args.repeats)


if __name__ == "__main__":
    main()
