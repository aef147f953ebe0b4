"""Golden results of the presets through the runner (compose + run_experiment): the numbers stay put.

The stored values were produced by this code on the CPU in float64 (one thread); a change
that moves them must say why. Every run pins ``experiment.model_step=system`` (the paper's
mixed setup: the system's own discrete step for the sensitivities beside the RK4 plant),
whatever the presets' default, and ``delay_margin=0`` (the numbers predate the delay margin that
the non-paper presets keep; with it the LS run stops at the margin instead). The short runs are in
the default suite; the full Dubins LS run and the longer quadrotor GD run are ``slow``.
"""

from __future__ import annotations

import pytest

from difftune_torch import compose
from difftune_torch.runner import run_experiment

REL = 1e-9  # the same arithmetic every time; room only for a different BLAS summation order


def _run(*overrides: str) -> dict:
    return run_experiment(compose(*overrides, "experiment.model_step=system", "logging=minimal", "delay_margin=0"))


def test_quadrotor_gd_two_iterations_on_one_second_of_the_circle():
    summary = _run("experiment=quad_circle", "optimizer=gd", "iterations=2", "experiment.duration=1.0")
    assert summary["rmse_history"] == pytest.approx(
        [0.7163910733412283, 0.7155161225248726, 0.714631532625264], rel=REL
    )
    assert summary["loss_history"] == pytest.approx(
        [205.79968415516188, 205.2972919588044, 204.78998919635586], rel=REL
    )
    assert summary["gains"]["k_x"] == pytest.approx(
        [16.00038321203301, 16.013897143806528, 16.000149085453867], rel=REL
    )
    assert summary["gains"]["k_Omega"] == pytest.approx(
        [2.5027247888883504, 2.53494935542491, 2.5400593688553865], rel=REL
    )
    assert (summary["status"], summary["steps"]["accepted"]) == ("max_iterations", 2)


def test_dubins_ls_first_five_iterations():
    summary = _run("experiment=dubins_circle", "optimizer=ls", "iterations=5")
    assert summary["rmse_history"] == pytest.approx(
        [
            0.06154611247869562,
            0.04665908336451628,
            0.0353834071452527,
            0.02663475609241043,
            0.02101919936308811,
            0.0156670608654412,
        ],
        rel=REL,
    )
    assert summary["gains"] == pytest.approx(
        {
            "k_p": 19.621428227086046,
            "k_v": 18.843761686925525,
            "k_psi": 14.486076871552802,
            "k_omega": 15.903901681739079,
        },
        rel=REL,
    )
    assert summary["steps"] == {"accepted": 5, "rejected": 0, "converged": 0}


@pytest.mark.slow
def test_dubins_ls_preset_run_stalls_after_45_iterations_at_the_papers_level():
    summary = _run("experiment=dubins_circle", "optimizer=ls")
    assert summary["iterations"] == 45
    assert summary["final_rmse"] == pytest.approx(7.805587542098704e-05, rel=1e-6)
    assert summary["status"] == "stalled" and "model_step=plant" in summary["message"]


@pytest.mark.slow
def test_quadrotor_gd_preset_two_iterations():
    summary = _run("experiment=quad_circle", "optimizer=gd", "iterations=2")
    assert summary["rmse_history"] == pytest.approx(
        [0.28191976876852287, 0.28057267163089256, 0.27921500222982965], rel=REL
    )
    assert summary["gains"]["k_v"] == pytest.approx([5.604176844271977, 5.652297795875995, 5.600866554388798], rel=REL)


@pytest.mark.slow
def test_the_default_run_converges_at_the_stability_limit_it_keeps():
    # python -m difftune_torch: the Dubins car, LS, the plant's own RK4 step. k_v and k_omega run into the
    # sampled-data limit 2/dt; the tuner keeps it (a bound where a step crossed it), where the projected
    # gradient is zero: converged (gtol) at iteration 41, RMSE 0.06155 -> 9.92e-07 m.
    summary = run_experiment(compose("logging=minimal"))
    assert (summary["status"], summary["stop_test"]) == ("converged", "gtol"), summary["message"]
    assert summary["final_rmse"] <= 0.2 * summary["initial_rmse"]
    assert summary["iterations"] == 41
    assert summary["final_rmse"] == pytest.approx(9.922414154316012e-07, rel=1e-6)
    assert summary["rollouts"] == summary["propagations"] == 42
    assert "stability limit the tuner keeps" in summary["message"]
