"""The benchmark's problem sets are what they claim to be.

NIST StRD: the stored data reproduce the certified residual sum of squares (RSS) to 10 significant digits,
both at the certified parameters and at scipy's fit from NIST's second start, and the fitted parameters
agree with the certified ones to 6 significant digits (double precision cannot do better on these
ill-conditioned fits: the certified values were computed in 128-bit arithmetic).

Moré–Garbow–Hillstrom: every known minimiser attains the known minimum, every refined minimum agrees with
the six digits the paper publishes and is reproduced by scipy, and the closed-form minima of the linear
problems are reached.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

import difftune_torch.optim as dto
from difftune_torch.optim import problem_sets as lsq

NIST = sorted(lsq.NIST_MODELS)
MGH = {p.name: p for p in lsq.mgh_problems()}
DT = torch.float64
#: the cases whose tight scipy fits take seconds
SLOW = {"Bennett5", "Brown-Dennis"}


def _params(names):
    return [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in names]


def _lre(value: np.ndarray, certified: np.ndarray) -> float:
    """Log relative error: the number of matching significant digits."""
    rel = np.max(np.abs(value - certified) / np.abs(certified))
    return math.inf if rel == 0 else -math.log10(rel)


def _scipy_fit(problem_residual, x0, method: str = "trf"):
    def fun(v):
        return problem_residual(torch.from_numpy(v)).numpy()

    def jac(v):
        return torch.func.jacrev(problem_residual)(torch.from_numpy(v)).numpy()

    return least_squares(
        fun,
        np.asarray(x0, dtype=float),
        jac=jac,
        method=method,
        x_scale="jac",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=20000,
    )


def test_the_nist_set_is_complete():
    assert set(lsq.NIST_HIGHER) <= set(NIST)
    assert len(NIST) == 16
    assert lsq.nist_names() == tuple(NIST)  # a data file for every model, and a model for every data file
    for name in NIST:
        rec = lsq.load_nist(name)
        assert rec["name"] == name
        assert len(rec["x"]) == len(rec["y"]) >= len(rec["start1"])
        assert len(rec["start1"]) == len(rec["start2"]) == len(rec["certified_values"])
        assert rec["difficulty"] in ("higher", "average", "lower")
    assert {n for n in NIST if lsq.load_nist(n)["difficulty"] == "higher"} == set(lsq.NIST_HIGHER)


@pytest.mark.parametrize("name", _params(NIST))
def test_nist_certified_values_are_reproduced(name):
    rec = lsq.load_nist(name)
    res = lsq.nist_residual(name, rec)
    certified = np.array(rec["certified_values"])
    rss_cert = rec["certified_rss"]
    # the data and model give the certified RSS at the certified parameters
    at_cert = float((res(torch.tensor(certified, dtype=DT)) ** 2).sum())
    assert _lre(np.array(at_cert), np.array(rss_cert)) >= 10, (at_cert, rss_cert)
    # scipy, from NIST's second start, finds the certified minimum
    fit = _scipy_fit(res, rec["start2"])
    assert _lre(np.array(2 * fit.cost), np.array(rss_cert)) >= 10, (2 * fit.cost, rss_cert)
    assert _lre(fit.x, certified) >= 6, (fit.x, certified)


def test_nist_problems_have_both_starts():
    cases = lsq.nist_problems()
    assert len(cases) == 2 * len(NIST)
    higher = [c for c in cases if c.family == "nist-higher"]
    assert len(higher) == 16 and {c.start for c in higher} == {"start 1", "start 2"}


@pytest.mark.parametrize("name", [n for n, p in MGH.items() if p.x_min is not None])
def test_mgh_known_minimisers_attain_the_minimum(name):
    p = MGH[name]
    r = p.residual(torch.tensor(p.x_min, dtype=DT))
    assert r.shape == (p.m,)
    f = float((r**2).sum())
    assert f <= 1e-28 if p.f_min == 0 else f == pytest.approx(p.f_min, rel=1e-12)


@pytest.mark.parametrize("name", _params(sorted(lsq.MGH_MINIMA)))
def test_mgh_refined_minima_match_the_published_digits(name):
    published, refined = lsq.MGH_MINIMA[name]
    assert MGH[name].f_min == refined
    # the paper truncates to six significant digits: published ≤ refined < published + one unit in the 6th digit
    unit = 10.0 ** (math.floor(math.log10(published)) - 5)
    assert 0.0 <= refined - published < unit * (1 + 1e-9), (refined, published)
    # and scipy from the standard start reproduces the refined value
    p = MGH[name]
    fit = min((_scipy_fit(p.residual, p.x0, m) for m in ("lm", "trf")), key=lambda r: r.cost)
    assert 2 * fit.cost == pytest.approx(refined, rel=1e-9)


@pytest.mark.parametrize("name", [n for n in MGH if n.startswith("Linear")])
def test_mgh_linear_minima_in_closed_form(name):
    p = MGH[name]
    fit = _scipy_fit(p.residual, p.x0, "lm")
    assert 2 * fit.cost == pytest.approx(p.f_min, rel=1e-12)


#: a zero of the trigonometric function (n = 10) found by scipy from random starts; the standard start
#: leads to the local minimum 2.79506e-5 instead
TRIG_ZERO = (
    0.04649519,
    0.04768968,
    0.04902127,
    0.05052336,
    0.05224337,
    0.05425202,
    0.22713198,
    0.05967182,
    0.06368644,
    0.12952161,
)


@pytest.mark.parametrize("name", [n for n, p in MGH.items() if p.f_min == 0 and p.x_min is None])
def test_mgh_zero_minima_without_a_closed_form_minimiser_are_zeros(name):
    p = MGH[name]
    x0 = TRIG_ZERO if name.startswith("Trigonometric") else p.x0
    fit = _scipy_fit(p.residual, x0, "lm")
    assert 2 * fit.cost <= 1e-20


def test_mgh_shapes_and_starts():
    assert len(MGH) == 36
    for p in MGH.values():
        x0 = torch.tensor(p.x0, dtype=DT)
        r = p.residual(x0)
        assert r.shape == (p.m,) and p.n == len(p.x0) and p.m >= p.n, p.name
        assert torch.isfinite(r).all(), p.name
        jac = torch.func.jacrev(p.residual)(x0)
        assert jac.shape == (p.m, p.n) and torch.isfinite(jac).all(), p.name


def test_solved_means_within_a_relative_1e6_of_the_minimum():
    assert lsq.is_solved(1.0 + 0.9e-6, 1.0) and not lsq.is_solved(1.0 + 1.1e-6, 1.0)
    assert lsq.is_solved(0.5, 1.0)  # below a certified minimum still counts
    assert lsq.is_solved(1e-11, 0.0) and not lsq.is_solved(1e-9, 0.0)
    assert not lsq.is_solved(math.nan, 1.0) and not lsq.is_solved(math.inf, 0.0)


def test_unknown_nist_names_are_refused_by_name():
    with pytest.raises(ValueError, match="Rat99"):
        lsq.load_nist("Rat99")


def test_the_nist_data_ship_in_the_wheel():
    """pyproject's package data names the NIST files, so an installed package can load them."""
    tomllib = pytest.importorskip("tomllib")
    root = Path(__file__).resolve().parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    package = root / "difftune_torch" / "optim"
    shipped = {p for pattern in patterns["difftune_torch.optim"] for p in package.glob(pattern)}
    assert {package / "data" / "nist" / f"{n}.json" for n in NIST} <= shipped


def test_alm_solves_rosenbrock_from_the_problem_set():
    p = MGH["Rosenbrock"]
    x = torch.tensor(p.x0, dtype=DT, requires_grad=True)
    opt = dto.AdaptiveLevenbergMarquardt([x])
    for _ in range(100):
        opt.step(lambda: p.residual(x))
        if opt.last_step_info().status in ("converged", "stalled"):
            break
    assert opt.last_step_info().status == "converged"
    assert lsq.is_solved(float((p.residual(x.detach()) ** 2).sum()), p.f_min)
    torch.testing.assert_close(x.detach(), torch.tensor(p.x_min, dtype=DT), rtol=0, atol=1e-6)
