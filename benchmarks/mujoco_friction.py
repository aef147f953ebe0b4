"""Dry joint friction makes the MuJoCo rollout loss rough: the sensitivities against central differences.

    python -m benchmarks.mujoco_friction [--frictionloss 0.2] [--iterations 10]

From the repository root, with the mujoco extra. The packaged arm with ``frictionloss`` on both
joints (a copy of the MJCF in a temporary directory), at the preset's initial gains or after
``--iterations`` of ALM from them: the derivative of the loss in ``k_d[0]`` from the
sensitivities against central differences of the rollout loss with steps ``h = 1e-6, 1e-4, 1e-2``
(relative to ``k_d[0]``). On the frictionless arm the same differences agree with the sensitivities;
with dry friction MuJoCo's constraint solver makes the step piecewise smooth, and the loss's
derivative depends on the step.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from difftune_torch import build_tuner, compose
from difftune_torch.mujoco.system import model_path


def derivatives(xml: str, iterations: int) -> tuple[float, list[tuple[float, float]]]:
    experiment, tuner = build_tuner(compose("experiment=mujoco_arm", "optimizer=alm", f"experiment.mujoco.xml={xml}"))
    tuner.run(iterations)
    theta = experiment.controller.gains_vector()
    index = experiment.controller.gain_names().index("k_d[0]")
    analytic = float(tuner.evaluate().sensitivities.grad[0, index])
    out = []
    for relative in (1e-6, 1e-4, 1e-2):
        h = relative * float(theta[index])
        values = []
        for sign in (1.0, -1.0):
            shifted = theta.clone()
            shifted[index] += sign * h
            experiment.controller.set_gains_vector(shifted)
            values.append(float(tuner.rollout_loss()))
        experiment.controller.set_gains_vector(theta)
        out.append((relative, (values[0] - values[1]) / (2 * h)))
    return analytic, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frictionloss", type=float, default=0.2)
    parser.add_argument("--iterations", type=int, default=0)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    source = model_path("arm.xml").read_text()
    with tempfile.TemporaryDirectory() as folder:
        rough = Path(folder) / "arm_frictionloss.xml"
        rough.write_text(source.replace('damping="0.05"', f'damping="0.05" frictionloss="{args.frictionloss}"'))
        for label, xml in (("no friction", "arm.xml"), (f"frictionloss {args.frictionloss} N m", str(rough))):
            analytic, fds = derivatives(xml, args.iterations)
            fd_text = ", ".join(f"h = {h:g} k_d: {value:+.4g}" for h, value in fds)
            where = f"after {args.iterations} ALM iterations" if args.iterations else "at the initial gains"
            print(f"{label}, {where}: dL/dk_d[0] {analytic:+.4g} (sensitivities); {fd_text}")


if __name__ == "__main__":
    main()
