"""Cost of one noisy tuning iteration (EKF closed loop + sensitivities) for 1 vs 100 batched trials.

    python -m scripts.estimation_batch_cost --duration 0.5     # from the repository root
    python -m scripts.estimation_batch_cost --duration 0.05 --trials 4 --repeats 1   # a quick run

The quadrotor with the paper's sensors and the EKF (``experiment=quad_circle_noisy``, built
by ``difftune_torch.compose``/``build_experiment``), per-trial gains; the
reported number is the best of ``--repeats`` wall-clock times of
``simulate`` + ``propagate_sensitivities`` at each batch size, and their ratio.
"""

from __future__ import annotations

import argparse
import time

import torch

from difftune_torch import compose
from difftune_torch.builder import build_experiment
from difftune_torch.sensitivity import LocalJacobians, propagate_sensitivities


def iteration_time(
    batch: int, duration: float, repeats: int, jacobian_every: int, compile: bool = False
) -> dict[str, float]:
    """Best wall times of the EKF loop, the sensitivities and both (one iteration)."""
    experiment = build_experiment(
        compose(
            "experiment=quad_circle_noisy",
            "experiment.model_step=system",
            f"experiment.duration={duration!r}",
            f"trials={batch}",
            f"experiment.estimator.jacobian_every={jacobian_every}",
            f"compile={str(compile).lower()}",
        )
    )
    model, controller, times, loss, loop = (
        experiment.model,
        experiment.controller,
        experiment.times,
        experiment.loss,
        experiment.simulate,
    )
    jacobians = LocalJacobians(model, controller, compile=compile)
    best = {"loop": float("inf"), "sensitivities": float("inf"), "iteration": float("inf")}
    for run in range(repeats + int(compile)):  # with compile, the first run compiles: not counted
        started = time.perf_counter()
        traj = loop(controller)
        looped = time.perf_counter()
        propagate_sensitivities(model, controller, traj.states, traj.reference, times, loss, jacobians=jacobians)
        done = time.perf_counter()
        if not (compile and run == 0):
            for key, value in (
                ("loop", looped - started),
                ("sensitivities", done - looped),
                ("iteration", done - started),
            ):
                best[key] = min(best[key], value)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--jacobian-every", type=int, default=1)
    parser.add_argument(
        "--compile", action="store_true", help="compiled EKF loop and Jacobians (runner's compile=true)"
    )
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)
    one = iteration_time(1, args.duration, args.repeats, args.jacobian_every, args.compile)
    many = iteration_time(args.trials, args.duration, args.repeats, args.jacobian_every, args.compile)
    steps = round(args.duration / 0.0025)
    print(
        f"one iteration, {steps} steps, jacobian_every={args.jacobian_every}, "
        f"compile={args.compile}, threads={args.threads}: "
        f"1 trial {one['iteration']:.3f} s, {args.trials} trials {many['iteration']:.3f} s, "
        f"ratio {many['iteration'] / one['iteration']:.2f}"
    )
    for name, times in (("1 trial", one), (f"{args.trials} trials", many)):
        print(
            f"  {name}: EKF loop {times['loop'] / steps * 1e3:.2f} ms per sample, "
            f"sensitivities {times['sensitivities']:.3f} s"
        )


if __name__ == "__main__":
    main()
