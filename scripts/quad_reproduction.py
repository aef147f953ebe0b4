"""Reproduce the quadrotor study of DiffTune+ (section 5.2): every method, 100 iterations, both trajectories.

Usage::

    python scripts/quad_reproduction.py [--iterations 100] [--group paper|robust|all]
        [--json results/quad_reproduction.json] [--doc docs/quadrotor_reproduction.md]

Setting (SPEC "Quadrotor"): float64, ``Quadrotor()`` simulated by ``ODEPlant(quad, "rk4")``
(one RK4 step per 2.5 ms sample, control held), sensitivities on the discrete model
``Quadrotor.step``, geometric controller at ``k_x = 16, k_v = 5.6, k_R = 8.81, k_Ω = 2.54``
(per axis), projection ``θ ≥ 0.5``, loss ``Σ_k ‖p_k − p_d,k‖²`` over 4001 samples.

Methods that evaluate the loss once per iteration (the paper's variants: GD, GDM, LS, GN,
LM, BFGS) run *together*: every (method, trajectory) pair is one trial of a single batched
closed loop with per-trial gains, so an iteration costs one batched rollout and one batched
sensitivity propagation for all of them; each method's optimizer sees only its own trials.
The safeguarded methods (LS with backtracking, adaptive LM, damped BFGS) evaluate trial
points, so each runs through :class:`~difftune_torch.tuner.Tuner` on its own (both
trajectories as two per-trial problems of one batch).

The results are written to ``--json`` after every method/iteration block and the Markdown
report ``--doc`` is regenerated from all results found in the JSON file.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from torch import nn

from difftune_torch.controllers import GeometricController
from difftune_torch.loss import TrackingLoss
from difftune_torch.optim import (
    BFGS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    GaussNewton,
    LeastSquaresOptimizer,
    LevenbergMarquardt,
    LineSearch,
    QuadraticModel,
)
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems import Quadrotor
from difftune_torch.trajectories import Circle3D, Figure8, sample_times, stack_references
from difftune_torch.tuner import Tuner

TRAJECTORIES = {"circle": Circle3D, "figure8": Figure8}
PAPER = {  # final RMSE [m] after 100 iterations, paper table 2
    "gd": (0.197, 0.377),
    "gdm": (0.181, 0.346),
    "lm": (0.128, 0.260),
    "ls_paper": (0.119, 0.291),
    "ls": (0.119, 0.291),
}
LOWER = 0.5

#: The paper's variants: one loss evaluation per iteration.
PAPER_METHODS = {
    "gd": ("GD, lr 1e-3", lambda groups: torch.optim.SGD(groups, lr=1e-3)),
    "gdm": ("GDM, lr 1e-3, momentum 0.5", lambda groups: torch.optim.SGD(groups, lr=1e-3, momentum=0.5)),
    "ls_paper": ("LS unchecked (`ls_paper`, the paper)", lambda groups: LineSearch(groups, safeguard=False)),
    "gn": ("GN", lambda groups: GaussNewton(groups)),
    "lm": ("LM, damping 20", lambda groups: LevenbergMarquardt(groups, damping=20.0)),
    "bfgs": ("BFGS (paper: stops on sᵀy ≤ 0)", lambda groups: BFGS(groups)),
}
#: The robust, hyperparameter-free variants: they evaluate trial points.
ROBUST_METHODS = {
    "ls": ("LS safeguarded (`ls`)", lambda groups: LineSearch(groups, safeguard=True)),
    "alm": ("adaptive LM (`alm`)", lambda groups: AdaptiveLevenbergMarquardt(groups)),
    "dbfgs": ("damped BFGS (`dbfgs`)", lambda groups: DampedBFGS(groups)),
}


def setting():
    quad = Quadrotor()
    times = sample_times(10.0, 0.0025)
    refs = {name: cls()(times) for name, cls in TRAJECTORIES.items()}
    loss = TrackingLoss([1.0, 1.0, 1.0] + [0.0] * 15)
    return quad, times, refs, loss, Quadrotor.hover_state(), ODEPlant(quad, "rk4")


def _record(method, label, names, initial, rmse_hist, loss_hist, gains, status, wall, evaluations):
    out = {}
    for j, traj in enumerate(TRAJECTORIES):
        out[traj] = {
            "method": method,
            "label": label,
            "initial_rmse": rmse_hist[0][j],
            "final_rmse": rmse_hist[-1][j],
            "rmse_history": [r[j] for r in rmse_hist],
            "loss_history": [l[j] for l in loss_hist],
            "initial_gains": dict(zip(names, initial[j])),
            "gains": dict(zip(names, gains[j])),
            "max_gain_ratio": max(g / g0 for g, g0 in zip(gains[j], initial[j])),
            "status": status[j],
            "iterations": len(rmse_hist) - 1,
            "rollouts": evaluations,
            "wall_time_s": wall,
        }
    return out


def run_paper_methods(methods, iterations, save):
    """All one-evaluation methods in one batched closed loop (trial = method × trajectory)."""
    quad, times, refs, loss, x0, plant = setting()
    T = len(refs)
    M = len(methods)
    controller = GeometricController.for_system(quad).batch_gains(M * T)
    reference = stack_references([refs[traj] for _ in methods for traj in refs])
    names = controller.gain_names()
    specs = controller.gain_specs
    theta0 = GeometricController.for_system(quad).gains_vector()
    params, optimizers = [], []
    for key in methods:
        p = {s.name: nn.Parameter(getattr(controller, s.name).detach()[:T].clone()) for s in specs}
        groups = [{"params": [p[s.name]], "lower": LOWER, "upper": math.inf} for s in specs]
        params.append(p)
        optimizers.append(PAPER_METHODS[key][1](groups))

    def thetas():
        return torch.cat([torch.cat([p[s.name].detach().reshape(T, -1) for s in specs], -1) for p in params])

    stopped = torch.zeros(M * T, dtype=torch.bool)
    status = ["max_iterations"] * (M * T)
    last_good = thetas()
    rmse_hist, loss_hist = [], []
    last_rmse = last_loss = None
    started = time.perf_counter()
    for it in range(iterations + 1):
        theta = thetas()
        theta = torch.where(stopped[:, None], last_good, theta)
        controller.set_gains_vector(theta)
        run = rollout(plant, controller, reference, x0, times)
        sens = propagate_sensitivities(quad, controller, run.states, reference, times, loss)
        bad = sens.diverged & ~stopped
        for i in torch.nonzero(bad).flatten().tolist():
            status[i] = f"diverged at iteration {it} (step undone, stopped)"
        stopped |= bad
        rmse = torch.where(stopped, last_rmse, sens.rmse) if last_rmse is not None else sens.rmse
        lossv = torch.where(stopped, last_loss, sens.loss) if last_loss is not None else sens.loss
        theta = torch.where(stopped[:, None], last_good, theta)
        last_good, last_rmse, last_loss = theta, rmse, lossv
        rmse_hist.append(rmse.tolist())
        loss_hist.append(lossv.tolist())
        print(f"iteration {it}: " + " ".join(
            f"{key}/{traj}={rmse[m * T + j]:.4f}" for m, key in enumerate(methods) for j, traj in enumerate(refs)
        ), flush=True)
        if it == iterations:
            break
        grad = torch.where(stopped[:, None], torch.zeros_like(sens.grad), sens.grad)
        gram = torch.where(stopped[:, None, None], torch.zeros_like(sens.gram), sens.gram)
        for m, (p, opt) in enumerate(zip(params, optimizers)):
            sl = slice(m * T, (m + 1) * T)
            with torch.no_grad():  # stopped trials restart from their last good gains
                for s, piece in controller.unflatten_gains(last_good[sl]).items():
                    p[s].copy_(piece)
            if isinstance(opt, LeastSquaresOptimizer):
                calls = []
                model = QuadraticModel(lossv[sl].clone(), grad[sl].clone(), gram[sl].clone())

                def closure(model=model, calls=calls):
                    calls.append(1)
                    if len(calls) > 1:
                        raise RuntimeError("a one-evaluation method asked for a trial evaluation")
                    return model

                opt.step(closure)
            else:
                for s, g in controller.unflatten_gains(grad[sl]).items():
                    p[s].grad = g.clone()
                opt.step()
                opt.zero_grad(set_to_none=True)
                with torch.no_grad():
                    for s in specs:
                        p[s.name].clamp_(min=LOWER)
        if (it + 1) % 10 == 0 or it + 1 == iterations:
            _save_partial(methods, names, theta0, rmse_hist, loss_hist, last_good, status, started, save)
    _save_partial(methods, names, theta0, rmse_hist, loss_hist, last_good, status, started, save)


def _save_partial(methods, names, theta0, rmse_hist, loss_hist, gains, status, started, save):
    T = len(TRAJECTORIES)
    wall = time.perf_counter() - started
    for m, key in enumerate(methods):
        sl = slice(m * T, (m + 1) * T)
        save(key, _record(
            key, PAPER_METHODS[key][0], names, [theta0.tolist()] * T,
            [r[sl] for r in rmse_hist], [l[sl] for l in loss_hist], gains[sl].tolist(), status[sl],
            wall, f"shared batched rollouts ({len(rmse_hist)} for all {len(methods)} methods)",
        ))


def run_robust_method(key, iterations, save):
    quad, times, refs, loss, x0, plant = setting()
    T = len(refs)
    controller = GeometricController.for_system(quad).batch_gains(T)
    reference = stack_references(list(refs.values()))
    optimizer = ROBUST_METHODS[key][1](controller.gain_param_groups())
    tuner = Tuner(quad, controller, reference, times, x0, loss, optimizer, plant=plant)
    started = time.perf_counter()

    def record(result, status, wall):
        save(key, _record(
            key, ROBUST_METHODS[key][0], result.gain_names, result.initial_gains.tolist(),
            result.rmse_history.tolist(), result.loss_history.tolist(), result.final_gains.tolist(),
            [status] * T, wall, tuner.num_rollouts,
        ))

    def progress(tuner, it):
        rmse = tuner.history[-1].rmse
        print(f"{key} iteration {it}: " + " ".join(f"{t}={r:.4f}" for t, r in zip(refs, rmse.tolist())), flush=True)
        if it and it % 10 == 0:
            record(tuner.result(), "running", time.perf_counter() - started)

    result = tuner.run(iterations, callback=progress)
    record(result, result.status, result.wall_time_s)


NOTES = """## Notes on the setting (measured in float64 on the 2-core CPU box, shared with other jobs)

- **Which plant the paper's numbers come from.** At the initial gains the ODE plant
  (`ODEPlant(quad, "rk4")`, torchdiffeq's fixed-step RK4, one step per 2.5 ms sample, control held)
  gives an RMSE of 0.28192 m on the circle and 0.57564 m on the figure 8 (paper 0.282 / 0.576); the
  discrete model of the sensitivities (Euler on p, v, Ω, `R exp(dt Ω^)`) used as the plant gives
  0.28330 / 0.57662. Both are within 2 %, the ODE plant matches to the quoted digits, so it is the
  plant here (as for the Dubins car), and GD then lands on 0.1969 m, the paper's 0.197.
- **R on SO(3).** `‖RᵀR − I‖` over the 10 s at the initial gains: ODE plant RK4, 1 substep,
  1.8e-12 (circle) / 7.1e-10 (figure 8); 2 substeps 1.2e-13 / 3.1e-11; the discrete model stays at
  round-off (2e-14). At large tuned gains (fast attitude loop) RK4 drifts more: 4.7e-9 (circle) and
  4.9e-7 (figure 8) at the LS-tuned gains, 7.2e-8 (circle) at the BFGS-tuned gains, 2.6e-8 (figure 8,
  LS gains) even with 2 substeps. `SO3ProjectedPlant(ODEPlant(quad, "rk4"))`
  (`difftune_torch.systems.quadrotor`) re-orthonormalises R after every sample with one
  Newton–Schulz step and keeps the drift at 8e-16 for ~8 % more rollout time, with the same RMSE to
  6 digits (0.107700 at the LS figure-8 gains). A Baumgarte term `−(k/2) R (RᵀR − I)` in `Ṙ` was
  tried and made the drift worse at this step size. The runs above used the plain RK4 plant (the
  drift's effect on the RMSE is below 1e-6).
- **Gradient check.** At the initial gains, N = 4001, the sensitivity gradient against a 4th-order
  central difference (h = 1e-4 |θ|) of the loss of the discrete-model rollout, along 3 random unit
  directions and the k_Ω[0] axis: relative errors 4e-12 … 6e-11 (circle), 1e-11 … 3e-11 (figure 8).
- **GD through `Tuner`** (`torch.optim.SGD(controller.parameters(), lr=1e-3)`, 100 iterations, circle):
  0.196862 m, the same as the batched run; final gains k_x = (16.07, 17.10, 16.01),
  k_v = (5.76, 7.63, 5.62), k_R = (9.43, 8.99, 8.81), k_Ω = (0.50, 1.86, 2.54); the paper's
  table A.1 (noisy system) has k_x = (16.07, 16.74, 16.01), k_v = (5.78, 8.12, 5.61), k_R[0] = 9.49.
- **Where we differ from the paper.** GN's first step blows the circle loop up (the step is undone
  and GN stops there), the paper reports large gains but a low loss; the paper's BFGS stops within
  3 iterations on negative curvature, here sᵀy stayed positive for 100 iterations; LS (no
  safeguard) ends far below the paper's value (0.054 vs 0.119 m, 0.108 vs 0.291 m) with gains
  7–10× their initial values.
- **Safeguarded methods** (`ls`, `alm`, `dbfgs`) ran for the full 100 iterations after the
  optimizers' bound fix (a component on a bound that the second-order step pushed outward used to
  zero the whole step: adaptive LM then sat at 0.4614 m on the figure 8 from iteration 2 on). The
  adaptive LM now reaches the lowest RMSE of all methods on both trajectories, but with gains far
  from their initial values (see max θ/θ₀): the loss has no control penalty and Θ no upper bound, so
  higher gains always track better on a perfect model. Bound Θ from above or add λ‖u‖² to keep the
  gains in a range a real vehicle tolerates.
- **Cost.** One plain rollout (N = 4001, circle, `torch.set_num_threads(1)`, box under load 3–7):
  discrete model 4.0 s, ODE RK4 plant 6.3 s at B = 1; 6.7 s / 8.9 s for B = 100 trials
  (dispatch-bound: 100 trials cost 1.4× one). `propagate_sensitivities`: 0.43 s at B = 1
  (a tuning iteration ≈ 1.07× a plain rollout), 34 s at B = 100 (≈ 4.9×): the per-sample
  `vmap(jacrev)` of the controller and of the step is compute-bound, linear in B·N (≈ 45 % controller,
  55 % step at B = 100; the recurrence itself is negligible). Two threads did not help on this
  2-core shared box: the same N = 401 runs took 1.7 s / 1.2 s (rollout / sensitivities) against
  1.6 s / 0.18 s with one thread, and the B = 1, N = 4001 two-thread measurement did not finish in
  15 minutes under the load (thread oversubscription).
"""


def write_doc(results: dict, path: Path, iterations: int) -> None:
    order = [k for k in (*PAPER_METHODS, *ROBUST_METHODS) if k in results]
    lines = [
        "# Quadrotor reproduction (paper section 5.2)",
        "",
        "Produced by `python scripts/quad_reproduction.py` (see its docstring). Setting: float64; plant",
        "`ODEPlant(Quadrotor(), \"rk4\")` (one RK4 step per 2.5 ms sample, control held); sensitivities on",
        "the discrete model (Euler on p, v, Ω; `R_{k+1} = R_k exp(dt Ω_k^)`); geometric controller at",
        "`k_x = 16, k_v = 5.6, k_R = 8.81, k_Ω = 2.54` per axis, projection `θ ≥ 0.5`; loss",
        "`Σ_k ‖p_k − p_d,k‖²` over the 4001 samples of t = 0..10 s; RMSE = sqrt(loss / 4001).",
        f"Every method ran {iterations} iterations (or fewer where its row says so) from the same initial gains.",
        "",
        "The paper's one-evaluation variants (GD, GDM, LS, GN, LM, BFGS) ran together as the trials of one",
        "batched closed loop (per-trial gains), each method's optimizer seeing only its own trials; the",
        "safeguarded methods, which evaluate trial points, ran on their own through `Tuner`.",
        "",
        "`ratio` is our final RMSE over the paper's; `max θ/θ₀` is the largest final gain over its initial value.",
        "",
        "| method | circle RMSE | paper | ratio | max θ/θ₀ | figure 8 RMSE | paper | ratio | max θ/θ₀ | status |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in order:
        res = results[key]
        cells = [res["circle"]["label"]]
        for j, traj in enumerate(TRAJECTORIES):
            r = res[traj]
            paper = PAPER.get(key.replace("_safe", ""), (None, None))[j] if key in PAPER else None
            ratio = f"{r['final_rmse'] / paper:.2f}" if paper else "–"
            cells += [f"{r['final_rmse']:.4f}", f"{paper:.3f}" if paper else "–", ratio, f"{r['max_gain_ratio']:.2f}"]
        statuses = {res[t]["status"] for t in TRAJECTORIES}
        done = {res[t]["iterations"] for t in TRAJECTORIES}
        note = "" if done == {iterations} else f" after {min(done)} iterations"
        cells.append("; ".join(sorted(statuses)) + note)
        lines.append("| " + " | ".join(cells) + " |")
    initial = {t: next(iter(results.values()))[t]["initial_rmse"] for t in TRAJECTORIES}
    lines += [
        "",
        f"Initial RMSE: circle {initial['circle']:.4f} m (paper 0.282), figure 8 {initial['figure8']:.4f} m (paper 0.576).",
        "",
        "## Final gains",
        "",
        "| method | trajectory | k_x | k_v | k_R | k_Ω |",
        "|---|---|---|---|---|---|",
    ]
    for key in order:
        for traj in TRAJECTORIES:
            g = list(results[key][traj]["gains"].values())
            groups = [", ".join(f"{v:.2f}" for v in g[i : i + 3]) for i in range(0, 12, 3)]
            lines.append(f"| {key} | {traj} | " + " | ".join(groups) + " |")
    lines += ["", "## Wall time", ""]
    for key in order:
        r = results[key]["circle"]
        how = r["rollouts"] if isinstance(r["rollouts"], str) else "through Tuner, both trajectories as one batch of 2"
        lines.append(f"- {key}: {r['wall_time_s']:.0f} s ({how})")
    lines += ["", NOTES]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--group", choices=["paper", "robust", "all"], default="all")
    parser.add_argument("--methods", default=None, help="comma-separated subset of the group's methods")
    parser.add_argument("--json", type=Path, default=Path("results/quad_reproduction.json"))
    parser.add_argument("--doc", type=Path, default=Path("docs/quadrotor_reproduction.md"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--render", type=Path, nargs="+", default=None,
                        help="only merge these result files and write --doc (no runs)")
    args = parser.parse_args()
    if args.render:
        merged = {}
        for path in args.render:
            merged.update(json.loads(path.read_text()))
        write_doc(merged, args.doc, args.iterations)
        return
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)

    def save(key, record):
        results = json.loads(args.json.read_text()) if args.json.exists() else {}
        results[key] = record
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
        write_doc(results, args.doc, args.iterations)

    wanted = set(args.methods.split(",")) if args.methods else None
    if args.group in ("paper", "all"):
        methods = [k for k in PAPER_METHODS if wanted is None or k in wanted]
        if methods:
            run_paper_methods(methods, args.iterations, save)
    if args.group in ("robust", "all"):
        for key in ROBUST_METHODS:
            if wanted is None or key in wanted:
                run_robust_method(key, args.iterations, save)


if __name__ == "__main__":
    main()
