"""The hand-derived local Jacobians against ``torch.func``'s, eager and compiled.

    python -m benchmarks.controller_jacobians [--systems dubins quadrotor] [--repeats 5]

1. The controllers' ``control_jacobians``: hand-derived against ``jacrev`` (the default hook).
2. The plant step's (``experiment.model_step=plant``): ``IntegratedSystem.step_jacobians``, the
   system's ``rhs_jacobians`` chained through the RK4 stages, against ``jacfwd`` through the step.

Run from the repository root with ``OMP_NUM_THREADS=1``. On the rows of one preset rollout
(``experiment.model_step=system``; the quadrotor over its first 2.5 s), times
:meth:`LocalJacobians.closed_loop` with the controller's ``control_jacobians`` as shipped and
with the other choice: for the Dubins car the ``jacrev`` default against its hand-derived
override, for the quadrotor its ``jacrev`` default against
:meth:`GeometricController.forward_mode_jacobians`. All variants alternate in one loop; the
figure is the fastest of ``--repeats`` runs after a warm-up run (which compiles).
"""

from __future__ import annotations

import argparse
import time

import torch

from difftune_torch.controllers.base import Controller
from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.rollout import rollout
from difftune_torch.sensitivity import LocalJacobians

from . import problems


def _variant(controller: Controller, name: str) -> Controller:
    """``controller`` with the other ``control_jacobians`` (sharing its parameters)."""
    if isinstance(controller, GeometricController):
        hook = GeometricController.forward_mode_jacobians
    else:
        hook = Controller.control_jacobians
    cls = type(f"{type(controller).__name__}{name}", (type(controller),), {"control_jacobians": hook})
    other = cls.__new__(cls)
    other.__dict__ = controller.__dict__
    return other


def compare(name: str, repeats: int) -> None:
    problem = problems.problem(name, 2.5 if name == "quadrotor" else None, "system")
    experiment = problem.build(1, "cpu", True)
    run = rollout(experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times)
    x = run.states[0, :-1]
    ref = {key: value[0, :-1] for key, value in run.reference.items()}
    controller = experiment.controller
    theta = controller.gains_vector().expand(x.shape[0], -1).contiguous()
    dt = experiment.times.diff()
    other_name = "ForwardMode" if isinstance(controller, GeometricController) else "Jacrev"
    other = _variant(controller, other_name)
    shipped = "jacrev (shipped)" if isinstance(controller, GeometricController) else "by hand (shipped)"
    alternative = "forward_mode_jacobians" if isinstance(controller, GeometricController) else "jacrev"
    variants = {}
    for label, ctrl in ((shipped, controller), (alternative, other)):
        for compiled in (False, True):
            variants[f"{label}, {'compiled' if compiled else 'eager'}"] = LocalJacobians(
                experiment.model, ctrl, compile=compiled
            )
    _time_variants(name, variants, (x, ref, theta, dt), repeats)


def compare_plant_step(name: str, repeats: int) -> None:
    """(2): the chained plant-step Jacobians against ``jacfwd`` through the step (in ``closed_loop``)."""
    from difftune_torch.systems.base import IntegratedSystem, System

    problem = problems.problem(name, 2.5 if name == "quadrotor" else None, "plant")
    experiment = problem.build(1, "cpu", True)
    run = rollout(experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times)
    x = run.states[0, :-1]
    ref = {key: value[0, :-1] for key, value in run.reference.items()}
    controller, model = experiment.controller, experiment.model
    theta = controller.gains_vector().expand(x.shape[0], -1).contiguous()
    dt = experiment.times.diff()
    through = type("JacfwdThroughTheStep", (IntegratedSystem,), {"step_jacobians": System.step_jacobians})
    jacfwd_model = through(model.system, model.method, model.substeps)
    variants = {}
    for label, system in (("chained (shipped)", model), ("jacfwd through the step", jacfwd_model)):
        for compiled in (False, True):
            variants[f"{label}, {'compiled' if compiled else 'eager'}"] = LocalJacobians(
                system, controller, compile=compiled
            )
    _time_variants(f"{name} plant step", variants, (x, ref, theta, dt), repeats)


def _time_variants(name: str, variants: dict, inputs: tuple, repeats: int) -> None:
    times: dict[str, list[float]] = {key: [] for key in variants}
    for jacobians in variants.values():
        jacobians.closed_loop(*inputs)  # warm-up (compiles)
    for _ in range(repeats):
        for key, jacobians in variants.items():
            start = time.perf_counter()
            jacobians.closed_loop(*inputs)
            times[key].append(time.perf_counter() - start)
    outputs = [jacobians.closed_loop(*inputs) for jacobians in variants.values()]
    difference = max((a - b).abs().max().item() for out in outputs[1:] for a, b in zip(out, outputs[0]))
    rows = inputs[0].shape[0]
    for key, values in times.items():
        print(f"{name} ({rows} rows) {key:<36} {min(values) / rows * 1e6:7.2f} µs/row")
    print(f"{name}: largest difference between the variants {difference:.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=list(problems.PROBLEMS))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread, float64")
    for name in args.systems:
        compare(name, args.repeats)
        compare_plant_step(name, args.repeats)


if __name__ == "__main__":
    main()
