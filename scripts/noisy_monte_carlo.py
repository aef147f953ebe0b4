"""Monte Carlo tuning of the quadrotor with noisy sensors and an EKF, beside the noise-free run.

For each trajectory and method: a noise-free run (one trial: it is
deterministic) and a noisy run of ``--trials`` trials batched in one rollout,
each trial with its own noise stream and its own gains. Writes one JSON per
(trajectory, method) into ``--out`` with the per-iteration loss (mean, std),
the true RMSE (mean, std), the tuned gains (mean, std) and the EKF's estimation
RMSE. ``scripts/monte_carlo_tables.py`` turns them into the appendix tables.

The JSON is rewritten after every iteration (``"partial": true`` until a run ends),
so an interrupted sweep keeps what it computed.

Full paper version (hours on a workstation):
    python scripts/noisy_monte_carlo.py --trials 100 --iterations 100 --jacobian-every 1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.estimation import (
    EstimatedClosedLoop,
    ExtendedKalmanFilter,
    NoiseStream,
    QuadrotorManifold,
    QuadrotorSensor,
    TrueRMSERecorder,
    estimation_rmse,
)
from difftune_torch.loss import TrackingLoss
from difftune_torch.optim import GaussNewton, LevenbergMarquardt, LineSearch
from difftune_torch.rollout import ODEPlant
from difftune_torch.systems import IntegratedSystem
from difftune_torch.systems.quadrotor import Quadrotor
from difftune_torch.trajectories.base import sample_times
from difftune_torch.trajectories.quadrotor import Circle3D, Figure8
from difftune_torch.tuner import Tuner

#: Per-step process noise of the quadrotor EKF (δp, δv, δΩ, δθ): see docs/noise_and_logged_data.md.
PROCESS_STD = [1e-4] * 3 + [1e-3] * 3 + [1e-3] * 3 + [1e-4] * 3
TRAJECTORIES = {"circle": Circle3D, "figure8": Figure8}


def make_optimizer(method: str, controller):
    groups = controller.gain_param_groups()
    if method == "gd":
        return torch.optim.SGD(groups, lr=1e-3)
    if method == "gdm":
        return torch.optim.SGD(groups, lr=1e-3, momentum=0.5)
    if method == "ls":
        return LineSearch(groups)
    if method == "gn":
        return GaussNewton(groups)
    if method == "lm":
        return LevenbergMarquardt(groups, damping=20.0)
    raise ValueError(f"unknown method {method!r}")


def run(
    trajectory: str,
    method: str,
    trials: int,
    iterations: int,
    noisy: bool,
    seed: int,
    duration: float,
    jacobian_every: int,
    mass_factor: float = 1.0,
    compile: bool = True,
    on_iteration=None,
    model_step: str = "system",
) -> dict:
    """One tuning run; ``on_iteration(summary)`` gets the summary so far after every iteration.

    ``model_step="plant"``: the sensitivities use the RK4 step the plant integrates
    (``IntegratedSystem``), the exact gradient of the simulated loss; the EKF keeps the model's own.
    """
    model = Quadrotor()
    plant_system = Quadrotor(mass=model.mass * mass_factor)
    controller = GeometricController.for_system(model)
    times = sample_times(duration, 0.0025)
    reference = TRAJECTORIES[trajectory]()(times)
    loss = TrackingLoss([1.0] * 3 + [0.0] * 15)
    x0 = Quadrotor.hover_state()
    batch = trials if noisy else 1
    if batch > 1:
        controller.batch_gains(batch)
        x0 = x0.expand(batch, -1).clone()
    optimizer = make_optimizer(method, controller)
    plant = ODEPlant(plant_system, compile=compile and not noisy)
    simulate = None
    if noisy:
        ekf = ExtendedKalmanFilter(model, QuadrotorSensor(mass=model.mass), PROCESS_STD, 1e-3, QuadrotorManifold())
        simulate = EstimatedClosedLoop(
            plant, ekf, reference, times, x0, NoiseStream(seed, batch), jacobian_every=jacobian_every, compile=compile
        )
    sensitivity_model = IntegratedSystem(model, "rk4", 1) if model_step == "plant" else model
    tuner = Tuner(
        sensitivity_model,
        controller,
        reference,
        times,
        x0,
        loss,
        optimizer,
        plant=None if noisy else plant,
        simulate=simulate,
        compile=compile,
    )
    started = time.perf_counter()
    recorder = TrueRMSERecorder(loss)
    settings = {
        "trajectory": trajectory,
        "method": method,
        "noisy": noisy,
        "trials": batch,
        "duration": duration,
        "jacobian_every": jacobian_every,
        "mass_factor": mass_factor,
        "compile": compile,
        "model_step": model_step,
    }

    def callback(t: Tuner, iteration: int) -> None:
        recorder(t, iteration)
        if on_iteration is not None:
            on_iteration(summarise(t, recorder, settings, time.perf_counter() - started, partial=True))

    tuner.run(iterations, callback=callback)
    return summarise(tuner, recorder, settings, time.perf_counter() - started, partial=False)


def summarise(tuner: Tuner, recorder: TrueRMSERecorder, settings: dict, wall: float, partial: bool) -> dict:
    result = tuner.result()
    batch, noisy = settings["trials"], settings["noisy"]
    loss_h = result.loss_history.double()
    out = dict(settings) | {
        "iterations": result.iterations,
        "status": "running" if partial else result.status,
        "message": result.message,
        "partial": partial,
        "wall_time_s": wall,
        "gain_names": result.gain_names,
        "loss_history_mean": loss_h.mean(-1).tolist(),
        "loss_history_std": (loss_h.std(-1) if batch > 1 else torch.zeros(loss_h.shape[0])).tolist(),
        "rmse_history_mean": result.rmse_history.double().mean(-1).tolist(),
    }
    final = result.final_gains.double()
    if final.ndim == 2:
        out["gains_mean"], out["gains_std"] = final.mean(0).tolist(), final.std(0).tolist()
    else:
        out["gains_mean"], out["gains_std"] = final.tolist(), [0.0] * final.numel()
    if noisy:
        true_h = recorder.history.double()
        out["true_rmse_history_mean"] = true_h.mean(-1).tolist()
        out["true_rmse_history_std"] = true_h.std(-1).tolist() if batch > 1 else [0.0] * true_h.shape[0]
        est = estimation_rmse(tuner.evaluate().trajectory, QuadrotorManifold()).double().mean(0)
        out["ekf_rmse_final"] = {
            "position_m": float(est[0:3].norm()),
            "velocity_m_s": float(est[3:6].norm()),
            "angular_velocity_rad_s": float(est[6:9].norm()),
            "attitude_rad": float(est[9:12].norm()),
        }
    else:
        out["true_rmse_history_mean"] = out["rmse_history_mean"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", default="circle,figure8")
    parser.add_argument("--methods", default="gd,gdm,ls,gn,lm")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--jacobian-every", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mass-factor", type=float, default=1.0, help="plant mass / model mass (model mismatch)")
    parser.add_argument("--only", choices=["both", "noisy", "clean"], default="both")
    parser.add_argument("--out", type=Path, default=Path("outputs/noisy_monte_carlo"))
    parser.add_argument(
        "--model-step",
        choices=["system", "plant"],
        default="system",
        help="the sensitivities' model: the system's own step (the paper's) or the plant's RK4 step",
    )
    parser.add_argument(
        "--no-compile",
        dest="compile",
        action="store_false",
        help="eager loops (no one-time compilation; ~10x slower per EKF sample)",
    )
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    for trajectory in args.trajectories.split(","):
        for method in args.methods.split(","):
            record = {"command": vars(args) | {"out": str(args.out)}}
            for noisy in (False, True):
                if (args.only == "noisy" and not noisy) or (args.only == "clean" and noisy):
                    continue
                key = "noisy" if noisy else "noise_free"
                path = args.out / f"{trajectory}_{method}.json"

                def save_partial(summary, key=key, path=path, record=record):
                    record[key] = summary
                    path.write_text(json.dumps(record, indent=1))

                record[key] = run(
                    trajectory,
                    method,
                    args.trials,
                    args.iterations,
                    noisy,
                    args.seed,
                    args.duration,
                    args.jacobian_every,
                    args.mass_factor,
                    args.compile,
                    save_partial,
                    args.model_step,
                )
                print(
                    f"{trajectory} {method} {key}: loss {record[key]['loss_history_mean'][0]:.4g} -> "
                    f"{record[key]['loss_history_mean'][-1]:.4g}, true RMSE "
                    f"{record[key]['true_rmse_history_mean'][-1]:.4f}, {record[key]['wall_time_s']:.0f} s",
                    flush=True,
                )
                (args.out / f"{trajectory}_{method}.json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
