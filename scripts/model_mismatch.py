"""Model mismatch: the plant is not the model; tune with the nominal model's Jacobians on measured data.

Plant: the quadrotor with mass x``--mass-factor`` (default 1.2, +20 %) and inertia
x``--inertia-factor`` (default 1.3). The controller's feed-forward and the
sensitivities use the preset's nominal model (mass 4.34, J = diag(0.0820, 0.0845, 0.1377)).
The measured states are the plant's (full state, noise-free: --noisy puts the
paper's sensors and the EKF, built on the nominal model, in the loop: the ``_noisy``
preset). Reports the plant's true position RMSE before and after tuning.

    python -m scripts.model_mismatch --method lm --iterations 3      # from the repository root
    python -m scripts.model_mismatch --iterations 1 --duration 0.5 --no-compile   # a quick run

The problem is the preset's, built by ``difftune_torch.compose``/``build_tuner`` with
``experiment.plant.system`` set to the heavier quadrotor and ``experiment.model_step=system``
(the sensitivities and the EKF from the nominal model's own discrete step).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from difftune_torch import build_tuner, compose
from difftune_torch.estimation import TrueRMSERecorder
from difftune_torch.job import job_state


def mismatch_overrides(args: argparse.Namespace) -> list[str]:
    """The runner's overrides for this study (the plant's quadrotor from the preset's, scaled)."""
    preset = {"circle": "quad_circle", "figure8": "quad_figure8"}[args.trajectory]
    nominal = compose(f"experiment={preset}").experiment.system
    inertia = ",".join(repr(float(j) * args.inertia_factor) for j in nominal.inertia)
    plant_system = (
        f"{{_target_:{nominal._target_},mass:{nominal.mass * args.mass_factor!r},"
        f"inertia:[{inertia}],gravity:{nominal.gravity!r}}}"
    )
    return [
        f"experiment={preset}_noisy" if args.noisy else f"experiment={preset}",
        f"optimizer={args.method}",
        f"iterations={args.iterations}",
        f"experiment.duration={args.duration!r}",
        f"experiment.plant.system={plant_system}",
        "experiment.model_step=system",
        f"compile={str(args.compile).lower()}",
        *([f"experiment.estimator.jacobian_every={args.jacobian_every}"] if args.noisy else []),
        "logging=minimal",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectory", choices=["circle", "figure8"], default="circle")
    parser.add_argument("--method", default="lm", help="an optimizer preset (configs/optimizer/)")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--mass-factor", type=float, default=1.2)
    parser.add_argument("--inertia-factor", type=float, default=1.3)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--noisy", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/model_mismatch.json"))
    parser.add_argument("--jacobian-every", type=int, default=1, help="EKF Jacobian refresh (with --noisy)")
    parser.add_argument("--no-compile", dest="compile", action="store_false", help="eager loops and Jacobians")
    args = parser.parse_args()
    cfg = compose(*mismatch_overrides(args))
    with job_state(int(cfg.seed), 1):
        experiment, tuner = build_tuner(cfg)
        recorder = TrueRMSERecorder(experiment.loss)
        started = time.perf_counter()
        result = tuner.run(args.iterations, callback=recorder)
    plant_system, model = experiment.plant.system, experiment.model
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
    print(
        f"true plant RMSE {h[0]:.4f} -> {h[-1]:.4f} m ({100 * (1 - h[-1] / h[0]):.0f} % lower) "
        f"after {result.iterations} {args.method} iterations, {out['wall_time_s']:.0f} s"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
