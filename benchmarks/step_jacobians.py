"""Hand-derived ``Quadrotor.step_jacobians`` against ``torch.func.jacfwd`` of ``step``, per sample.

    python -m benchmarks.step_jacobians [--rows 400 40000] [--repeats 5]    # from the repository root

Both vmapped over random states (R on SO(3)), float64, 1 thread; medians after a warm-up.
Prints the time per sample, the ratio and the largest difference.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.func import jacfwd, vmap

from difftune_torch.lie import exp_so3
from difftune_torch.systems.quadrotor import Quadrotor


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, nargs="+", default=[400, 40000])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    quad = Quadrotor()
    gen = torch.Generator().manual_seed(0)
    for rows in args.rows:
        x = torch.randn(rows, 18, generator=gen)
        x[:, 9:] = exp_so3(torch.randn(rows, 3, generator=gen)).flatten(-2)
        u = torch.randn(rows, 4, generator=gen) * 10
        dt = torch.full((rows,), 0.0025)
        auto = vmap(jacfwd(quad.step, argnums=(0, 1)))
        own = vmap(quad.step_jacobians)
        t_auto = median_time(lambda: auto(x, u, dt), args.repeats)
        t_own = median_time(lambda: own(x, u, dt), args.repeats)
        diff = max(float((a - b).abs().max()) for a, b in zip(auto(x, u, dt), own(x, u, dt)))
        print(
            f"{rows} rows: jacfwd {t_auto / rows * 1e6:.2f} us/sample, hand-derived {t_own / rows * 1e6:.2f} "
            f"us/sample, {t_auto / t_own:.1f}x faster, max |diff| {diff:.1e}"
        )


if __name__ == "__main__":
    main()
