"""Why LS stalls on the quadrotor preset: the slope of the simulated loss against the sensitivities'.

    python -m scripts.model_step_slopes [--iterations 16] [--h 1e-5]    # from the repository root
    python -m scripts.model_step_slopes --iterations 1 --duration 0.5 --no-compile   # a quick run

Tunes the quadrotor circle with the safeguarded LS (RK4 plant, Jacobians from the
discrete model ``Quadrotor.step``, the paper's setup; compiled: ``experiment=quad_circle
optimizer=ls experiment.model_step=system compile=true`` through
``difftune_torch.compose``/``build_tuner``) for ``--iterations``
steps, then, along ``d = −g/‖g‖`` at the gains reached, prints the slope of the loss

* by central differences of the RK4 plant's loss and of the discrete plant's loss;
* from the sensitivities with the system's own step (``model_step=system``) and with
  the plant's RK4 step (``IntegratedSystem``, ``model_step=plant``), on that plant's states.

float64, 1 thread. Takes about a minute on 2 CPU cores (mostly the compilation).
"""

from __future__ import annotations

import argparse

from difftune_torch import build_tuner, compose
from difftune_torch.job import job_state
from difftune_torch.rollout import DiscretePlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems import IntegratedSystem


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=16)
    parser.add_argument("--h", type=float, default=1e-5, help="central-difference step along d")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of the circle (the preset's: 10)")
    parser.add_argument("--no-compile", dest="compile", action="store_false", help="eager loops and Jacobians")
    args = parser.parse_args()
    cfg = compose(
        "experiment=quad_circle",
        "optimizer=ls",
        "experiment.model_step=system",
        f"experiment.duration={args.duration!r}",
        f"compile={str(args.compile).lower()}",
        "logging=minimal",
    )
    with job_state(int(cfg.seed), 1):
        experiment, tuner = build_tuner(cfg)
        result = tuner.run(args.iterations)
        slopes(args, experiment, result)


def slopes(args: argparse.Namespace, experiment, result) -> None:
    """Print the tuned point, then the slopes along the normalised descent direction there."""
    system, controller, loss = experiment.model, experiment.controller, experiment.loss
    reference, x0, times = experiment.reference, experiment.x0, experiment.times
    accepted = sum(1 for info in result.step_info if info.get("accepted"))
    theta = controller.gains_vector().clone()
    print(f"after {result.iterations} LS iterations ({accepted} accepted): RMSE {result.final_rmse:.4f}")
    print("gains:", {name: [round(v, 4) for v in value] for name, value in controller.gains_dict().items()})

    rk4 = experiment.plant  # the preset's RK4 plant
    run = rollout(rk4, controller, reference, x0, times)
    own = propagate_sensitivities(system, controller, run.states, run.reference, times, loss)
    direction = -own.grad[0] / own.grad[0].norm()
    for name, plant, model in (("RK4 plant", rk4, system), ("discrete plant", DiscretePlant(system), system)):

        def plant_loss(t, plant=plant):
            controller.set_gains_vector(theta + t * direction)
            return loss(rollout(plant, controller, reference, x0, times))[0].item()

        slope = (plant_loss(args.h) - plant_loss(-args.h)) / (2 * args.h)
        controller.set_gains_vector(theta)
        states = rollout(plant, controller, reference, x0, times)
        sens = propagate_sensitivities(model, controller, states.states, states.reference, times, loss)
        print(
            f"{name:>15}: central differences {slope:+.6f}   sensitivities (model_step=system) "
            f"{(sens.grad[0] @ direction).item():+.6f}"
        )
    integrated = propagate_sensitivities(
        IntegratedSystem(system, "rk4"), controller, run.states, run.reference, times, loss
    )
    print(f"{'RK4 plant':>15}: sensitivities with model_step=plant {(integrated.grad[0] @ direction).item():+.6f}")


if __name__ == "__main__":
    main()
