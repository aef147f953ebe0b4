"""Why LS stalls on the quadrotor preset: the slope of the simulated loss against the sensitivities'.

    python scripts/model_step_slopes.py [--iterations 16] [--h 1e-5]

Tunes the quadrotor circle with the safeguarded LS (RK4 plant, Jacobians from the
discrete model ``Quadrotor.step``, as the presets do; compiled) for ``--iterations``
steps, then, along ``d = −g/‖g‖`` at the gains reached, prints the slope of the loss

* by central differences of the RK4 plant's loss and of the discrete plant's loss;
* from the sensitivities with the system's own step (``model_step=system``) and with
  the plant's RK4 step (``IntegratedSystem``, ``model_step=plant``), on that plant's states.

float64, 1 thread. Takes about a minute on 2 CPU cores (mostly the compilation).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import methods, problems  # noqa: E402
from difftune_torch.optim import LineSearch  # noqa: E402
from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout  # noqa: E402
from difftune_torch.sensitivity import propagate_sensitivities  # noqa: E402
from difftune_torch.systems import IntegratedSystem  # noqa: E402
from difftune_torch.tuner import Tuner  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=16)
    parser.add_argument("--h", type=float, default=1e-5, help="central-difference step along d")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    problem = problems.quadrotor()
    system, loss = problem.system, problem.loss
    controller, times, reference, x0 = methods._setup(problem, 1, "cpu")
    tuner = Tuner(system, controller, reference, times, x0, loss, LineSearch(controller.gain_param_groups()),
                  plant=ODEPlant(system, "rk4", compile=True), compile=True)
    result = tuner.run(args.iterations)
    accepted = sum(1 for info in result.step_info if info.get("accepted"))
    theta = controller.gains_vector().clone()
    print(f"after {result.iterations} LS iterations ({accepted} accepted): RMSE {result.final_rmse.item():.4f}")
    print("gains:", {name: [round(v, 4) for v in value] for name, value in controller.gains_dict().items()})

    rk4 = ODEPlant(system, "rk4")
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
        print(f"{name:>15}: central differences {slope:+.6f}   sensitivities (model_step=system) "
              f"{(sens.grad[0] @ direction).item():+.6f}")
    integrated = propagate_sensitivities(IntegratedSystem(system, "rk4"), controller, run.states, run.reference,
                                         times, loss)
    print(f"{'RK4 plant':>15}: sensitivities with model_step=plant {(integrated.grad[0] @ direction).item():+.6f}")


if __name__ == "__main__":
    main()
