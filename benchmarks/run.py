"""Side-by-side benchmark of a DiffTune tuning iteration against its floor and its peers.

    python -m benchmarks.run            # the full run (about 20 min on 2 CPU cores), writes benchmarks/RESULTS.md
    python -m benchmarks.run --quick    # a short smoke version (short horizons, batch 1 and 10)
    python -m benchmarks.run --device cuda --batches 1 100 1000
    python -m benchmarks.run --check    # seconds: the peers give our g and G, every method runs on --device

Run from the repository root (``benchmarks`` is a package). The problems are the
presets, built through ``difftune_torch.compose`` (``benchmarks/problems.py``).

Every figure is the median wall time of ``--repeats`` runs after one warm-up
run, all measured in this one process, so the ratios compare like with like.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from difftune_torch.rollout import rollout
from difftune_torch.sensitivity import propagate_sensitivities

from . import methods, problems
from .compiled_ratios import kept_section

HERE = Path(__file__).resolve().parent

#: (label, method key, kwargs) in table order; the ratio column divides by "ours".
ROWS = [
    ("(1) rollout, preset ODE plant (floor)", "rollout", {"plant": "ode"}),
    ("(1d) rollout, discrete model", "rollout", {"plant": "discrete"}),
    ("(1c) rollout, ODE plant compile=True", "rollout", {"plant": "ode", "compile": True}),
    ("(2) ours: tuning iteration", "tuning_iteration", {}),
    ("(2s) ours: sensitivities only", "sensitivities_only", {}),
    ("(2c) ours, compile=True: tuning iteration", "tuning_iteration", {"compile": True}),
    ("(2sc) ours, compile=True: sensitivities only", "sensitivities_only", {"compile": True}),
    ("(3) per-step Jacobians in the loop", "per_step_jacobians", {}),
    ("(4) backprop through the rollout", "backprop", {}),
    ("(5) jacfwd of the whole rollout", "jacfwd", {}),
    ("(6) torchdiffeq adjoint, continuous loop", "adjoint", {}),
]
PEERS = {"per_step_jacobians", "backprop", "jacfwd", "adjoint"}


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def measure(fn, repeats, device, slow_after_s):
    """Warm-up once, then the median of ``repeats`` runs (one run only when a run takes over ``slow_after_s``)."""
    start = time.perf_counter()
    fn()
    sync(device)
    warmup = time.perf_counter() - start
    times = []
    for _ in range(1 if warmup > slow_after_s else repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "runs": len(times), "warmup_s": warmup, "all_s": times}


def bench_problem(problem, batch, args, log):
    out = {}
    for label, key, kwargs in ROWS:
        if kwargs.get("compile") and not args.compile:
            continue
        measured = problem
        scale = 1.0
        if key in PEERS and args.peer_samples and problem.num_samples > args.peer_samples:
            measured = problem.truncated(args.peer_samples)
            scale = (problem.num_samples - 1) / (measured.num_samples - 1)
        try:
            setup_start = time.perf_counter()
            fn = methods.METHOD_SETUPS[key](measured, batch, args.device, **kwargs)
            setup = time.perf_counter() - setup_start
            record = measure(fn, args.repeats, args.device, args.slow_after)
            record.update(setup_s=setup, scaled_from_samples=measured.num_samples if scale != 1.0 else None)
            if hasattr(fn, "tuner"):  # rollouts and propagations per tuning iteration (line-search trials)
                iterations = 1 + record["runs"]  # the warm-up and the timed runs
                record["rollouts_per_iteration"] = (fn.tuner.num_rollouts - 1) / iterations
                record["propagations_per_iteration"] = (fn.tuner.num_propagations - 1) / iterations
            record["median_s"] *= scale
        except Exception as error:  # a peer that does not apply is reported, not fatal
            record = {"median_s": None, "error": f"{type(error).__name__}: {error}"}
        out[label] = record
        log(
            f"  {problem.name} B={batch} {label}: {record.get('median_s')} "
            f"({record.get('runs')} runs, warm-up {record.get('warmup_s', 0):.2f}s)"
        )
    return out


def thread_study(problem, args, log):
    """Our sensitivities and the plain rollout at 1 vs 2 threads, side by side."""
    rows = {}
    short = problem.truncated(min(problem.num_samples, args.peer_samples or problem.num_samples))
    for batch in args.batches[:2]:
        for label, key in (("rollout", "rollout"), ("sensitivities (vmap jacrev/jacfwd)", "sensitivities_only")):
            for threads in (1, 2):
                torch.set_num_threads(threads)
                fn = methods.METHOD_SETUPS[key](short, batch, args.device)
                rows[f"{problem.name} B={batch} {label} threads={threads}"] = measure(
                    fn, args.repeats, args.device, args.slow_after
                )
                log(
                    f"  threads={threads} {problem.name} B={batch} {label}: "
                    f"{rows[f'{problem.name} B={batch} {label} threads={threads}']['median_s']:.4f}"
                )
    torch.set_num_threads(args.threads)
    return {"samples": short.num_samples, "rows": rows}


def compiled_equality(problem, batch, args):
    """max |states(compile=True) − states(eager)| for the ODE plant."""
    fast = methods.make_rollout(problem, batch, args.device, plant="ode", compile=True)()
    slow = methods.make_rollout(problem, batch, args.device, plant="ode")()
    return float((fast.states - slow.states).abs().max())


def device_equality(problem, batch: int, device) -> dict:
    """The preset's rollout and sensitivities on ``device`` against the CPU's, float64, same start and gains.

    Returns the device the second run's states were on, the largest |Δ state| and the largest differences
    of L, g and G, each relative to the largest CPU magnitude of that quantity.
    """
    outputs = []
    for where in ("cpu", device):
        experiment = problem.build(batch, where)
        run = rollout(experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times)
        sens = propagate_sensitivities(
            experiment.model, experiment.controller, run.states, run.reference, experiment.times, experiment.loss
        )
        ran_on = str(run.states.device)
        outputs.append([t.detach().cpu() for t in (run.states, sens.loss, sens.grad, sens.gram)])
    (states, loss, grad, gram), (states_d, loss_d, grad_d, gram_d) = outputs

    def relative(on_device, on_cpu):
        return float((on_device - on_cpu).abs().max() / on_cpu.abs().max().clamp_min(torch.finfo(on_cpu.dtype).tiny))

    return {
        "device": ran_on,
        "max_abs_state": float((states_d - states).abs().max()),
        "rel_loss": relative(loss_d, loss),
        "rel_grad": relative(grad_d, grad),
        "rel_gram": relative(gram_d, gram),
    }


def memory_probe(args):
    """Peak RSS of 100-trial quadrotor tuning (subprocess, so the figure is its own)."""
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.run",
        "--_memory-probe",
        str(args.memory_iterations),
        "--device",
        args.device,
        "--threads",
        str(args.threads),
    ]
    if args.quick:
        cmd.append("--quick")
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent)
    if result.returncode:
        return {"error": result.stderr[-2000:]}
    return json.loads(result.stdout.strip().splitlines()[-1])


def _run_memory_probe(iterations, args):
    problem = problems.quadrotor(0.5 if args.quick else 10.0)
    batch = 10 if args.quick else 100
    _, tuner = problem.tuner(batch, args.device)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss = []
    tuner.run(iterations, callback=lambda t, i: rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))
    print(
        json.dumps(
            {
                "batch": batch,
                "samples": problem.num_samples,
                "iterations": iterations,
                "peak_rss_mb_at_start": before / 1024,
                "peak_rss_mb_per_callback": [r / 1024 for r in rss],
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "cuda_peak_mb": torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else None,
            }
        )
    )


def _arguments(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short horizons, batches 1 and 10, 2 repeats")
    parser.add_argument(
        "--check",
        action="store_true",
        help="no timing: check that the peers give our g and G and that every method runs on --device",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--model-step",
        default="plant",
        choices=problems.MODEL_STEPS,
        help="the sensitivities' model step: plant (the presets' default) or system (the paper's)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (the app's default is 1)")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--systems", nargs="+", default=list(problems.PROBLEMS))
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument(
        "--slow-after", type=float, default=20.0, help="a method whose warm-up run takes longer is timed once"
    )
    parser.add_argument(
        "--peer-samples",
        type=int,
        default=None,
        help="time the peers (3)-(6) on this many samples and scale linearly to N (default: 1001; 0 = full)",
    )
    parser.add_argument(
        "--no-compile",
        dest="compile",
        action="store_false",
        help="skip the compiled rows (1c), (2c), (2sc) and the compiled LS run",
    )
    parser.add_argument(
        "--ls-iterations",
        type=int,
        default=None,
        help="iterations of the timed quadrotor LS run (default 100; --quick 5; 0 skips it)",
    )
    parser.add_argument(
        "--ls-eager",
        action="store_true",
        help="also time the eager LS run (its lower bound, 100 x (1), is reported anyway)",
    )
    parser.add_argument("--ls-max-seconds", type=float, default=300.0, help="stop a timed LS run after this long")
    parser.add_argument("--memory-iterations", type=int, default=2)
    parser.add_argument("--out", default=None, help="JSON file (default benchmarks/results.json)")
    parser.add_argument("--markdown", default=None, help="table file (default benchmarks/RESULTS.md)")
    parser.add_argument("--_memory-probe", dest="memory_probe", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.batches = args.batches or ([1, 10] if args.quick else [1, 100])
    args.repeats = args.repeats or (2 if args.quick else 3)
    if args.peer_samples is None:
        args.peer_samples = 101 if args.quick else 1001
    return args


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _bench_systems(args, durations: dict[str, float], report: dict) -> None:
    """Every method per system and batch; the device's and the compiled loop's agreement with the eager CPU's."""
    for name in args.systems:
        problem = problems.PROBLEMS[name](durations.get(name), args.model_step)
        report["results"][name] = {"samples": problem.num_samples, "batches": {}}
        for batch in args.batches:
            _log(f"{name}, N = {problem.num_samples}, batch {batch}")
            report["results"][name]["batches"][str(batch)] = bench_problem(problem, batch, args, _log)
        if torch.device(args.device).type != "cpu":
            _log(f"{name}: {args.device} against the CPU")
            report["results"][name]["device_equality"] = {
                str(b): device_equality(problem, b, args.device) for b in args.batches
            }
        if args.compile:
            report["results"][name]["compiled_max_abs_diff"] = {
                str(b): compiled_equality(problem, b, args) for b in args.batches
            }


def _ls_runs(args, quad, report: dict) -> None:
    """Timed quadrotor LS runs: the preset's RK4 plant (eager and/or compiled); compiled, also the discrete
    model the Jacobians come from (there the gradient is exact) and the RK4 plant with the Jacobians of its
    own integrator step (exact too)."""
    ls_iterations = args.ls_iterations if args.ls_iterations is not None else (5 if args.quick else 100)
    if not ls_iterations or "quadrotor" not in args.systems:
        return
    report["ls_run"] = []
    modes = ([False] if args.ls_eager or not args.compile else []) + ([True] if args.compile else [])
    runs = [(compile, "ode", "system") for compile in modes]
    if args.compile:
        runs += [(True, "discrete", "system"), (True, "ode", "plant")]
    for compile, plant, model_step in runs:
        _log(f"quadrotor LS run, {ls_iterations} iterations, compile={compile}, plant={plant}, model_step={model_step}")
        report["ls_run"].append(
            methods.ls_tuning_run(
                quad, ls_iterations, args.device, compile, args.ls_max_seconds, plant=plant, model_step=model_step
            )
        )
        _log(f"  {report['ls_run'][-1]}")


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.reshape(b.shape) - b).abs().max() / b.abs().max())


def _output_tensors(result) -> list[torch.Tensor]:
    """The tensors a method's run returns: gradients, states, sensitivities, or a tuner's gains and last loss."""
    if isinstance(result, (tuple, list)):
        return list(result)
    if hasattr(result, "history"):  # a Tuner
        return [result.controller.gains_vector(), result.history[-1].loss]
    return [getattr(result, name) for name in ("states", "grad", "gram") if hasattr(result, name)]


def self_check(args) -> list[str]:
    """The benchmark's own correctness, in seconds; the failures (none: all is well).

    (3) differentiates the model's step at every sample, as our sensitivities do, so its g and G equal
    ours; (5) differentiates the simulated RK4 loop itself, so its g and G equal ours with the plant's
    integrator as the model (``experiment.model_step=plant``). Both within 1e-12 relative, on 41
    samples. Then every method runs on ``--device`` over 21 samples with 2 trials and must leave its
    outputs there; off the CPU, the device's L, g and G must match the CPU's within the report's tolerance.
    """
    from .report import DEVICE_TOLERANCE, _device_rows

    failures = []
    for name in args.systems:
        for key, model_step in (("per_step_jacobians", "system"), ("jacfwd", "plant")):
            problem = problems.problem(name, model_step=model_step).truncated(41)
            experiment = problem.build(1, "cpu", True)
            run = rollout(
                experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times
            )
            ours = propagate_sensitivities(
                experiment.model, experiment.controller, run.states, run.reference, experiment.times, experiment.loss
            )
            grad, gram = methods.METHOD_SETUPS[key](problem, 1, "cpu")()
            errors = _relative(grad, ours.grad), _relative(gram, ours.gram)
            _log(
                f"{name} {key}: relative difference from ours (model_step={model_step}): g {errors[0]:.1e}, "
                f"G {errors[1]:.1e}"
            )
            if max(errors) > 1e-12:
                failures.append(f"{name} {key}: g and G differ from ours by {errors[0]:.1e}, {errors[1]:.1e}")
        short = problems.PROBLEMS[name]().truncated(21)
        device = torch.device(args.device)
        for key, setup in methods.METHOD_SETUPS.items():
            result = setup(short, 2, device)()
            where = sorted({str(leaf.device) for leaf in _output_tensors(result)})
            _log(f"{name} {key} on {device}: outputs on {where}")
            if where != [str(device)]:
                failures.append(f"{name} {key}: outputs on {where}, not on {device}")
        if device.type != "cpu":
            equality = device_equality(short, 2, device)
            _log(f"{name} {device} against the CPU: {equality}")
            rows = _device_rows(
                {"environment": {"device": str(device)}, "results": {name: {"device_equality": {"2": equality}}}}
            )
            _log(f"the report's row: {rows[0]}")
            worst = max(v for k, v in equality.items() if k != "device")
            if equality["device"] != str(device) or worst > DEVICE_TOLERANCE:
                failures.append(f"{name}: {device} differs from the CPU: {equality}")
    return failures


def main(argv=None):
    args = _arguments(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)
    if args.memory_probe is not None:
        return _run_memory_probe(args.memory_probe, args)
    if args.check:
        failures = self_check(args)
        for failure in failures:
            _log(f"FAILED: {failure}")
        _log("check passed" if not failures else f"check failed ({len(failures)})")
        raise SystemExit(1 if failures else 0)
    durations = {"dubins": 1.0, "quadrotor": 0.25} if args.quick else {}
    out_json = Path(args.out) if args.out else HERE / ("results_quick.json" if args.quick else "results.json")
    out_md = Path(args.markdown) if args.markdown else HERE / ("RESULTS_quick.md" if args.quick else "RESULTS.md")
    report = {
        "environment": environment(args),
        "settings": {k: v for k, v in vars(args).items() if k != "memory_probe"},
        "results": {},
    }
    started = time.perf_counter()
    _bench_systems(args, durations, report)
    quad = problems.quadrotor(durations.get("quadrotor"), args.model_step)
    _ls_runs(args, quad, report)
    _log("thread study")
    report["threads"] = thread_study(quad, args, _log)
    _log("memory probe")
    report["memory"] = memory_probe(args)
    report["total_wall_s"] = time.perf_counter() - started
    out_json.write_text(json.dumps(report, indent=1))
    from .report import render

    out_md.write_text(render(report) + kept_section(out_md))  # the compiled-ratios section stays
    _log(f"wrote {out_json} and {out_md}")


def environment(args):
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):  # not Linux, or no model line: the platform's own name
        cpu = platform.processor() or ""
    return {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {cpu}, {os.cpu_count()} logical cores",
        "threads": args.threads,
        "device": args.device,
        "cuda_available": torch.cuda.is_available(),
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "load_average_at_start": os.getloadavg(),
        "step_optimizer": methods.STEP_NAME,
    }


if __name__ == "__main__":
    main()
