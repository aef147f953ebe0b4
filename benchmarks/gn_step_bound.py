"""GaussNewton's step bound: cases solved for each ``max_step`` on the least-squares benchmark's problems.

``python -m benchmarks.gn_step_bound [--max-steps 0.1 0.2 0.3 0.5]`` runs the default ``GaussNewton``
with each bound on the NIST StRD and Moré–Garbow–Hillstrom problems of
:mod:`difftune_torch.optim.problem_sets`, through :func:`benchmarks.least_squares.run_ours` (the same
memoising closure, budget ``100·(n+1)`` and solved-within-budget test as the main benchmark), and prints
a markdown table: solved on NIST's higher-difficulty cases, on all NIST cases and on MGH.  Counts only, no
timings.
"""

from __future__ import annotations

import argparse
from functools import partial

import difftune_torch.optim as dto
from benchmarks.least_squares import _budget, _solved_within, run_ours
from difftune_torch.optim.problem_sets import mgh_problems, nist_problems


def solved_counts(max_step: float | None, budget_factor: int = 100) -> dict[str, int]:
    """Cases the default GaussNewton with ``max_step`` solves: ``{"nist-higher", "nist", "mgh"}`` counts."""
    counts = {"nist-higher": 0, "nist": 0, "mgh": 0}
    for problem in nist_problems() + mgh_problems():
        budget = _budget(problem, budget_factor)
        f, count, _ = run_ours(problem, partial(dto.GaussNewton, max_step=max_step), budget)
        if _solved_within(budget, f, count):
            counts["mgh" if problem.family == "mgh" else "nist"] += 1
            counts["nist-higher"] += problem.family == "nist-higher"
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-steps", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.5])
    args = ap.parse_args(argv)
    print("| max_step | NIST higher (16) | NIST all (32) | MGH (36) |\n|---|---|---|---|")
    for bound in args.max_steps:
        c = solved_counts(bound)
        print(f"| {bound:g} | {c['nist-higher']} | {c['nist']} | {c['mgh']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
