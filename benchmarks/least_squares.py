r"""Least-squares benchmark: difftune_torch.optim against scipy.optimize.least_squares and torch.optim.LBFGS.

Problem sets
------------
* **NIST StRD nonlinear regression** (``benchmarks/data/nist/*.json``): data, both
  NIST starting points, certified parameters and certified residual sum of
  squares (RSS).  A problem is stored only when the RSS at the certified
  parameters and scipy's fitted RSS both match the certified RSS to 10
  significant digits (``tests/optim/test_problem_sets.py``).
* **Moré–Garbow–Hillstrom** (J. J. Moré, B. S. Garbow, K. E. Hillstrom, "Testing
  unconstrained optimization software", ACM TOMS 7(1), 1981): residuals defined
  by formulas, the standard starting point, and the known minimum of ``‖r‖²``.
  Where the paper gives the minimum to six digits, :data:`MGH_MINIMA` holds it
  refined with scipy at tight tolerances (the test checks the refinement
  against the published digits).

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
``converged``/``stalled`` (or the decision ``converged``).  Wall times are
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

DT = torch.float64
HERE = Path(__file__).resolve().parent
NIST_DIR = HERE / "data" / "nist"
SOLVED_RTOL = 1e-6
SOLVED_ATOL_ZERO = 1e-10

Residual = Callable[[Tensor], Tensor]


# ============================================================== problems
@dataclass(frozen=True)
class Problem:
    """``min ‖residual(x)‖²`` from ``x0``; ``f_min`` is the certified or known minimum."""

    name: str
    family: str  #: "nist-higher" | "nist-average" | "nist-lower" | "mgh"
    start: str  #: "start 1" | "start 2" | "standard"
    x0: tuple[float, ...]
    residual: Residual = field(repr=False, compare=False)
    f_min: float
    m: int
    n: int
    x_min: tuple[float, ...] | None = None  #: a minimiser where one is known

    @property
    def case(self) -> str:
        return self.name if self.start == "standard" else f"{self.name} ({self.start})"


def is_solved(f: float, f_min: float) -> bool:
    """The solved test: ``f ≤ f_min·(1 + 1e-6)`` for ``f_min > 0``, ``f ≤ 1e-10`` for ``f_min = 0``."""
    if not math.isfinite(f):
        return False
    if f_min > 0.0:
        return f <= f_min * (1.0 + SOLVED_RTOL)
    return f <= SOLVED_ATOL_ZERO


# ------------------------------------------------------------------ NIST
#: NIST models ``y = f(b, x)``, written from the model line of each .dat file
NIST_MODELS: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "Misra1a": lambda b, x: b[0] * (1 - torch.exp(-b[1] * x)),
    "Misra1b": lambda b, x: b[0] * (1 - (1 + b[1] * x / 2) ** (-2)),
    "Misra1c": lambda b, x: b[0] * (1 - (1 + 2 * b[1] * x) ** (-0.5)),
    "Misra1d": lambda b, x: b[0] * b[1] * x * ((1 + b[1] * x) ** (-1)),
    "DanWood": lambda b, x: b[0] * x ** b[1],
    "Chwirut2": lambda b, x: torch.exp(-b[0] * x) / (b[1] + b[2] * x),
    "MGH17": lambda b, x: b[0] + b[1] * torch.exp(-x * b[3]) + b[2] * torch.exp(-x * b[4]),
    "Roszman1": lambda b, x: b[0] - b[1] * x - torch.atan(b[2] / (x - b[3])) / math.pi,
    "MGH09": lambda b, x: b[0] * (x**2 + x * b[1]) / (x**2 + x * b[2] + b[3]),
    "Thurber": lambda b, x: (b[0] + b[1] * x + b[2] * x**2 + b[3] * x**3) / (1 + b[4] * x + b[5] * x**2 + b[6] * x**3),
    "BoxBOD": lambda b, x: b[0] * (1 - torch.exp(-b[1] * x)),
    "Rat42": lambda b, x: b[0] / (1 + torch.exp(b[1] - b[2] * x)),
    "MGH10": lambda b, x: b[0] * torch.exp(b[1] / (x + b[2])),
    "Eckerle4": lambda b, x: (b[0] / b[1]) * torch.exp(-0.5 * ((x - b[2]) / b[1]) ** 2),
    "Rat43": lambda b, x: b[0] / ((1 + torch.exp(b[1] - b[2] * x)) ** (1 / b[3])),
    "Bennett5": lambda b, x: b[0] * (b[1] + x) ** (-1 / b[2]),
}

#: the NIST higher-difficulty problems, in NIST's order
NIST_HIGHER = ("MGH09", "Thurber", "BoxBOD", "Rat42", "MGH10", "Eckerle4", "Rat43", "Bennett5")


def load_nist(name: str) -> dict:
    """The stored NIST record: data, starts, certified values and RSS."""
    path = NIST_DIR / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"no NIST data for {name!r} at {path}")
    with open(path) as f:
        return json.load(f)


def nist_residual(name: str, record: dict) -> Residual:
    model = NIST_MODELS[name]
    x = torch.tensor(record["x"], dtype=DT)
    y = torch.tensor(record["y"], dtype=DT)
    return lambda b: model(b, x) - y


def nist_problems(names: tuple[str, ...] | None = None) -> list[Problem]:
    """Both starts of every stored NIST problem (or of ``names``)."""
    out = []
    for name in names or tuple(sorted(NIST_MODELS)):
        rec = load_nist(name)
        res = nist_residual(name, rec)
        for k in (1, 2):
            out.append(
                Problem(
                    name=name,
                    family=f"nist-{rec['difficulty']}",
                    start=f"start {k}",
                    x0=tuple(rec[f"start{k}"]),
                    residual=res,
                    f_min=rec["certified_rss"],
                    m=len(rec["y"]),
                    n=len(rec[f"start{k}"]),
                    x_min=tuple(rec["certified_values"]),
                )
            )
    order = {"nist-higher": 0, "nist-average": 1, "nist-lower": 2}
    return sorted(out, key=lambda p: (order[p.family], p.name, p.start))


# ------------------------------------------------------------------- MGH
def _t(values) -> Tensor:
    return torch.as_tensor(values, dtype=DT)


_BARD_Y = _t([0.14, 0.18, 0.22, 0.25, 0.29, 0.32, 0.35, 0.39, 0.37, 0.58, 0.73, 0.96, 1.34, 2.10, 4.39])
_GAUSS_Y = _t(
    [
        0.0009,
        0.0044,
        0.0175,
        0.0540,
        0.1295,
        0.2420,
        0.3521,
        0.3989,
        0.3521,
        0.2420,
        0.1295,
        0.0540,
        0.0175,
        0.0044,
        0.0009,
    ]
)
_MEYER_Y = _t([34780, 28610, 23650, 19630, 16370, 13720, 11540, 9744, 8261, 7030, 6005, 5147, 4427, 3820, 3307, 2872])
_KOWALIK_Y = _t([0.1957, 0.1947, 0.1735, 0.1600, 0.0844, 0.0627, 0.0456, 0.0342, 0.0323, 0.0235, 0.0246])
_KOWALIK_U = _t([4.0, 2.0, 1.0, 0.5, 0.25, 0.167, 0.125, 0.1, 0.0833, 0.0714, 0.0625])
_OSB1_Y = _t(
    [
        0.844,
        0.908,
        0.932,
        0.936,
        0.925,
        0.908,
        0.881,
        0.850,
        0.818,
        0.784,
        0.751,
        0.718,
        0.685,
        0.658,
        0.628,
        0.603,
        0.580,
        0.558,
        0.538,
        0.522,
        0.506,
        0.490,
        0.478,
        0.467,
        0.457,
        0.448,
        0.438,
        0.431,
        0.424,
        0.420,
        0.414,
        0.411,
        0.406,
    ]
)
_OSB2_Y = _t(
    [
        1.366,
        1.191,
        1.112,
        1.013,
        0.991,
        0.885,
        0.831,
        0.847,
        0.786,
        0.725,
        0.746,
        0.679,
        0.608,
        0.655,
        0.616,
        0.606,
        0.602,
        0.626,
        0.651,
        0.724,
        0.649,
        0.649,
        0.694,
        0.644,
        0.624,
        0.661,
        0.612,
        0.558,
        0.533,
        0.495,
        0.500,
        0.423,
        0.395,
        0.375,
        0.372,
        0.391,
        0.396,
        0.405,
        0.428,
        0.429,
        0.523,
        0.562,
        0.607,
        0.653,
        0.672,
        0.708,
        0.633,
        0.668,
        0.645,
        0.632,
        0.591,
        0.559,
        0.597,
        0.625,
        0.739,
        0.710,
        0.729,
        0.720,
        0.636,
        0.581,
        0.428,
        0.292,
        0.162,
        0.098,
        0.054,
    ]
)


def rosenbrock(x):
    return torch.stack([10 * (x[1] - x[0] ** 2), 1 - x[0]])


def freudenstein_roth(x):
    return torch.stack([-13 + x[0] + ((5 - x[1]) * x[1] - 2) * x[1], -29 + x[0] + ((x[1] + 1) * x[1] - 14) * x[1]])


def powell_badly_scaled(x):
    return torch.stack([1e4 * x[0] * x[1] - 1, torch.exp(-x[0]) + torch.exp(-x[1]) - 1.0001])


def brown_badly_scaled(x):
    return torch.stack([x[0] - 1e6, x[1] - 2e-6, x[0] * x[1] - 2])


def beale(x):
    y = _t([1.5, 2.25, 2.625])
    i = torch.arange(1, 4, dtype=DT)
    return y - x[0] * (1 - x[1] ** i)


def jennrich_sampson(x):
    i = torch.arange(1, 11, dtype=DT)
    return 2 + 2 * i - (torch.exp(i * x[0]) + torch.exp(i * x[1]))


def helical_valley(x):
    a = torch.atan(x[1] / x[0]) / (2 * math.pi)
    theta = torch.where(x[0] > 0, a, a + 0.5)
    return torch.stack([10 * (x[2] - 10 * theta), 10 * (torch.sqrt(x[0] ** 2 + x[1] ** 2) - 1), x[2]])


def bard(x):
    u = torch.arange(1, 16, dtype=DT)
    v = 16 - u
    w = torch.minimum(u, v)
    return _BARD_Y - (x[0] + u / (v * x[1] + w * x[2]))


def gaussian(x):
    t = (8 - torch.arange(1, 16, dtype=DT)) / 2
    return x[0] * torch.exp(-x[1] * (t - x[2]) ** 2 / 2) - _GAUSS_Y


def meyer(x):
    t = 45 + 5 * torch.arange(1, 17, dtype=DT)
    return x[0] * torch.exp(x[1] / (t + x[2])) - _MEYER_Y


def gulf(x, m: int = 99):
    t = torch.arange(1, m + 1, dtype=DT) / 100
    y = 25 + (-50 * torch.log(t)) ** (2 / 3)
    return torch.exp(-(torch.abs(y - x[1]) ** x[2]) / x[0]) - t


def box_3d(x, m: int = 10):
    t = 0.1 * torch.arange(1, m + 1, dtype=DT)
    return torch.exp(-t * x[0]) - torch.exp(-t * x[1]) - x[2] * (torch.exp(-t) - torch.exp(-10 * t))


def powell_singular(x):
    return torch.stack(
        [x[0] + 10 * x[1], math.sqrt(5) * (x[2] - x[3]), (x[1] - 2 * x[2]) ** 2, math.sqrt(10) * (x[0] - x[3]) ** 2]
    )


def wood(x):
    return torch.stack(
        [
            10 * (x[1] - x[0] ** 2),
            1 - x[0],
            math.sqrt(90) * (x[3] - x[2] ** 2),
            1 - x[2],
            math.sqrt(10) * (x[1] + x[3] - 2),
            (x[1] - x[3]) / math.sqrt(10),
        ]
    )


def kowalik_osborne(x):
    u = _KOWALIK_U
    return _KOWALIK_Y - x[0] * (u**2 + u * x[1]) / (u**2 + u * x[2] + x[3])


def brown_dennis(x):
    t = torch.arange(1, 21, dtype=DT) / 5
    return (x[0] + t * x[1] - torch.exp(t)) ** 2 + (x[2] + x[3] * torch.sin(t) - torch.cos(t)) ** 2


def osborne1(x):
    t = 10 * torch.arange(33, dtype=DT)
    return _OSB1_Y - (x[0] + x[1] * torch.exp(-t * x[3]) + x[2] * torch.exp(-t * x[4]))


def biggs_exp6(x, m: int = 13):
    t = 0.1 * torch.arange(1, m + 1, dtype=DT)
    y = torch.exp(-t) - 5 * torch.exp(-10 * t) + 3 * torch.exp(-4 * t)
    return x[2] * torch.exp(-t * x[0]) - x[3] * torch.exp(-t * x[1]) + x[5] * torch.exp(-t * x[4]) - y


def osborne2(x):
    t = torch.arange(65, dtype=DT) / 10
    model = (
        x[0] * torch.exp(-t * x[4])
        + x[1] * torch.exp(-((t - x[8]) ** 2) * x[5])
        + x[2] * torch.exp(-((t - x[9]) ** 2) * x[6])
        + x[3] * torch.exp(-((t - x[10]) ** 2) * x[7])
    )
    return _OSB2_Y - model


def watson(x):
    n = x.numel()
    t = torch.arange(1, 30, dtype=DT)[:, None] / 29
    j = torch.arange(1, n + 1, dtype=DT)
    s1 = ((j[1:] - 1) * x[1:] * t ** (j[1:] - 2)).sum(-1)
    s2 = (x * t ** (j - 1)).sum(-1)
    return torch.cat([s1 - s2**2 - 1, torch.stack([x[0], x[1] - x[0] ** 2 - 1])])


def extended_rosenbrock(x):
    odd, even = x[0::2], x[1::2]
    return torch.stack([10 * (even - odd**2), 1 - odd], dim=1).reshape(-1)


def extended_powell_singular(x):
    a, b, c, d = x[0::4], x[1::4], x[2::4], x[3::4]
    return torch.stack(
        [a + 10 * b, math.sqrt(5) * (c - d), (b - 2 * c) ** 2, math.sqrt(10) * (a - d) ** 2], dim=1
    ).reshape(-1)


def penalty1(x):
    a = 1e-5
    return torch.cat([math.sqrt(a) * (x - 1), (x**2).sum().reshape(1) - 0.25])


def penalty2(x):
    n = x.numel()
    a = 1e-5
    i = torch.arange(2, n + 1, dtype=DT)
    y = torch.exp(i / 10) + torch.exp((i - 1) / 10)
    mid = math.sqrt(a) * (torch.exp(x[1:] / 10) + torch.exp(x[:-1] / 10) - y)
    tail = math.sqrt(a) * (torch.exp(x[1:] / 10) - math.exp(-1 / 10))
    last = ((n - torch.arange(n, dtype=DT)) * x**2).sum().reshape(1) - 1
    return torch.cat([(x[0] - 0.2).reshape(1), mid, tail, last])


def variably_dimensioned(x):
    n = x.numel()
    s = (torch.arange(1, n + 1, dtype=DT) * (x - 1)).sum().reshape(1)
    return torch.cat([x - 1, s, s**2])


def trigonometric(x):
    n = x.numel()
    i = torch.arange(1, n + 1, dtype=DT)
    return n - torch.cos(x).sum() + i * (1 - torch.cos(x)) - torch.sin(x)


def brown_almost_linear(x):
    n = x.numel()
    return torch.cat([x[:-1] + x.sum() - (n + 1), (torch.prod(x) - 1).reshape(1)])


def _bv_grid(n: int) -> tuple[float, Tensor]:
    h = 1.0 / (n + 1)
    return h, h * torch.arange(1, n + 1, dtype=DT)


def discrete_boundary_value(x):
    n = x.numel()
    h, t = _bv_grid(n)
    z = torch.zeros(1, dtype=DT)
    left, right = torch.cat([z, x[:-1]]), torch.cat([x[1:], z])
    return 2 * x - left - right + h**2 * (x + t + 1) ** 3 / 2


def discrete_integral_equation(x):
    n = x.numel()
    h, t = _bv_grid(n)
    c = (x + t + 1) ** 3
    lower = torch.cumsum(t * c, 0)  # Σ_{j ≤ i} t_j c_j
    upper = torch.flip(torch.cumsum(torch.flip((1 - t) * c, [0]), 0), [0]) - (1 - t) * c  # Σ_{j > i}
    return x + h * ((1 - t) * lower + t * upper) / 2


def broyden_tridiagonal(x):
    z = torch.zeros(1, dtype=DT)
    left, right = torch.cat([z, x[:-1]]), torch.cat([x[1:], z])
    return (3 - 2 * x) * x - left - 2 * right + 1


def broyden_banded(x, ml: int = 5, mu: int = 1):
    n = x.numel()
    i = torch.arange(n)[:, None]
    j = torch.arange(n)[None, :]
    band = ((j >= i - ml) & (j <= i + mu) & (j != i)).to(DT)
    return x * (2 + 5 * x**2) + 1 - band @ (x * (1 + x))


def linear_full_rank(x, m: int = 10):
    n = x.numel()
    s = x.sum()
    return torch.cat([x - 2 * s / m - 1, (-2 * s / m - 1).expand(m - n)])


def linear_rank1(x, m: int = 10):
    n = x.numel()
    s = (torch.arange(1, n + 1, dtype=DT) * x).sum()
    return torch.arange(1, m + 1, dtype=DT) * s - 1


def linear_rank1_zero(x, m: int = 10):
    n = x.numel()
    s = (torch.arange(2, n, dtype=DT) * x[1:-1]).sum()
    inner = torch.arange(1, m - 1, dtype=DT) * s - 1
    one = torch.ones(1, dtype=DT)
    return torch.cat([-one, inner, -one])


def chebyquad(x, m: int | None = None):
    n = x.numel()
    m = m or n
    y = 2 * x - 1
    t_prev, t_cur = torch.ones_like(y), y
    rows = [t_cur.mean()]
    for _ in range(2, m + 1):
        t_prev, t_cur = t_cur, 2 * y * t_cur - t_prev
        rows.append(t_cur.mean())
    i = torch.arange(1, m + 1, dtype=DT)
    integral = torch.where(i % 2 == 0, -1 / (i**2 - 1), torch.zeros_like(i))
    return torch.stack(rows) - integral


def _mgh(name, fn, x0, f_min, m, x_min=None) -> Problem:
    return Problem(
        name=name,
        family="mgh",
        start="standard",
        x0=tuple(float(v) for v in x0),
        residual=fn,
        f_min=f_min,
        m=m,
        n=len(x0),
        x_min=None if x_min is None else tuple(float(v) for v in x_min),
    )


#: Known minima of ‖r‖² from Moré, Garbow & Hillstrom (1981), published to six digits, next to the refined
#: value used by the solved test (the lowest RSS of scipy lm and trf at xtol = ftol = gtol = 1e-15 from the
#: standard start; the test checks that both agree to the published digits).  Problems whose minimum is 0, or
#: known in closed form (the linear ones), are not listed.
MGH_MINIMA: dict[str, tuple[float, float]] = {
    "Jennrich-Sampson": (124.362, 1.24362182355615e02),
    "Bard": (8.21487e-3, 8.21487730657896e-03),
    "Gaussian": (1.12793e-8, 1.12793276961875e-08),
    "Meyer": (87.9458, 8.79458551706678e01),
    "Kowalik-Osborne": (3.07505e-4, 3.07505603849237e-04),
    "Brown-Dennis": (85822.2, 8.58222016263564e04),
    "Osborne 1": (5.46489e-5, 5.46489469748260e-05),
    "Osborne 2": (4.01377e-2, 4.01377362935477e-02),
    "Watson (n=6)": (2.28767e-3, 2.28767005355230e-03),
    "Watson (n=9)": (1.39976e-6, 1.39976013809212e-06),
    "Penalty I (n=10)": (7.08765e-5, 7.08765146709037e-05),
    "Penalty II (n=10)": (2.93660e-4, 2.93660537456746e-04),
    "Chebyquad (n=8)": (3.51687e-3, 3.51687372567792e-03),
}


def _known(name: str) -> float:
    return MGH_MINIMA[name][1]


def mgh_problems() -> list[Problem]:
    """The Moré–Garbow–Hillstrom problems, standard starts."""
    n10 = 10
    lfr_m = 10
    return [
        _mgh("Rosenbrock", rosenbrock, (-1.2, 1.0), 0.0, 2, (1, 1)),
        _mgh("Freudenstein-Roth", freudenstein_roth, (0.5, -2.0), 0.0, 2, (5, 4)),
        _mgh("Powell badly scaled", powell_badly_scaled, (0.0, 1.0), 0.0, 2),
        _mgh("Brown badly scaled", brown_badly_scaled, (1.0, 1.0), 0.0, 3, (1e6, 2e-6)),
        _mgh("Beale", beale, (1.0, 1.0), 0.0, 3, (3, 0.5)),
        _mgh("Jennrich-Sampson", jennrich_sampson, (0.3, 0.4), _known("Jennrich-Sampson"), 10),
        _mgh("Helical valley", helical_valley, (-1.0, 0.0, 0.0), 0.0, 3, (1, 0, 0)),
        _mgh("Bard", bard, (1.0, 1.0, 1.0), _known("Bard"), 15),
        _mgh("Gaussian", gaussian, (0.4, 1.0, 0.0), _known("Gaussian"), 15),
        _mgh("Meyer", meyer, (0.02, 4000.0, 250.0), _known("Meyer"), 16),
        _mgh("Gulf research", gulf, (5.0, 2.5, 0.15), 0.0, 99, (50, 25, 1.5)),
        _mgh("Box 3D", box_3d, (0.0, 10.0, 20.0), 0.0, 10, (1, 10, 1)),
        _mgh("Powell singular", powell_singular, (3.0, -1.0, 0.0, 1.0), 0.0, 4, (0, 0, 0, 0)),
        _mgh("Wood", wood, (-3.0, -1.0, -3.0, -1.0), 0.0, 6, (1, 1, 1, 1)),
        _mgh("Kowalik-Osborne", kowalik_osborne, (0.25, 0.39, 0.415, 0.39), _known("Kowalik-Osborne"), 11),
        _mgh("Brown-Dennis", brown_dennis, (25.0, 5.0, -5.0, -1.0), _known("Brown-Dennis"), 20),
        _mgh("Osborne 1", osborne1, (0.5, 1.5, -1.0, 0.01, 0.02), _known("Osborne 1"), 33),
        _mgh("Biggs EXP6", biggs_exp6, (1.0, 2.0, 1.0, 1.0, 1.0, 1.0), 0.0, 13, (1, 10, 1, 5, 4, 3)),
        _mgh("Osborne 2", osborne2, (1.3, 0.65, 0.65, 0.7, 0.6, 3.0, 5.0, 7.0, 2.0, 4.5, 5.5), _known("Osborne 2"), 65),
        _mgh("Watson (n=6)", watson, (0.0,) * 6, _known("Watson (n=6)"), 31),
        _mgh("Watson (n=9)", watson, (0.0,) * 9, _known("Watson (n=9)"), 31),
        _mgh("Extended Rosenbrock (n=10)", extended_rosenbrock, (-1.2, 1.0) * 5, 0.0, 10, (1,) * 10),
        _mgh("Extended Powell singular (n=8)", extended_powell_singular, (3.0, -1.0, 0.0, 1.0) * 2, 0.0, 8, (0,) * 8),
        _mgh("Penalty I (n=10)", penalty1, tuple(range(1, 11)), _known("Penalty I (n=10)"), 11),
        _mgh("Penalty II (n=10)", penalty2, (0.5,) * 10, _known("Penalty II (n=10)"), 20),
        _mgh(
            "Variably dimensioned (n=10)", variably_dimensioned, [1 - j / n10 for j in range(1, 11)], 0.0, 12, (1,) * 10
        ),
        _mgh("Trigonometric (n=10)", trigonometric, (1 / n10,) * 10, 0.0, 10),
        _mgh("Brown almost-linear (n=10)", brown_almost_linear, (0.5,) * 10, 0.0, 10, (1,) * 10),
        _mgh(
            "Discrete boundary value (n=10)",
            discrete_boundary_value,
            [t * (t - 1) for t in _bv_grid(10)[1].tolist()],
            0.0,
            10,
        ),
        _mgh(
            "Discrete integral equation (n=10)",
            discrete_integral_equation,
            [t * (t - 1) for t in _bv_grid(10)[1].tolist()],
            0.0,
            10,
        ),
        _mgh("Broyden tridiagonal (n=10)", broyden_tridiagonal, (-1.0,) * 10, 0.0, 10),
        _mgh("Broyden banded (n=10)", broyden_banded, (-1.0,) * 10, 0.0, 10),
        _mgh("Linear full rank (n=5, m=10)", linear_full_rank, (1.0,) * 5, float(lfr_m - 5), lfr_m),
        _mgh("Linear rank 1 (n=5, m=10)", linear_rank1, (1.0,) * 5, lfr_m * (lfr_m - 1) / (2 * (2 * lfr_m + 1)), lfr_m),
        _mgh(
            "Linear rank 1, zero columns and rows (n=5, m=10)",
            linear_rank1_zero,
            (1.0,) * 5,
            (lfr_m**2 + 3 * lfr_m - 6) / (2 * (2 * lfr_m - 3)),
            lfr_m,
        ),
        _mgh("Chebyquad (n=8)", chebyquad, [j / 9 for j in range(1, 9)], _known("Chebyquad (n=8)"), 8),
    ]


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

    The closure evaluates the residual (with its graph) only when the parameters have new values, so the
    residual of an accepted trial point serves the next step's Jacobian, as in MINPACK; ``nfev`` counts
    the residual evaluations actually made, ``njev`` the calls that let the optimizer differentiate
    (``model()``; ``loss()`` at a trial point does not).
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
            r = residual().detach()
            return (r * r).sum()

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
                solved=is_solved(f, problem.f_min),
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
            "where that minimum is 0. *nfev*/*njev*: residual/Jacobian evaluations until the method stopped "
            "(torch LBFGS: closure calls, each a residual and a gradient). *to solve*: residual evaluations until "
            "the RSS first met the solved test (solved cases). Budget: "
            f"{meta['budget_factor']}·(n+1) residual evaluations. Times: {timing}, then the median over cases."
        ),
        "",
    ]
    lines += [
        "Notes:",
        "",
        "- Our optimizers get a memoising residual closure (a residual computed at an accepted trial point "
        "serves the next step's Jacobian, as MINPACK reuses it); the baseline of the before/after table "
        "predates the memoisation fix and used a closure that evaluated the residual afresh at every call.",
        "- scipy receives the same autograd Jacobian (`jac=`), its default tolerances (1e-8) and the same "
        "budget (`max_nfev`); our optimizers run with their default options and stopping tolerances (1e-8).",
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
    """The acceptance checks, each as (what, measured, met); ``met`` is None where the run lacks the data."""
    out: list[tuple[str, str, bool | None]] = []
    alm, gn = "AdaptiveLevenbergMarquardt", "GaussNewton"

    def rows(method: str, family: str) -> dict[str, RunResult]:
        return {r.case: r for r in results if r.method == method and r.family == family}

    hi_alm, hi_trf, hi_lm, hi_gn = (rows(m, "nist-higher") for m in (alm, "scipy trf", "scipy lm", gn))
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
    if hi_gn:
        solved = sum(r.solved for r in hi_gn.values())
        out.append(
            (
                "NIST higher difficulty: GaussNewton solves ≥ 14 of its 16 cases",
                f"{solved} / {len(hi_gn)}",
                solved >= 14,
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
    """Options of our optimizers that newer versions have: Moré's scaling (LM, ALM) and a dogleg trust region."""
    extra = {}
    for cls, short in ((dto.LevenbergMarquardt, "LM"), (dto.AdaptiveLevenbergMarquardt, "ALM")):
        params = inspect.signature(cls.__init__).parameters
        if "scaling" in params:
            extra[f"{short} (Moré scaling)"] = _ours(cls, scaling=True)
        if "dogleg" in params:
            extra[f"{short} (dogleg)"] = _ours(cls, dogleg=True)
            if "scaling" in params:
                extra[f"{short} (dogleg, Moré scaling)"] = _ours(cls, dogleg=True, scaling=True)
    if hasattr(dto, "Dogleg"):
        extra["Dogleg"] = _ours(dto.Dogleg)
    return extra


def main(argv: list[str] | None = None) -> int:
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
    args = ap.parse_args(argv)

    if args.render is not None:
        with open(args.render) as f:
            saved = json.load(f)
        fields = {f.name for f in dataclasses.fields(RunResult)}
        results = [RunResult(**{k: v for k, v in row.items() if k in fields}) for row in saved["results"]]
        baseline = None
        if args.baseline:
            with open(args.baseline) as f:
                baseline = json.load(f)
        meta = {
            "repeats": args.repeats if args.repeats is not None else 3,
            "budget_factor": args.budget_factor,
            **saved["meta"],
        }
        with open(args.markdown, "w") as f:
            f.write(markdown(saved["summary"], results, saved["large_p"], saved["command"], meta, baseline))
        print(f"wrote {args.markdown} from {args.render}")
        return 0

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

    large: dict = {}
    if "large" in args.sets:
        large["steps"] = []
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
    baseline = None
    if args.baseline:
        with open(args.baseline) as f:
            baseline = json.load(f)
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
        f.write(markdown(summary, results, large, command.strip(), meta, baseline))
    Path(args.out + ".partial").unlink(missing_ok=True)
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
