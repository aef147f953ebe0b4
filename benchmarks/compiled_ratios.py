"""Compiled tuning iteration ÷ compiled rollout, per system, model step and batch, and the recursion's floor.

    python -m benchmarks.compiled_ratios        # both systems, model steps plant and system, batch 1 and 100
    python -m benchmarks.compiled_ratios --systems dubins --batches 1 --repeats 3 --no-write   # a quick look

Run from the repository root with ``OMP_NUM_THREADS=1``. Every figure is the median of
``--repeats`` runs after one warm-up run (which includes the compilation), measured in this one
process with the baseline rollout of the same problem timed in the same loop (the rollout and
the iteration alternate), so the ratios compare like with like on a shared machine.

Per system, model step (``plant``: the presets' default, the plant's own RK4 step through
:class:`~difftune_torch.systems.IntegratedSystem`; ``system``: the paper's discrete step) and batch:

* (1c) the compiled rollout (``compile=true``, the preset's ODE plant);
* (2c) one compiled tuning iteration (``optimizer=ls``), with the rollouts and propagations it
  took per iteration (a line search's trial point is a rollout of its own);
* (2sc) the compiled sensitivities alone, and their parts: the local Jacobians with ``A`` and ``F``
  (:meth:`LocalJacobians.closed_loop`), the recursion, the model-trust diagnostic's eigenvalues
  (``_add_spectral_radii``) and the rows of ``g``, ``G`` and the QR (``_add_chunk``);
* the recursion's floor: ``S_{k+1} = A_k S_k + F_k`` costs ``B (N−1) n² p`` multiply-adds and moves at
  least ``8 B (N−1) (n² + 2 n p)`` bytes (``A`` and ``F`` read, ``S`` written); the floor is the larger
  of the two over this machine's one-thread ``dgemm`` rate and copy bandwidth, both measured here.

``--write`` (the default) puts the table into ``benchmarks/RESULTS.md`` between its markers
(``python -m benchmarks.run`` keeps that section when it rewrites the file) and the numbers into
``benchmarks/compiled_ratios.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from difftune_torch import sensitivity

from . import methods, problems

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- compiled-ratios: begin -->", "<!-- compiled-ratios: end -->"
#: The parts of the sensitivities timed apart: (label, module attribute).
PARTS = (
    ("recursion", "_recursion"),
    ("eigenvalues", "_add_spectral_radii"),
    ("g, G, QR rows", "_add_chunk"),
)


def machine_rates(repeats: int = 5) -> dict[str, float]:
    """One thread's ``dgemm`` rate (FLOP/s, 1024² matrices) and copy bandwidth (bytes/s, 64 MiB read + written)."""
    a = torch.randn(1024, 1024, dtype=torch.float64)
    b = torch.randn(1024, 1024, dtype=torch.float64)
    big = torch.empty(8 * 2**20, dtype=torch.float64).uniform_()
    out = torch.empty_like(big)
    gemm, copy = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        gemm.append(time.perf_counter() - start)
        start = time.perf_counter()
        out.copy_(big)
        copy.append(time.perf_counter() - start)
    return {"flops": 2 * 1024**3 / min(gemm), "bytes_per_s": 2 * big.numel() * 8 / min(copy)}


class PartTimer:
    """Adds up the wall time spent in the sensitivities' parts while installed."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self._originals: dict[str, object] = {}

    def __enter__(self) -> PartTimer:
        for label, name in PARTS:
            self._originals[name] = original = getattr(sensitivity, name)
            setattr(sensitivity, name, self._timed(label, original))
        original_call = self._originals["closed_loop"] = sensitivity.LocalJacobians.closed_loop
        sensitivity.LocalJacobians.closed_loop = self._timed("Jacobians, A, F", original_call)
        return self

    def __exit__(self, *exc) -> None:
        for _, name in PARTS:
            setattr(sensitivity, name, self._originals[name])
        sensitivity.LocalJacobians.closed_loop = self._originals["closed_loop"]

    def _timed(self, label, function):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start

        return timed


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure_case(name: str, model_step: str, batch: int, repeats: int, rates: dict) -> dict:
    problem = problems.problem(name, model_step=model_step)
    rollout = methods.make_rollout(problem, batch, "cpu", plant="ode", compile=True)
    iteration = methods.make_tuning_iteration(problem, batch, "cpu", compile=True)
    sensitivities = methods.make_sensitivities_only(problem, batch, "cpu", compile=True)
    warmup = {"rollout_s": _timed(rollout), "iteration_s": _timed(iteration), "sensitivities_s": _timed(sensitivities)}
    tuner = iteration.tuner
    rollouts_before, propagations_before = tuner.num_rollouts, tuner.num_propagations
    times = collections.defaultdict(list)
    parts = PartTimer()
    for _ in range(repeats):
        times["rollout"].append(_timed(rollout))
        times["iteration"].append(_timed(iteration))
        with parts:
            times["sensitivities"].append(_timed(sensitivities))
    median = {key: statistics.median(values) for key, values in times.items()}
    experiment = problem.build(1, "cpu")
    n, p = experiment.model.state_dim, experiment.controller.num_gains
    rows = batch * (problem.num_samples - 1)
    flops, traffic = 2 * rows * n * n * p, 8 * rows * (n * n + 2 * n * p)
    floor = max(flops / rates["flops"], traffic / rates["bytes_per_s"])
    recursion = parts.seconds["recursion"] / repeats
    return {
        "system": name,
        "model_step": model_step,
        "batch": batch,
        "samples": problem.num_samples,
        "median_s": median,
        "all_s": dict(times),
        "warmup_s": warmup,
        "rollouts_per_iteration": (tuner.num_rollouts - rollouts_before) / repeats,
        "propagations_per_iteration": (tuner.num_propagations - propagations_before) / repeats,
        "parts_s": {label: seconds / repeats for label, seconds in parts.seconds.items()},
        "iteration_over_rollout": median["iteration"] / median["rollout"],
        "recursion_flops": flops,
        "recursion_bytes": traffic,
        "recursion_floor_s": floor,
        "recursion_over_floor": recursion / floor,
    }


def _fmt(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms" if seconds < 1 else f"{seconds:.2f} s"


def render(report: dict) -> str:
    """The markdown section (between the markers) of ``report``."""
    rates, env = report["rates"], report["environment"]
    target = {1: 2.0, 100: 2.5}
    lines = [
        BEGIN,
        "## Compiled iteration ÷ compiled rollout, with the recursion's floor",
        "",
        f"Generated by `{report['command']}`; raw numbers in `compiled_ratios.json`. "
        f"{env['torch']}, 1 thread, float64, load average at start {env['load']}. Medians of "
        f"{report['repeats']} runs after one warm-up run (which compiles); the rollout and the iteration "
        "alternate in one loop. `plant` is the presets' default model step (the plant's RK4 step), "
        "`system` the paper's discrete step. The iteration is `optimizer=ls`: its rollouts and propagations "
        "per iteration are counted (a line-search trial point is a rollout of its own).",
        "",
        f"Floor of the recursion: this machine's one-thread dgemm {rates['flops'] / 1e9:.1f} GFLOP/s and copy "
        f"bandwidth {rates['bytes_per_s'] / 1e9:.1f} GB/s against `2 B (N−1) n² p` FLOP and "
        "`8 B (N−1) (n² + 2np)` bytes.",
        "",
        "| system | model step | B | (1c) rollout | (2c) iteration | rollouts / propagations per it. "
        "| (2c) ÷ (1c) | target | (2sc) sensitivities | Jacobians, A, F | recursion | eigenvalues | g, G, QR "
        "| recursion floor | recursion ÷ floor |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for case in report["cases"]:
        m, parts = case["median_s"], case["parts_s"]
        goal = target.get(case["batch"])
        status = "n/a" if goal is None else ("met" if case["iteration_over_rollout"] <= goal else "**missed**")
        lines.append(
            f"| {case['system']} (N = {case['samples']}) | {case['model_step']} | {case['batch']} "
            f"| {_fmt(m['rollout'])} | {_fmt(m['iteration'])} "
            f"| {case['rollouts_per_iteration']:.2f} / {case['propagations_per_iteration']:.2f} "
            f"| {case['iteration_over_rollout']:.2f} | ≤ {goal} {status} | {_fmt(m['sensitivities'])} "
            f"| {_fmt(parts.get('Jacobians, A, F', 0.0))} | {_fmt(parts.get('recursion', 0.0))} "
            f"| {_fmt(parts.get('eigenvalues', 0.0))} | {_fmt(parts.get('g, G, QR rows', 0.0))} "
            f"| {_fmt(case['recursion_floor_s'])} | {case['recursion_over_floor']:.1f} |"
        )
    lines += ["", f"Total wall time: {report['total_wall_s']:.0f} s.", END]
    return "\n".join(lines) + "\n"


def write_section(markdown: Path, section: str) -> None:
    """Replace the section between the markers in ``markdown`` (append it where there is none)."""
    text = markdown.read_text() if markdown.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section
    markdown.write_text(text)


def kept_section(markdown: Path) -> str:
    """The section between the markers of ``markdown`` ("" without one): what a rewrite of the file keeps."""
    text = markdown.read_text() if markdown.exists() else ""
    if BEGIN not in text or END not in text:
        return ""
    return BEGIN + text.split(BEGIN, 1)[1].split(END, 1)[0] + END + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=list(problems.PROBLEMS))
    parser.add_argument("--model-steps", nargs="+", default=["plant", "system"], choices=["plant", "system"])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 100])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", dest="write", action="store_false", help="leave RESULTS.md as it is")
    parser.add_argument("--out", default=str(HERE / "compiled_ratios.json"), help="the JSON of this run")
    parser.add_argument(
        "--render",
        nargs="+",
        default=None,
        metavar="JSON",
        help="measure nothing: put the cases of these runs' JSON files (in order) into RESULTS.md",
    )
    args = parser.parse_args(argv)
    if args.render:
        reports = [json.loads(Path(path).read_text()) for path in args.render]
        merged = {**reports[0], "cases": [case for report in reports for case in report["cases"]]}
        merged["command"] = " ; ".join(report["command"] for report in reports)
        merged["total_wall_s"] = sum(report["total_wall_s"] for report in reports)
        write_section(HERE / "RESULTS.md", render(merged))
        return
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    started = time.perf_counter()
    report = {
        "command": " ".join(
            ["OMP_NUM_THREADS=1 python -m benchmarks.compiled_ratios", *(sys.argv[1:] if argv is None else argv)]
        ),
        "environment": {"torch": f"torch {torch.__version__}", "load": ", ".join(f"{x:.1f}" for x in os.getloadavg())},
        "repeats": args.repeats,
        "rates": machine_rates(),
        "cases": [],
    }
    for name in args.systems:
        for model_step in args.model_steps:
            for batch in args.batches:
                case = measure_case(name, model_step, batch, args.repeats, report["rates"])
                report["cases"].append(case)
                print(json.dumps({k: v for k, v in case.items() if k != "all_s"}), flush=True)
    report["total_wall_s"] = time.perf_counter() - started
    section = render(report)
    print(section)
    Path(args.out).write_text(json.dumps(report, indent=1))
    if args.write:
        write_section(HERE / "RESULTS.md", section)


if __name__ == "__main__":
    main()
