r"""Least-squares benchmark: difftune_torch.optim against scipy.optimize.least_squares and torch.optim.LBFGS.

Problem sets
------------
The problems are defined in :mod:`difftune_torch.optim.problem_sets`:

* **NIST StRD nonlinear regression**: data, both NIST starting points, certified
  parameters and certified residual sum of squares (RSS), shipped as package
  data.  A problem is stored only when the RSS at the certified parameters and
  scipy's fitted RSS both match the certified RSS to 10 significant digits
  (``tests/optim/test_problem_sets.py``).
* **Moré–Garbow–Hillstrom** (J. J. Moré, B. S. Garbow, K. E. Hillstrom, "Testing
  unconstrained optimization software", ACM TOMS 7(1), 1981): residuals defined
  by formulas, the standard starting point, and the known minimum of ``‖r‖²``.

Every problem is posed as ``min ‖r(x)‖²`` in float64 with the exact (autograd)
Jacobian, which scipy receives too.

Solved
------
A run *solves* a problem when its final RSS ``F`` satisfies
``F ≤ F*·(1 + 1e-6)`` for a known minimum ``F* > 0``, or ``F ≤ 1e-10`` when
``F* = 0`` (:func:`is_solved`).  A run that ends at another local minimum, or
that stops early, is not solved.

Counting
--------
``nfev`` is the number of residual evaluations and ``njev`` the number of
Jacobian evaluations until the method stopped.  For our optimizers both are
counted by the closure (a ``ModelClosure``: its ``loss()`` evaluates the residual
only, its ``model()`` lets the optimizer differentiate it); for scipy they are
scipy's own ``nfev``/``njev``; for LBFGS every closure call is one residual
and one gradient (a vector-Jacobian product, counted under ``njev``).
``nfev_to_solve`` is the count at which the RSS first met the solved test.
Every method gets the same budget of residual evaluations, ``100·(n+1)``
(``--budget-factor``); our optimizers stop earlier when a step reports
``converged``/``stalled`` (or the decision ``converged``).  They check the
budget between steps, so the trials of the last step may go past it; a case
counts as solved only if the RSS met the test within the budget.  Wall times are
medians over ``--repeats`` timed runs after one untimed warm-up run.

Run
---
``python -m benchmarks.least_squares`` (full) or ``--quick`` (NIST higher
difficulty and a few MGH problems, one timed run, no large-p fit).  Writes
``benchmarks/least_squares.json`` and ``benchmarks/LEAST_SQUARES.md``
unless ``--out``/``--markdown`` say otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares
from torch import Tensor

import difftune_torch.optim as dto
from difftune_torch.optim.problem_sets import NIST_HIGHER, Problem, is_solved, mgh_problems, nist_problems

DT = torch.float64
HERE = Path(__file__).resolve().parent


# ============================================================== methods
@dataclass
class RunResult:
    method: str
    case: str
    family: str
    n: int
    m: int
    f_min: float
    f_final: float
    solved: bool
    nfev: int
    njev: int
    nfev_to_solve: int | None
    stop: str  #: why the run ended
    times: list[float] = field(default_factory=list)

    @property
    def time(self) -> float:
        return statistics.median(self.times) if self.times else math.nan


class _Counter:
    """Counts residual and Jacobian evaluations and remembers when the RSS first met the solved test."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.nfev = 0
        self.njev = 0
        self.to_solve: int | None = None

    def saw(self, rss: float) -> None:
        if self.to_solve is None and is_solved(rss, self.problem.f_min):
            self.to_solve = self.nfev


def _ours(cls: type, **options) -> Callable[[list[Tensor]], dto.LeastSquaresOptimizer]:
    return lambda params: cls(params, **options)


#: our optimizers, with their default options unless named
OURS: dict[str, Callable[[list[Tensor]], torch.optim.Optimizer]] = {
    "LineSearch": _ours(dto.LineSearch),
    "GaussNewton": _ours(dto.GaussNewton),
    "LevenbergMarquardt": _ours(dto.LevenbergMarquardt),
    "AdaptiveLevenbergMarquardt": _ours(dto.AdaptiveLevenbergMarquardt),
    "BFGS": _ours(dto.BFGS),
    "DampedBFGS": _ours(dto.DampedBFGS),
}
REFERENCE = ("scipy lm", "scipy trf", "torch LBFGS")


def _budget(problem: Problem, factor: int) -> int:
    return factor * (problem.n + 1)


def run_ours(problem: Problem, make: Callable, budget: int) -> tuple[float, _Counter, str]:
    """Our optimizer on ``problem`` with a memoising residual closure.

    The closure (a :class:`~difftune_torch.optim.ModelClosure`) evaluates the residual (with its graph)
    only when the parameters have new values, so the residual of an accepted trial point serves the next
    step's Jacobian, as in MINPACK; ``nfev`` counts the residual evaluations actually made, ``njev`` the
    ``model()`` calls (where the optimizer differentiates the residual); ``loss()`` (trial points) reads
    the loss only.
    """
    x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
    opt = make([x])
    count = _Counter(problem)
    res = problem.residual
    cache: dict[str, Tensor] = {}

    def residual() -> Tensor:
        if "x" not in cache or not torch.equal(cache["x"], x.detach()):
            count.nfev += 1
            r = res(x)
            cache["x"], cache["r"] = x.detach().clone(), r
            count.saw(float((r.detach() ** 2).sum()))
        return cache["r"]

    class Memoised(dto.ModelClosure):
        def model(self) -> Tensor:
            count.njev += 1
            return residual()

        def loss(self) -> Tensor:
            return (residual().detach() ** 2).sum()

    closure = Memoised()
    stop = "budget"
    for _ in range(budget):
        try:
            opt.step(closure)
        except (dto.NonFiniteLossError, RuntimeError, ValueError) as exc:
            stop = f"error: {type(exc).__name__}"
            break
        info = opt.last_step_info()
        status = getattr(info, "status", None)
        if status in ("converged", "stalled"):
            stop = f"{status} ({getattr(info, 'stop_test', None)})"
            break
        if info.decision == "converged":
            stop = "converged"
            break
        if count.nfev >= budget:
            break
    with torch.no_grad():
        f = float((res(x) ** 2).sum())
    return f, count, stop


def _numpy_fun(problem: Problem, count: _Counter):
    res = problem.residual

    def fun(v: np.ndarray) -> np.ndarray:
        count.nfev += 1
        with torch.no_grad():
            r = res(torch.from_numpy(np.array(v, dtype=np.float64))).numpy()
        count.saw(float(np.dot(r, r)) if np.all(np.isfinite(r)) else math.inf)
        return r

    def jac(v: np.ndarray) -> np.ndarray:
        count.njev += 1
        return torch.func.jacrev(res)(torch.from_numpy(np.array(v, dtype=np.float64))).numpy()

    return fun, jac


def run_scipy(problem: Problem, method: str, budget: int) -> tuple[float, _Counter, str]:
    count = _Counter(problem)
    fun, jac = _numpy_fun(problem, count)
    try:
        out = least_squares(fun, np.array(problem.x0), jac=jac, method=method, max_nfev=budget)
        f = float(np.dot(out.fun, out.fun))
        stop = {-1: "error", 0: "budget", 1: "gtol", 2: "ftol", 3: "xtol", 4: "ftol+xtol"}.get(out.status, "?")
    except (ValueError, np.linalg.LinAlgError) as exc:
        f, stop = math.inf, f"error: {type(exc).__name__}"
    return f, count, stop


def run_lbfgs(problem: Problem, budget: int) -> tuple[float, _Counter, str]:
    x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=budget, max_eval=budget, line_search_fn="strong_wolfe")
    count = _Counter(problem)
    res = problem.residual

    def closure():
        count.nfev += 1
        count.njev += 1
        opt.zero_grad()
        loss = (res(x) ** 2).sum()
        if torch.isfinite(loss):
            loss.backward()
        count.saw(loss.item())
        return loss

    try:
        opt.step(closure)
        stop = "budget" if count.nfev >= budget else "tolerance"
    except RuntimeError as exc:
        stop = f"error: {type(exc).__name__}"
    with torch.no_grad():
        f = float((res(x) ** 2).sum())
    return f, count, stop


def run_method(method: str, problem: Problem, budget: int) -> tuple[float, _Counter, str]:
    if method in OURS:
        return run_ours(problem, OURS[method], budget)
    if method == "scipy lm":
        if problem.m < problem.n:
            return math.nan, _Counter(problem), "n/a (m < n)"
        return run_scipy(problem, "lm", budget)
    if method == "scipy trf":
        return run_scipy(problem, "trf", budget)
    if method == "torch LBFGS":
        return run_lbfgs(problem, budget)
    raise ValueError(f"unknown method {method!r}; expected one of {list(OURS) + list(REFERENCE)}")


def _solved_within(budget: int, f: float, count: _Counter) -> bool:
    """Solved, and first solved within the budget: our optimizers check the budget between steps, so a
    step's trials can go past it (scipy's ``max_nfev`` cannot); evaluations past it do not count."""
    return is_solved(f, count.problem.f_min) and count.to_solve is not None and count.to_solve <= budget


def benchmark(
    problems: list[Problem], methods: list[str], repeats: int, budget_factor: int, log=print, partial: str | None = None
) -> list[RunResult]:
    """Run every method on every problem: one warm-up run (whose counts are kept), then ``repeats`` timed runs.

    With ``repeats = 0`` the time reported is that of the warm-up run itself.
    """
    out = []
    for problem in problems:
        budget = _budget(problem, budget_factor)
        for method in methods:
            t0 = time.perf_counter()
            f, count, stop = run_method(method, problem, budget)
            first = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                run_method(method, problem, budget)
                times.append(time.perf_counter() - t0)
            if not times:  # no timed runs asked for: report the counting run's time
                times = [first]
            r = RunResult(
                method=method,
                case=problem.case,
                family=problem.family,
                n=problem.n,
                m=problem.m,
                f_min=problem.f_min,
                f_final=f,
                solved=_solved_within(budget, f, count),
                nfev=count.nfev,
                njev=count.njev,
                nfev_to_solve=count.to_solve,
                stop=stop,
                times=times,
            )
            out.append(r)
            log(
                f"  {problem.case:44s} {method:28s} F={f:.10e} solved={r.solved!s:5s} nfev={r.nfev:5d} "
                f"njev={r.njev:5d} t={r.time * 1e3:8.1f} ms  {stop}"
            )
        if partial:  # keep what has been measured, should a later case fail
            with open(partial, "w") as f:
                json.dump([{**asdict(r), "time": r.time} for r in out], f)
    return out


# ============================================================== large p
def _mlp(hidden: int) -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(
        torch.nn.Linear(1, hidden),
        torch.nn.Tanh(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.Tanh(),
        torch.nn.Linear(hidden, 1),
    ).to(DT)


def _mlp_data(m: int = 200) -> tuple[Tensor, Tensor]:
    x = torch.linspace(-1, 1, m, dtype=DT)[:, None]
    return x, torch.sin(3 * x) + 0.3 * torch.cos(7 * x)


def _rss_mb() -> float:
    """Current resident set size of this process, in MiB (from /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def large_p_step(hidden: int) -> dict:
    """Time and peak memory of one ALM step on a 1→h→h→1 tanh MLP with 200 residuals (in this process)."""
    net = _mlp(hidden)
    x, y = _mlp_data()
    params = list(net.parameters())
    p = sum(q.numel() for q in params)
    opt = dto.AdaptiveLevenbergMarquardt(params)
    nfev = 0

    class MLPFit(dto.ModelClosure):
        def model(self) -> Tensor:
            nonlocal nfev
            nfev += 1
            return (net(x) - y).reshape(-1)

        def loss(self) -> Tensor:
            nonlocal nfev
            nfev += 1
            with torch.no_grad():
                return ((net(x) - y) ** 2).sum()

    closure = MLPFit()

    with torch.no_grad():
        f0 = float(((net(x) - y) ** 2).sum())
    before = _rss_mb()
    t0 = time.perf_counter()
    opt.step(closure)
    elapsed = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    with torch.no_grad():
        f1 = float(((net(x) - y) ** 2).sum())
    info = opt.last_step_info()
    return {
        "p": p,
        "m": 200,
        "seconds": elapsed,
        "rss_before_mib": before,
        "peak_rss_mib": peak,
        "peak_increase_mib": peak - before,
        "loss_before": f0,
        "loss_after": f1,
        "nfev": nfev,
        "decision": info.decision if info else None,
    }


def large_p_step_subprocess(hidden: int, timeout: float) -> dict:
    """:func:`large_p_step` in a fresh interpreter, so that the peak resident size is this step's alone."""
    cmd = [sys.executable, "-m", "benchmarks.least_squares", "--large-p-child", str(hidden)]
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    try:
        proc = subprocess.run(
            cmd, check=False, capture_output=True, text=True, timeout=timeout, cwd=HERE.parent, env=env
        )
    except subprocess.TimeoutExpired:
        return {"hidden": hidden, "error": f"did not finish within {timeout:.0f} s"}
    if proc.returncode != 0:
        return {"hidden": hidden, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def mlp_fit(hidden: int, methods: list[str], steps: int, log=print) -> list[dict]:
    """Fit the 1→h→h→1 MLP (200 residuals) from the same initial weights with each method.

    Our optimizers take ``steps`` steps, LBFGS ``steps`` iterations, scipy trf ``max_nfev = steps``.
    """
    out = []
    for method in methods:
        row = _fit_one(method, hidden, steps)
        log(
            f"  MLP p={row['p']} {method:28s} loss={row['loss']:.4e} nfev={row['nfev']} t={row['seconds']:.2f} s "
            f"{row['error'] or ''}"
        )
        out.append(row)
    return out


def _fit_one(method: str, hidden: int, steps: int) -> dict:
    x, y = _mlp_data()
    net = _mlp(hidden)
    params = list(net.parameters())
    p = sum(q.numel() for q in params)
    nfev = 0

    def residual() -> Tensor:
        nonlocal nfev
        nfev += 1
        return (net(x) - y).reshape(-1)

    error = None
    t0 = time.perf_counter()
    if method in OURS:
        opt = OURS[method](params)

        class Fit(dto.ModelClosure):
            def model(self) -> Tensor:
                return residual()

            def loss(self) -> Tensor:
                with torch.no_grad():
                    return (residual() ** 2).sum()

        closure = Fit()

        try:
            for _ in range(steps):
                opt.step(closure)
        except (RuntimeError, ValueError) as exc:
            error = f"{type(exc).__name__}: {exc}"[:120]
    elif method == "torch LBFGS":
        lbfgs = torch.optim.LBFGS(params, max_iter=steps, line_search_fn="strong_wolfe")

        def lbfgs_closure():
            lbfgs.zero_grad()
            loss = (residual() ** 2).sum()
            loss.backward()
            return loss

        lbfgs.step(lbfgs_closure)
    elif method == "scipy trf":
        names = [name for name, _ in net.named_parameters()]
        shapes = [q.shape for q in params]
        sizes = [q.numel() for q in params]

        def flat_residual(w: Tensor) -> Tensor:
            weights = {k: v.reshape(s) for k, v, s in zip(names, torch.split(w, sizes), shapes)}
            return (torch.func.functional_call(net, weights, (x,)) - y).reshape(-1)

        def fun(v: np.ndarray) -> np.ndarray:
            nonlocal nfev
            nfev += 1
            with torch.no_grad():
                return flat_residual(torch.from_numpy(v)).numpy()

        def jac(v: np.ndarray) -> np.ndarray:
            return torch.func.jacrev(flat_residual)(torch.from_numpy(v)).detach().numpy()

        w0 = torch.nn.utils.parameters_to_vector(params).detach().numpy().copy()
        res = least_squares(fun, w0, jac=jac, method="trf", max_nfev=steps)
        with torch.no_grad():
            torch.nn.utils.vector_to_parameters(torch.from_numpy(res.x), params)
    else:
        raise ValueError(f"mlp_fit: no fit for method {method!r}")
    elapsed = time.perf_counter() - t0
    calls = nfev
    with torch.no_grad():
        f = float(((net(x) - y) ** 2).sum())
    return {"method": method, "p": p, "steps": steps, "loss": f, "nfev": calls, "seconds": elapsed, "error": error}


# ============================================================== report
def summarise(results: list[RunResult], methods: list[str], families: dict[str, tuple[str, ...]]) -> dict:
    summary = {}
    for label, fams in families.items():
        rows = {}
        for method in methods:
            rs = [r for r in results if r.method == method and r.family in fams]
            if not rs:
                continue
            solved = [r for r in rs if r.solved]
            # None where the method stopped right after the step that solved it, never evaluating that point
            to_solve = [r.nfev_to_solve for r in solved if r.nfev_to_solve is not None]
            applicable = [r for r in rs if not r.stop.startswith("n/a")]
            rows[method] = {
                "cases": len(applicable),
                "solved": len(solved),
                "median_nfev": statistics.median([r.nfev for r in applicable]) if applicable else None,
                "median_njev": statistics.median([r.njev for r in applicable]) if applicable else None,
                "median_nfev_solved": statistics.median([r.nfev for r in solved]) if solved else None,
                "median_nfev_to_solve": statistics.median(to_solve) if to_solve else None,
                "median_time_ms": statistics.median([r.time * 1e3 for r in applicable]) if applicable else None,
                "total_time_s": sum(r.time for r in applicable),
            }
        summary[label] = rows
    return summary


def _fmt(v, spec: str = ".0f") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def markdown(
    summary: dict, results: list[RunResult], large: dict, command: str, meta: dict, baseline: dict | None = None
) -> str:
    timing = (
        "wall time of the single (counting) run of each case"
        if meta["repeats"] == 0
        else f"median wall time of {meta['repeats']} timed run(s) per case after an untimed warm-up run"
    )
    lines = [
        "# Least-squares benchmark",
        "",
        "Generated by `benchmarks/least_squares.py`; do not edit by hand. Command:",
        "",
        f"    {command}",
        "",
        (
            f"Machine: {meta['machine']}; torch {meta['torch']}, scipy {meta['scipy']}, "
            f"{meta['threads']} thread(s); git {meta['git']}; {meta['date']}."
        ),
        "",
        (
            "*Solved*: final RSS within a relative 1e-6 of the certified (NIST) or known (MGH) minimum, or ≤ 1e-10 "
            "where that minimum is 0, first met within the budget. *nfev*/*njev*: residual/Jacobian evaluations "
            "until the method stopped (torch LBFGS: closure calls, each a residual and a gradient). *to solve*: "
            "residual evaluations until the RSS first met the solved test (solved cases). Budget: "
            f"{meta['budget_factor']}·(n+1) residual evaluations. Times: {timing}, then the median over cases."
        ),
        "",
    ]
    lines += [
        "Notes:",
        "",
        "- Our optimizers get a memoising residual closure (a residual computed at an accepted trial point "
        "serves the next step's Jacobian, as MINPACK reuses it).",
        "- scipy receives the same autograd Jacobian (`jac=`), its default tolerances (1e-8), its default "
        "scaling (`lm`: MINPACK's, by the Jacobian's column norms, `x_scale='jac'`; `trf`: none, `x_scale=1`) "
        "and the same budget (`max_nfev`); our optimizers run with their default options and stopping "
        "tolerances (1e-8). A method named by its class alone runs with its defaults "
        "(AdaptiveLevenbergMarquardt: `trust_region='auto'`, scipy trf's trust-region rules on these dense "
        "models, `scaling=False`); the other rows name the options that differ.",
        "- The machine is shared: wall times carry the noise of other processes; counts do not.",
        "",
    ]
    checks = targets(results, large)
    if checks:
        lines += ["## Targets", "", "| target | measured | met |", "|---|---|---|"]
        lines += [
            f"| {what} | {measured} | {'–' if met is None else ('yes' if met else 'no')} |"
            for what, measured, met in checks
        ]
        lines.append("")
    if baseline:
        lines += _comparison(summary, baseline)
    for label, rows in summary.items():
        lines += [
            f"## {label}",
            "",
            (
                "| method | solved | median nfev | median njev | median nfev (solved) | median nfev to solve "
                "| median time per case (ms) |"
            ),
            "|---|---|---|---|---|---|---|",
        ]
        for method, s in rows.items():
            lines.append(
                f"| {method} | {s['solved']} / {s['cases']} | {_fmt(s['median_nfev'])} | "
                f"{_fmt(s['median_njev'])} | {_fmt(s['median_nfev_solved'])} | "
                f"{_fmt(s['median_nfev_to_solve'])} | {_fmt(s['median_time_ms'], '.1f')} |"
            )
        lines.append("")
    if large:
        lines += ["## Large parameter counts", ""]
        for row in large.get("steps", []):
            if "error" in row:
                lines.append(f"- One ALM step, hidden {row['hidden']}: {row['error']}.")
            else:
                lines.append(
                    f"- One ALM step on a 1→h→h→1 tanh MLP, p = {row['p']}, m = {row['m']}: "
                    f"{row['seconds']:.2f} s, peak resident size {row['peak_rss_mib']:.0f} MiB "
                    f"(+{row['peak_increase_mib']:.0f} MiB over the {row['rss_before_mib']:.0f} MiB "
                    f"before the step), loss {row['loss_before']:.4g} → {row['loss_after']:.4g}, "
                    f"{row['nfev']} closure calls, decision {row['decision']}."
                )
        if large.get("fit"):
            lines += [
                "",
                "MLP fit (p = 1153, m = 200, same initial weights):",
                "",
                "| method | steps / max_nfev | final RSS | closure calls | time (s) | note |",
                "|---|---|---|---|---|---|",
            ]
            for row in large["fit"]:
                lines.append(
                    f"| {row['method']} | {row['steps']} | {row['loss']:.4e} | {row['nfev']} | "
                    f"{row['seconds']:.2f} | {row['error'] or ''} |"
                )
        lines.append("")
    lines += [
        "## Per case",
        "",
        "| case | method | final RSS | solved | nfev | njev | to solve | time (ms) | stop |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r.case} | {r.method} | {r.f_final:.10e} | {'yes' if r.solved else 'no'} | {r.nfev} | "
            f"{r.njev} | {_fmt(r.nfev_to_solve)} | {_fmt(r.time * 1e3, '.1f')} | {r.stop} |"
        )
    return "\n".join(lines) + "\n"


def targets(results: list[RunResult], large: dict) -> list[tuple[str, str, bool | None]]:
    """The acceptance checks, each as (what, measured, met); ``met`` is None where the run lacks the data
    or the row is shown for comparison only."""
    out: list[tuple[str, str, bool | None]] = []
    alm, gn = "AdaptiveLevenbergMarquardt", "GaussNewton"

    def rows(method: str, family: str) -> dict[str, RunResult]:
        return {r.case: r for r in results if r.method == method and r.family == family}

    hi_alm, hi_trf, hi_lm = (rows(m, "nist-higher") for m in (alm, "scipy trf", "scipy lm"))
    if hi_alm and hi_trf:
        missed = [c for c, r in hi_trf.items() if r.solved and not (c in hi_alm and hi_alm[c].solved)]
        out.append(
            (
                "NIST higher difficulty, both starts: ALM solves every case scipy trf solves",
                f"trf solves {sum(r.solved for r in hi_trf.values())}, ALM misses {len(missed)}"
                + (f" ({', '.join(missed)})" if missed else ""),
                not missed,
            )
        )
    if hi_alm and hi_lm:
        a = statistics.median(r.nfev for r in hi_alm.values())
        b = statistics.median(r.nfev for r in hi_lm.values())
        out.append(
            (
                "NIST higher difficulty: ALM's median residual evaluations ≤ 1.5 × scipy lm's",
                f"{a:.0f} vs {b:.0f} (ratio {a / b:.2f})",
                a <= 1.5 * b,
            )
        )
    for method in (gn, "GaussNewton (paper)"):
        hi = rows(method, "nist-higher")
        if not hi:
            continue
        solved = sum(r.solved for r in hi.values())
        every = [r for r in results if r.method == method and r.family.startswith("nist-")]
        target = method == gn  # the paper's unchecked step is shown beside it, not held to the target
        out.append(
            (
                f"NIST higher difficulty: {method} solves ≥ 14 of its 16 cases"
                + ("" if target else " (for comparison, not a target)"),
                f"{solved} / {len(hi)} (all NIST: {sum(r.solved for r in every)} / {len(every)})",
                solved >= 14 if target else None,
            )
        )
    mgh_alm, mgh_trf = rows(alm, "mgh"), rows("scipy trf", "mgh")
    if mgh_alm and mgh_trf:
        a, b = sum(r.solved for r in mgh_alm.values()), sum(r.solved for r in mgh_trf.values())
        out.append(("Moré–Garbow–Hillstrom: ALM solves at least as many as scipy trf", f"{a} vs {b}", a >= b))
    for row in large.get("steps", []):
        if row.get("hidden") != 96:
            continue
        if "error" in row:
            out.append(("One ALM step, p = 9601, m = 200: ≤ 10 s and ≤ 1 GB", row["error"], False))
        else:
            out.append(
                (
                    "One ALM step, p = 9601, m = 200: ≤ 10 s and ≤ 1 GB",
                    (
                        f"{row['seconds']:.2f} s, peak resident size {row['peak_rss_mib']:.0f} MiB "
                        f"(+{row['peak_increase_mib']:.0f} MiB during the step)"
                    ),
                    row["seconds"] <= 10 and row["peak_rss_mib"] <= 1024,
                )
            )
    return out


def _comparison(summary: dict, baseline: dict) -> list[str]:
    """Before/after rows: solved and median nfev of each method against a baseline JSON of this benchmark."""
    old = baseline["summary"]
    lines = [
        f"## Before and after (baseline: git {baseline['meta']['git']}, {baseline['meta']['date']})",
        "",
        "| set | method | solved before | solved after | median nfev before | median nfev after |",
        "|---|---|---|---|---|---|",
    ]
    for label, rows in summary.items():
        for method, s in rows.items():
            b = old.get(label, {}).get(method)
            if b is None:
                lines.append(
                    f"| {label} | {method} | – | {s['solved']} / {s['cases']} | – | {_fmt(s['median_nfev'])} |"
                )
            else:
                lines.append(
                    f"| {label} | {method} | {b['solved']} / {b['cases']} | {s['solved']} / {s['cases']} | "
                    f"{_fmt(b['median_nfev'])} | {_fmt(s['median_nfev'])} |"
                )
    for old_row in baseline.get("large_p", {}).get("steps", []):
        if "error" not in old_row:
            lines.append(
                f"\nBaseline large-p step: p = {old_row['p']}: {old_row['seconds']:.2f} s, peak resident "
                f"size {old_row['peak_rss_mib']:.0f} MiB."
            )
    return [*lines, ""]


def _git() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE.parent, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _extra_methods() -> dict[str, Callable]:
    """Options of our optimizers beside their defaults: Moré's scaling for LM (at the paper's μ and at a
    relative μ), ALM's gain-ratio damping (with Moré's scaling and without), its trf trust region with Moré's
    scaling, the dogleg trust region, MINPACK's trust-region LM ("ALM (trust region)"), and GaussNewton as the
    paper states it (no line search) and without its step bound or its subspace fallback."""
    extra = {}
    lm = inspect.signature(dto.LevenbergMarquardt.__init__).parameters
    alm = inspect.signature(dto.AdaptiveLevenbergMarquardt.__init__).parameters
    gn = inspect.signature(dto.GaussNewton.__init__).parameters
    if "scaling" in lm:
        extra["LM (Moré scaling)"] = _ours(dto.LevenbergMarquardt, scaling=True)
        extra["LM (Moré scaling, μ = 1e-6)"] = _ours(dto.LevenbergMarquardt, scaling=True, damping=1e-6)
    if "trust_region" in alm:  # the gain-ratio damping, with Moré's scaling (the earlier default) and without
        extra["ALM (gain-ratio damping)"] = _ours(dto.AdaptiveLevenbergMarquardt, trust_region=False, scaling="auto")
        extra["ALM (no scaling)"] = _ours(dto.AdaptiveLevenbergMarquardt, trust_region=False, scaling=False)
        extra["ALM (trf, Moré scaling)"] = _ours(dto.AdaptiveLevenbergMarquardt, trust_region="trf", scaling="auto")
    if "dogleg" in alm:
        extra["ALM (dogleg)"] = _ours(dto.AdaptiveLevenbergMarquardt, dogleg=True, scaling="auto")
        extra["ALM (dogleg, no scaling)"] = _ours(dto.AdaptiveLevenbergMarquardt, dogleg=True, scaling=False)
    if "trust_region" in alm:
        extra["ALM (trust region)"] = _ours(dto.AdaptiveLevenbergMarquardt, trust_region="minpack", scaling="auto")
    if "safeguard" in gn:
        extra["GaussNewton (paper)"] = _ours(dto.GaussNewton, safeguard=False)
    if "max_step" in gn:
        extra["GaussNewton (no step bound)"] = _ours(dto.GaussNewton, max_step=None)
    if "subspace" in gn:
        extra["GaussNewton (no subspace)"] = _ours(dto.GaussNewton, subspace=False)
    return extra


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="NIST higher difficulty and six MGH problems, 1 timed run")
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed runs per case after the warm-up (default 3, quick 1; 0: time the warm-up run)",
    )
    ap.add_argument("--budget-factor", type=int, default=100, help="residual-evaluation budget per unit of n+1")
    ap.add_argument("--methods", nargs="*", default=None, help="subset of methods to run")
    ap.add_argument("--sets", nargs="*", default=["nist", "mgh", "large"], choices=["nist", "mgh", "large"])
    ap.add_argument("--large-p-timeout", type=float, default=900.0, help="seconds for the 9601-parameter step")
    ap.add_argument("--fit-steps", type=int, default=50, help="steps of the 1153-parameter MLP fit")
    ap.add_argument("--out", default=str(HERE / "least_squares.json"))
    ap.add_argument("--markdown", default=str(HERE / "LEAST_SQUARES.md"))
    ap.add_argument("--baseline", default=None, help="a JSON written by an earlier run, for a before/after table")
    ap.add_argument("--render", default=None, help="only rewrite --markdown from this results JSON (no runs)")
    ap.add_argument("--large-p-child", type=int, default=None, help=argparse.SUPPRESS)
    return ap


def _load_baseline(path: str | None) -> dict | None:
    if not path:
        return None
    with open(path) as f:
        return json.load(f)


def _render_only(args: argparse.Namespace) -> int:
    """``--render``: rewrite the markdown from a saved results JSON, running nothing."""
    with open(args.render) as f:
        saved = json.load(f)
    fields = {f.name for f in dataclasses.fields(RunResult)}
    results = [RunResult(**{k: v for k, v in row.items() if k in fields}) for row in saved["results"]]
    meta = {
        "repeats": args.repeats if args.repeats is not None else 3,
        "budget_factor": args.budget_factor,
        **saved["meta"],
    }
    with open(args.markdown, "w") as f:
        f.write(
            markdown(saved["summary"], results, saved["large_p"], saved["command"], meta, _load_baseline(args.baseline))
        )
    print(f"wrote {args.markdown} from {args.render}")
    return 0


def _large_p_section(args: argparse.Namespace, methods: list[str], ours: dict) -> dict:
    """One ALM step per hidden width, each in a subprocess, and, unless quick, the MLP fit."""
    large: dict = {"steps": []}
    for hidden in (32, 96):
        print(f"one ALM step, hidden {hidden} (subprocess)")
        row = large_p_step_subprocess(hidden, args.large_p_timeout)
        row["hidden"] = hidden
        print("  ", row)
        large["steps"].append(row)
    if not args.quick:
        large["fit"] = mlp_fit(
            32, [m for m in methods if m in ours or m in ("torch LBFGS", "scipy trf")], args.fit_steps
        )
    return large


def _write_outputs(
    args: argparse.Namespace, argv: list[str] | None, summary: dict, results: list, large: dict, repeats: int
) -> None:
    meta = {
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
        "torch": torch.__version__,
        "scipy": __import__("scipy").__version__,
        "threads": torch.get_num_threads(),
        "git": _git(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "repeats": repeats,
        "budget_factor": args.budget_factor,
    }
    command = "OMP_NUM_THREADS=1 python -m benchmarks.least_squares " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(
            {
                "meta": meta,
                "command": command,
                "summary": summary,
                "large_p": large,
                "results": [{**asdict(r), "time": r.time} for r in results],
            },
            f,
            indent=1,
        )
    with open(args.markdown, "w") as f:
        f.write(markdown(summary, results, large, command.strip(), meta, _load_baseline(args.baseline)))
    Path(args.out + ".partial").unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.render is not None:
        return _render_only(args)
    if args.large_p_child is not None:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        print(json.dumps(large_p_step(args.large_p_child)))
        return 0

    ours = {**OURS, **_extra_methods()}
    OURS.update(ours)
    methods = args.methods or list(ours) + list(REFERENCE)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    problems: list[Problem] = []
    if "nist" in args.sets:
        problems += nist_problems(NIST_HIGHER if args.quick else None)
    if "mgh" in args.sets:
        mgh = mgh_problems()
        problems += mgh[:6] if args.quick else mgh
    print(f"{len(problems)} cases x {len(methods)} methods, {repeats} timed run(s) each")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    results = benchmark(problems, methods, repeats, args.budget_factor, partial=args.out + ".partial")

    families = {
        "NIST StRD, higher difficulty (both starts)": ("nist-higher",),
        "NIST StRD, average difficulty (both starts)": ("nist-average",),
        "NIST StRD, lower difficulty (both starts)": ("nist-lower",),
        "NIST StRD, all (both starts)": ("nist-higher", "nist-average", "nist-lower"),
        "Moré–Garbow–Hillstrom (standard starts)": ("mgh",),
    }
    families = {k: v for k, v in families.items() if any(r.family in v for r in results)}
    summary = summarise(results, methods, families)
    large = _large_p_section(args, methods, ours) if "large" in args.sets else {}
    _write_outputs(args, argv, summary, results, large, repeats)
    for label, rows in summary.items():
        print(f"\n{label}")
        for method, s in rows.items():
            print(
                f"  {method:32s} solved {s['solved']:3d}/{s['cases']:<3d} median nfev {_fmt(s['median_nfev'])}"
                f"  median time {_fmt(s['median_time_ms'], '.1f')} ms"
            )
    print(f"\nwrote {args.out} and {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
