r"""Public least-squares test problems: NIST StRD nonlinear regressions and the Moré–Garbow–Hillstrom set.

Like scipy's optimisation test functions, these are problems with known answers for testing and comparing
least-squares optimizers.  Each :class:`Problem` is posed as ``min ‖r(x)‖²`` in float64; ``residual`` is a
differentiable torch function, so ``torch.func.jacrev(problem.residual)`` gives the exact Jacobian.

* **NIST StRD nonlinear regression** (:func:`nist_problems`): the data, both NIST starting points, the
  certified parameters and the certified residual sum of squares (RSS), shipped as package data
  (``difftune_torch/optim/data/nist/*.json``).  A problem is included only where the RSS at the certified
  parameters and a tight scipy fit both reproduce the certified RSS to 10 significant digits (the test
  suite checks this).
* **Moré–Garbow–Hillstrom** (:func:`mgh_problems`; J. J. Moré, B. S. Garbow, K. E. Hillstrom, "Testing
  unconstrained optimization software", ACM TOMS 7(1), 1981): residuals defined by formulas, the standard
  starting point and the known minimum of ``‖r‖²``.  Where the paper gives the minimum to six digits,
  :data:`MGH_MINIMA` holds it refined (the tests check the refinement against the published digits).

A final RSS ``F`` *solves* a problem with minimum ``F*`` when ``F ≤ F*·(1 + 1e-6)`` for ``F* > 0``, or
``F ≤ 1e-10`` for ``F* = 0`` (:func:`is_solved`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources

import torch
from torch import Tensor

__all__ = [
    "MGH_MINIMA",
    "NIST_HIGHER",
    "NIST_MODELS",
    "SOLVED_ATOL_ZERO",
    "SOLVED_RTOL",
    "Problem",
    "is_solved",
    "load_nist",
    "mgh_problems",
    "nist_names",
    "nist_problems",
    "nist_residual",
]

DT = torch.float64
SOLVED_RTOL = 1e-6
SOLVED_ATOL_ZERO = 1e-10

Residual = Callable[[Tensor], Tensor]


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


def _nist_dir():
    return resources.files(__package__).joinpath("data", "nist")


def nist_names() -> tuple[str, ...]:
    """The names of the stored NIST problems, sorted."""
    return tuple(sorted(p.name.removesuffix(".json") for p in _nist_dir().iterdir() if p.name.endswith(".json")))


def load_nist(name: str) -> dict:
    """The stored NIST record of ``name``: keys ``name``, ``difficulty`` ("higher" | "average" | "lower"),
    ``x``, ``y``, ``start1``, ``start2``, ``certified_values`` and ``certified_rss``."""
    if name not in NIST_MODELS:
        raise ValueError(f"unknown NIST problem {name!r}; expected one of {sorted(NIST_MODELS)}")
    path = _nist_dir().joinpath(f"{name}.json")
    if not path.is_file():
        raise FileNotFoundError(f"no NIST data for {name!r} at {path} (is the package data installed?)")
    return json.loads(path.read_text())


def nist_residual(name: str, record: dict | None = None) -> Residual:
    """``b ↦ f(b, x) − y`` on the NIST data of ``name`` (read with :func:`load_nist` unless ``record`` is given)."""
    record = load_nist(name) if record is None else record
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


def rosenbrock(x: Tensor) -> Tensor:
    return torch.stack([10 * (x[1] - x[0] ** 2), 1 - x[0]])


def freudenstein_roth(x: Tensor) -> Tensor:
    return torch.stack([-13 + x[0] + ((5 - x[1]) * x[1] - 2) * x[1], -29 + x[0] + ((x[1] + 1) * x[1] - 14) * x[1]])


def powell_badly_scaled(x: Tensor) -> Tensor:
    return torch.stack([1e4 * x[0] * x[1] - 1, torch.exp(-x[0]) + torch.exp(-x[1]) - 1.0001])


def brown_badly_scaled(x: Tensor) -> Tensor:
    return torch.stack([x[0] - 1e6, x[1] - 2e-6, x[0] * x[1] - 2])


def beale(x: Tensor) -> Tensor:
    y = _t([1.5, 2.25, 2.625])
    i = torch.arange(1, 4, dtype=DT)
    return y - x[0] * (1 - x[1] ** i)


def jennrich_sampson(x: Tensor) -> Tensor:
    i = torch.arange(1, 11, dtype=DT)
    return 2 + 2 * i - (torch.exp(i * x[0]) + torch.exp(i * x[1]))


def helical_valley(x: Tensor) -> Tensor:
    a = torch.atan(x[1] / x[0]) / (2 * math.pi)
    theta = torch.where(x[0] > 0, a, a + 0.5)
    return torch.stack([10 * (x[2] - 10 * theta), 10 * (torch.sqrt(x[0] ** 2 + x[1] ** 2) - 1), x[2]])


def bard(x: Tensor) -> Tensor:
    u = torch.arange(1, 16, dtype=DT)
    v = 16 - u
    w = torch.minimum(u, v)
    return _BARD_Y - (x[0] + u / (v * x[1] + w * x[2]))


def gaussian(x: Tensor) -> Tensor:
    t = (8 - torch.arange(1, 16, dtype=DT)) / 2
    return x[0] * torch.exp(-x[1] * (t - x[2]) ** 2 / 2) - _GAUSS_Y


def meyer(x: Tensor) -> Tensor:
    t = 45 + 5 * torch.arange(1, 17, dtype=DT)
    return x[0] * torch.exp(x[1] / (t + x[2])) - _MEYER_Y


def gulf(x: Tensor, m: int = 99) -> Tensor:
    t = torch.arange(1, m + 1, dtype=DT) / 100
    y = 25 + (-50 * torch.log(t)) ** (2 / 3)
    return torch.exp(-(torch.abs(y - x[1]) ** x[2]) / x[0]) - t


def box_3d(x: Tensor, m: int = 10) -> Tensor:
    t = 0.1 * torch.arange(1, m + 1, dtype=DT)
    return torch.exp(-t * x[0]) - torch.exp(-t * x[1]) - x[2] * (torch.exp(-t) - torch.exp(-10 * t))


def powell_singular(x: Tensor) -> Tensor:
    return torch.stack(
        [x[0] + 10 * x[1], math.sqrt(5) * (x[2] - x[3]), (x[1] - 2 * x[2]) ** 2, math.sqrt(10) * (x[0] - x[3]) ** 2]
    )


def wood(x: Tensor) -> Tensor:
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


def kowalik_osborne(x: Tensor) -> Tensor:
    u = _KOWALIK_U
    return _KOWALIK_Y - x[0] * (u**2 + u * x[1]) / (u**2 + u * x[2] + x[3])


def brown_dennis(x: Tensor) -> Tensor:
    t = torch.arange(1, 21, dtype=DT) / 5
    return (x[0] + t * x[1] - torch.exp(t)) ** 2 + (x[2] + x[3] * torch.sin(t) - torch.cos(t)) ** 2


def osborne1(x: Tensor) -> Tensor:
    t = 10 * torch.arange(33, dtype=DT)
    return _OSB1_Y - (x[0] + x[1] * torch.exp(-t * x[3]) + x[2] * torch.exp(-t * x[4]))


def biggs_exp6(x: Tensor, m: int = 13) -> Tensor:
    t = 0.1 * torch.arange(1, m + 1, dtype=DT)
    y = torch.exp(-t) - 5 * torch.exp(-10 * t) + 3 * torch.exp(-4 * t)
    return x[2] * torch.exp(-t * x[0]) - x[3] * torch.exp(-t * x[1]) + x[5] * torch.exp(-t * x[4]) - y


def osborne2(x: Tensor) -> Tensor:
    t = torch.arange(65, dtype=DT) / 10
    model = (
        x[0] * torch.exp(-t * x[4])
        + x[1] * torch.exp(-((t - x[8]) ** 2) * x[5])
        + x[2] * torch.exp(-((t - x[9]) ** 2) * x[6])
        + x[3] * torch.exp(-((t - x[10]) ** 2) * x[7])
    )
    return _OSB2_Y - model


def watson(x: Tensor) -> Tensor:
    n = x.numel()
    t = torch.arange(1, 30, dtype=DT)[:, None] / 29
    j = torch.arange(1, n + 1, dtype=DT)
    s1 = ((j[1:] - 1) * x[1:] * t ** (j[1:] - 2)).sum(-1)
    s2 = (x * t ** (j - 1)).sum(-1)
    return torch.cat([s1 - s2**2 - 1, torch.stack([x[0], x[1] - x[0] ** 2 - 1])])


def extended_rosenbrock(x: Tensor) -> Tensor:
    odd, even = x[0::2], x[1::2]
    return torch.stack([10 * (even - odd**2), 1 - odd], dim=1).reshape(-1)


def extended_powell_singular(x: Tensor) -> Tensor:
    a, b, c, d = x[0::4], x[1::4], x[2::4], x[3::4]
    return torch.stack(
        [a + 10 * b, math.sqrt(5) * (c - d), (b - 2 * c) ** 2, math.sqrt(10) * (a - d) ** 2], dim=1
    ).reshape(-1)


def penalty1(x: Tensor) -> Tensor:
    a = 1e-5
    return torch.cat([math.sqrt(a) * (x - 1), (x**2).sum().reshape(1) - 0.25])


def penalty2(x: Tensor) -> Tensor:
    n = x.numel()
    a = 1e-5
    i = torch.arange(2, n + 1, dtype=DT)
    y = torch.exp(i / 10) + torch.exp((i - 1) / 10)
    mid = math.sqrt(a) * (torch.exp(x[1:] / 10) + torch.exp(x[:-1] / 10) - y)
    tail = math.sqrt(a) * (torch.exp(x[1:] / 10) - math.exp(-1 / 10))
    last = ((n - torch.arange(n, dtype=DT)) * x**2).sum().reshape(1) - 1
    return torch.cat([(x[0] - 0.2).reshape(1), mid, tail, last])


def variably_dimensioned(x: Tensor) -> Tensor:
    n = x.numel()
    s = (torch.arange(1, n + 1, dtype=DT) * (x - 1)).sum().reshape(1)
    return torch.cat([x - 1, s, s**2])


def trigonometric(x: Tensor) -> Tensor:
    n = x.numel()
    i = torch.arange(1, n + 1, dtype=DT)
    return n - torch.cos(x).sum() + i * (1 - torch.cos(x)) - torch.sin(x)


def brown_almost_linear(x: Tensor) -> Tensor:
    n = x.numel()
    return torch.cat([x[:-1] + x.sum() - (n + 1), (torch.prod(x) - 1).reshape(1)])


def _bv_grid(n: int) -> tuple[float, Tensor]:
    h = 1.0 / (n + 1)
    return h, h * torch.arange(1, n + 1, dtype=DT)


def discrete_boundary_value(x: Tensor) -> Tensor:
    n = x.numel()
    h, t = _bv_grid(n)
    z = torch.zeros(1, dtype=DT)
    left, right = torch.cat([z, x[:-1]]), torch.cat([x[1:], z])
    return 2 * x - left - right + h**2 * (x + t + 1) ** 3 / 2


def discrete_integral_equation(x: Tensor) -> Tensor:
    n = x.numel()
    h, t = _bv_grid(n)
    c = (x + t + 1) ** 3
    lower = torch.cumsum(t * c, 0)  # Σ_{j ≤ i} t_j c_j
    upper = torch.flip(torch.cumsum(torch.flip((1 - t) * c, [0]), 0), [0]) - (1 - t) * c  # Σ_{j > i}
    return x + h * ((1 - t) * lower + t * upper) / 2


def broyden_tridiagonal(x: Tensor) -> Tensor:
    z = torch.zeros(1, dtype=DT)
    left, right = torch.cat([z, x[:-1]]), torch.cat([x[1:], z])
    return (3 - 2 * x) * x - left - 2 * right + 1


def broyden_banded(x: Tensor, ml: int = 5, mu: int = 1) -> Tensor:
    n = x.numel()
    i = torch.arange(n)[:, None]
    j = torch.arange(n)[None, :]
    band = ((j >= i - ml) & (j <= i + mu) & (j != i)).to(DT)
    return x * (2 + 5 * x**2) + 1 - band @ (x * (1 + x))


def linear_full_rank(x: Tensor, m: int = 10) -> Tensor:
    n = x.numel()
    s = x.sum()
    return torch.cat([x - 2 * s / m - 1, (-2 * s / m - 1).expand(m - n)])


def linear_rank1(x: Tensor, m: int = 10) -> Tensor:
    n = x.numel()
    s = (torch.arange(1, n + 1, dtype=DT) * x).sum()
    return torch.arange(1, m + 1, dtype=DT) * s - 1


def linear_rank1_zero(x: Tensor, m: int = 10) -> Tensor:
    n = x.numel()
    s = (torch.arange(2, n, dtype=DT) * x[1:-1]).sum()
    inner = torch.arange(1, m - 1, dtype=DT) * s - 1
    one = torch.ones(1, dtype=DT)
    return torch.cat([-one, inner, -one])


def chebyquad(x: Tensor, m: int | None = None) -> Tensor:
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
