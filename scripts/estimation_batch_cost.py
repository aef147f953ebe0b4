"""Cost of one noisy tuning iteration (EKF closed loop + sensitivities) for 1 vs 100 batched trials.

    python scripts/estimation_batch_cost.py --duration 0.5

The quadrotor with the paper's sensors and the EKF, per-trial gains; the
reported number is the best of ``--repeats`` wall-clock times of
``simulate`` + ``propagate_sensitivities`` at each batch size, and their ratio.
"""

from __future__ import annotations

import argparse
import time

import torch

from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.estimation import EstimatedClosedLoop, ExtendedKalmanFilter, NoiseStream, QuadrotorManifold, QuadrotorSensor
from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import ODEPlant
from difftune_torch.sensitivity import LocalJacobians, propagate_sensitivities
from difftune_torch.systems.quadrotor import Quadrotor
from difftune_torch.trajectories.base import sample_times
from difftune_torch.trajectories.quadrotor import Circle3D

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from noisy_monte_carlo import PROCESS_STD  # noqa: E402


def iteration_time(batch: int, duration: float, repeats: int, jacobian_every: int,
                   compile: bool = False) -> dict[str, float]:
    """Best wall times of the EKF loop, the sensitivities and both (one iteration)."""
    model = Quadrotor()
    controller = GeometricController.for_system(model)
    times = sample_times(duration, 0.0025)
    reference = Circle3D()(times)
    loss = TrackingLoss([1.0] * 3 + [0.0] * 15)
    x0 = Quadrotor.hover_state().expand(batch, -1).clone()
    if batch > 1:
        controller.batch_gains(batch)
    ekf = ExtendedKalmanFilter(model, QuadrotorSensor(), PROCESS_STD, 1e-3, QuadrotorManifold())
    loop = EstimatedClosedLoop(ODEPlant(model), ekf, reference, times, x0, NoiseStream(0, batch),
                               jacobian_every=jacobian_every, compile=compile)
    jacobians = LocalJacobians(model, controller, compile=compile)
    best = {"loop": float("inf"), "sensitivities": float("inf"), "iteration": float("inf")}
    for run in range(repeats + int(compile)):  # with compile, the first run compiles: not counted
        started = time.perf_counter()
        traj = loop(controller)
        looped = time.perf_counter()
        propagate_sensitivities(model, controller, traj.states, traj.reference, times, loss, jacobians=jacobians)
        done = time.perf_counter()
        if not (compile and run == 0):
            for key, value in (("loop", looped - started), ("sensitivities", done - looped),
                               ("iteration", done - started)):
                best[key] = min(best[key], value)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--jacobian-every", type=int, default=1)
    parser.add_argument("--compile", action="store_true", help="compiled EKF loop and Jacobians (runner's compile=true)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)
    one = iteration_time(1, args.duration, args.repeats, args.jacobian_every, args.compile)
    many = iteration_time(args.trials, args.duration, args.repeats, args.jacobian_every, args.compile)
    steps = int(round(args.duration / 0.0025))
    print(f"one iteration, {steps} steps, jacobian_every={args.jacobian_every}, "
          f"compile={args.compile}, threads={args.threads}: "
          f"1 trial {one['iteration']:.3f} s, {args.trials} trials {many['iteration']:.3f} s, "
          f"ratio {many['iteration'] / one['iteration']:.2f}")
    for name, times in (("1 trial", one), (f"{args.trials} trials", many)):
        print(f"  {name}: EKF loop {times['loop'] / steps * 1e3:.2f} ms per sample, "
              f"sensitivities {times['sensitivities']:.3f} s")

if __name__ == "__main__":
    main()
