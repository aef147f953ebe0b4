"""Model mismatch: the plant is not the model; tune with the nominal model's Jacobians on measured data.

Plant: the quadrotor with mass x``--mass-factor`` (default 1.2, +20 %) and inertia
x``--inertia-factor`` (default 1.3). The controller's feed-forward and the
sensitivities use the nominal model (mass 4.34, J = diag(0.0820, 0.0845, 0.1377)).
The measured states are the plant's (full state, noise-free: --noisy puts the
paper's sensors and the EKF, built on the nominal model, in the loop). Reports
the plant's true position RMSE before and after tuning.

    python scripts/model_mismatch.py --method lm --iterations 3
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.estimation import (
    EstimatedClosedLoop, ExtendedKalmanFilter, NoiseStream, QuadrotorManifold, QuadrotorSensor, TrueRMSERecorder,
)
from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import ODEPlant
from difftune_torch.systems.quadrotor import Quadrotor
from difftune_torch.trajectories.base import sample_times
from difftune_torch.trajectories.quadrotor import Circle3D, Figure8
from difftune_torch.tuner import Tuner

import sys

sys.path.insert(0, str(Path(__file__).resolve().parent))
from noisy_monte_carlo import PROCESS_STD, make_optimizer  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectory", choices=["circle", "figure8"], default="circle")
    parser.add_argument("--method", default="lm")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--mass-factor", type=float, default=1.2)
    parser.add_argument("--inertia-factor", type=float, default=1.3)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--noisy", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/model_mismatch.json"))
    parser.add_argument("--jacobian-every", type=int, default=1, help="EKF Jacobian refresh (with --noisy)")
    parser.add_argument("--no-compile", dest="compile", action="store_false", help="eager loops and Jacobians")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    model = Quadrotor()
    plant_system = Quadrotor(mass=model.mass * args.mass_factor,
                             inertia=(model.inertia * args.inertia_factor).tolist())
    controller = GeometricController.for_system(model)
    times = sample_times(args.duration, 0.0025)
    reference = (Circle3D if args.trajectory == "circle" else Figure8)()(times)
    loss = TrackingLoss([1.0] * 3 + [0.0] * 15)
    x0 = Quadrotor.hover_state()
    plant = ODEPlant(plant_system, compile=args.compile and not args.noisy)
    simulate = None
    if args.noisy:
        ekf = ExtendedKalmanFilter(model, QuadrotorSensor(mass=model.mass), PROCESS_STD, 1e-3, QuadrotorManifold())
        simulate = EstimatedClosedLoop(plant, ekf, reference, times, x0, NoiseStream(0, 1),
                                       jacobian_every=args.jacobian_every, compile=args.compile)
    tuner = Tuner(model, controller, reference, times, x0, loss, make_optimizer(args.method, controller),
                  plant=None if args.noisy else plant, simulate=simulate, compile=args.compile)
    recorder = TrueRMSERecorder(loss)
    started = time.perf_counter()
    result = tuner.run(args.iterations, callback=recorder)
    out = {
        "command": vars(args) | {"out": str(args.out)},
        "plant": {"mass": plant_system.mass, "inertia": plant_system.inertia.tolist()},
        "model": {"mass": model.mass, "inertia": model.inertia.tolist()},
        "true_rmse_history": recorder.history[:, 0].tolist(),
        "seen_rmse_history": result.rmse_history[:, 0].tolist(),
        "gain_names": result.gain_names,
        "initial_gains": result.initial_gains.tolist(),
        "final_gains": result.final_gains.tolist(),
        "status": result.status,
        "wall_time_s": time.perf_counter() - started,
    }
    h = out["true_rmse_history"]
    print(f"true plant RMSE {h[0]:.4f} -> {h[-1]:.4f} m ({100 * (1 - h[-1] / h[0]):.0f} % lower) "
          f"after {result.iterations} {args.method} iterations, {out['wall_time_s']:.0f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
