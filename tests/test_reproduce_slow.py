"""The paper's numbers, rerun (minutes each): ``pytest -m slow tests/test_reproduce_slow.py``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import difftune_torch
from difftune_torch.runner import run_experiment

RESULTS = Path(__file__).resolve().parent.parent / "results" / "paper"
QUIET = ["logging.tensorboard=false", "logging.figures=false", "logging.progress=false", "logging.checkpoint=false"]


def _run(*overrides: str) -> dict:
    return run_experiment(difftune_torch.compose(*overrides, *QUIET), None)


@pytest.mark.slow
def test_dubins_ls_paper_stops_at_the_first_rise_near_table_1():
    r = _run("experiment=dubins_circle", "optimizer=ls_paper")
    assert r["status"] == "stalled" and r["iterations"] < 100  # the literal stop rule fired on a rise
    assert r["final_rmse"] == pytest.approx(8.5e-5, rel=0.15)


@pytest.mark.slow
def test_quad_circle_gn_paper_reproduces_the_pattern_of_a1():
    r = _run("experiment=quad_circle", "optimizer=gn_paper", "iterations=100", "compile=true")
    assert r["status"] == "max_iterations" and r["iterations"] == 100  # no divergence
    lm = json.loads((RESULTS / "quad_circle" / "lm_paper.json").read_text())
    assert r["final_rmse"] <= lm["final_rmse"]
    k_x, k_R, k_Omega = r["gains"]["k_x"], r["gains"]["k_R"], r["gains"]["k_Omega"]
    assert 60 <= k_x[0] <= 130
    assert k_R[2] < 8.81  # lowered
    assert k_Omega[2] == pytest.approx(0.5)  # at the bound


@pytest.mark.slow
@pytest.mark.parametrize("case, paper", [("quad_circle", 0.119), ("quad_figure8", 0.291)])
def test_quad_ls_paper_is_table_1_within_15_percent(case, paper):
    r = _run(f"experiment={case}", "optimizer=ls_paper", "iterations=100", "compile=true")
    assert r["final_rmse"] == pytest.approx(paper, rel=0.15)
