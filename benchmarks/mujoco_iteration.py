"""The cost of a tuning iteration on MuJoCo against a plain rollout, and the thread pool on 8 trials.

    python -m benchmarks.mujoco_iteration [--repeats 5] [--iterations 10] [--out benchmarks/MUJOCO.md]

From the repository root, with the mujoco extra. Part 1, batch 1 on ``experiment=mujoco_arm``: a
plain rollout of the MuJoCo plant; the sensitivities' parts (``mjd_transitionFD`` chained over the
substeps at every seen sample, the controller's ``vmap(jacrev)`` Jacobians, the rest of
``propagate_sensitivities``), with the samples' step Jacobians computed on 1 thread and on every
core (they are independent given the seen states), and with forward instead of central differences
(``experiment.system.fd_centered=false``); and iterations of ``Tuner.run`` with
``optimizer=alm`` (time per iteration and the rollouts and propagations it took). Part 2: 8 trials
with masses randomised by ±20 % (one ``MjModel`` and ``MjData`` per trial), a rollout and a
propagation on 1 thread against every core. Medians of ``--repeats`` runs after a warm-up; the
ratios come from one process, one measurement after the other.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch
from torch.func import jacrev, vmap

from benchmarks.step_jacobians import median_time
from difftune_torch import LocalJacobians, build_tuner, compose, propagate_sensitivities, rollout


class CachedJacobians(LocalJacobians):
    """The local Jacobians of the first call, returned again: what is left of a propagation without them."""

    def __call__(self, x, ref, theta, dt):
        if not hasattr(self, "cached"):
            self.cached = super().__call__(x, ref, theta, dt)
        return self.cached


def problem(*overrides: str):
    # delay_margin=0: the iteration itself (the kept delay margin adds delayed rollouts of its own check)
    return build_tuner(compose("experiment=mujoco_arm", "optimizer=alm", "delay_margin=0", *overrides))


def parts(experiment, repeats: int) -> dict[str, float]:
    """Seconds of a rollout and of the sensitivities' parts at the initial gains."""
    plant, controller, reference = experiment.plant, experiment.controller, experiment.reference
    times, x0, model, loss = experiment.times, experiment.x0, experiment.model, experiment.loss
    run = rollout(plant, controller, reference, x0, times)
    states, controls = run.states[:, :-1].reshape(-1, model.state_dim), run.controls.reshape(-1, model.control_dim)
    rows = {k: v[:, :-1].reshape(-1, *v.shape[2:]) for k, v in run.reference.items()}
    theta = controller.gains_vector().expand(states.shape[0], -1)
    xs, us = states.numpy(), controls.numpy()

    def controller_jacobians():
        vmap(jacrev(controller.control_with_gains, argnums=(0, 2)))(states, rows, theta)

    cached = CachedJacobians(model, controller)

    def propagate(jacobians=None):
        propagate_sensitivities(model, controller, run.states, run.reference, times, loss, jacobians=jacobians)

    return {
        "rollout": median_time(lambda: rollout(plant, controller, reference, x0, times), repeats),
        "transition_fd": median_time(lambda: model.engine.jacobians(xs, us), repeats),
        "controller_jacobians": median_time(controller_jacobians, repeats),
        "rest_of_propagation": median_time(lambda: propagate(cached), repeats),
        "propagation": median_time(propagate, repeats),
    }


def iterations(tuner, count: int) -> dict[str, float]:
    tuner.run(1)  # the first evaluation and the checks, not an iteration's cost
    rollouts, propagations = tuner.num_rollouts, tuner.num_propagations
    start = time.perf_counter()
    tuner.run(count)
    seconds = (time.perf_counter() - start) / count
    return {
        "iteration": seconds,
        "rollouts_per_iteration": (tuner.num_rollouts - rollouts) / count,
        "propagations_per_iteration": (tuner.num_propagations - propagations) / count,
    }


def batch(workers: int, repeats: int) -> dict[str, float]:
    experiment, _ = problem("trials=8", "experiment.mujoco.mass_spread=0.2", f"experiment.system.workers={workers}")
    plant, controller, reference = experiment.plant, experiment.controller, experiment.reference
    times, x0, model, loss = experiment.times, experiment.x0, experiment.model, experiment.loss
    run = rollout(plant, controller, reference, x0, times)
    return {
        "rollout": median_time(lambda: rollout(plant, controller, reference, x0, times), repeats),
        "propagation": median_time(
            lambda: propagate_sensitivities(model, controller, run.states, run.reference, times, loss), repeats
        ),
    }


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--out", type=Path, default=None, help="also write the tables as markdown here")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    cores = os.cpu_count() or 1

    serial_experiment, serial_tuner = problem("experiment.system.workers=1")
    parallel_experiment, parallel_tuner = problem(f"experiment.system.workers={cores}")
    forward_experiment, forward_tuner = problem(
        f"experiment.system.workers={cores}", "experiment.system.fd_centered=false"
    )
    serial = parts(serial_experiment, args.repeats)
    parallel = parts(parallel_experiment, args.repeats)
    forward = parts(forward_experiment, args.repeats)
    serial.update(iterations(serial_tuner, args.iterations))
    parallel.update(iterations(parallel_tuner, args.iterations))
    forward.update(iterations(forward_tuner, args.iterations))
    samples = serial_experiment.times.shape[0] - 1
    substeps = serial_experiment.model.substeps

    lines = [
        f"- {platform.processor() or platform.machine()}, {cores} logical cores, torch {torch.__version__}, "
        f"float64, torch threads 1; load average at start {os.getloadavg()[0]:.1f} (shared machine: "
        "the ratios are measured side by side in one process)",
        f"- `experiment=mujoco_arm`: {samples} samples × {substeps} `mj_step`s, batch 1; iterations of "
        f"`optimizer=alm` (iterations 2 to {args.iterations + 1} of a run); medians of {args.repeats} after a warm-up",
        "",
        f"| part | 1 thread | {cores} threads | {cores} threads, forward differences | ÷ rollout: 1 thread | "
        f"{cores} threads | {cores} threads, forward |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, label in (
        ("rollout", "(1) plain rollout of the MuJoCo plant"),
        ("transition_fd", f"(a) `mjd_transitionFD` × {substeps} substeps, chained, at every seen sample"),
        ("controller_jacobians", "(b) controller Jacobians (`vmap(jacrev)`)"),
        ("rest_of_propagation", "(c) the propagation without (a), (b) (recursion, g, G, QR, spectral radii)"),
        ("propagation", "(a+b+c) `propagate_sensitivities`, timed whole"),
        ("iteration", "(2) one tuning iteration (`Tuner.run`, ALM)"),
    ):
        lines.append(
            f"| {label} | {ms(serial[key])} | {ms(parallel[key])} | {ms(forward[key])} | "
            f"{serial[key] / serial['rollout']:.2f} | {parallel[key] / parallel['rollout']:.2f} | "
            f"{forward[key] / forward['rollout']:.2f} |"
        )
    lines += [
        "",
        f"Rollouts per iteration: {serial['rollouts_per_iteration']:.2f}, {parallel['rollouts_per_iteration']:.2f}, "
        f"{forward['rollouts_per_iteration']:.2f}; propagations per iteration: "
        f"{serial['propagations_per_iteration']:.2f}, {parallel['propagations_per_iteration']:.2f}, "
        f"{forward['propagations_per_iteration']:.2f} (same columns). "
        f"The step itself (ALM's solve) is the remainder: "
        "(2) − rollouts × (1) − propagations × (a+b+c). Each row is timed on its own (medians), so the parts "
        "need not add up exactly on a loaded machine.",
        "",
    ]
    one, many = batch(1, args.repeats), batch(cores, args.repeats)
    lines += [
        "8 trials, masses randomised ±20 % (one `MjModel` and `MjData` per trial), same horizon:",
        "",
        f"| 8 trials | 1 thread | {cores} threads | speed-up |",
        "|---|---|---|---|",
        f"| rollout (the plant's pool steps the trials) | {ms(one['rollout'])} | {ms(many['rollout'])} | "
        f"{one['rollout'] / many['rollout']:.2f}× |",
        f"| propagation (the samples' step Jacobians) | {ms(one['propagation'])} | {ms(many['propagation'])} | "
        f"{one['propagation'] / many['propagation']:.2f}× |",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        command = "python -m benchmarks.mujoco_iteration" + (f" --out {args.out}" if args.out else "")
        args.out.write_text(f"# MuJoCo: the cost of an iteration\n\nGenerated by `{command}`.\n\n{text}\n")


if __name__ == "__main__":
    main()
