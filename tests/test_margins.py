"""Stability margins measured on the plant, and the delay margin the tuner keeps."""

import math

import pytest
import torch

from difftune_torch import compose
from difftune_torch.builder import build_experiment
from difftune_torch.delayed_plant import delayed_rollout
from difftune_torch.margins import DelayMarginGuard, holding_threshold, stability_margins, tracking_rmse
from difftune_torch.runner import run_experiment

torch.set_default_dtype(torch.float64)

#: The tuned gains of ``python -m difftune_torch delay_margin=0``: k_v and k_omega at the sampled-data limit 2/dt.
CLIFF = torch.tensor([105.08822276740797, 199.99998116300313, 103.38437728942573, 199.9999002502249])


@pytest.fixture(scope="module")
def experiment():
    return build_experiment(compose("experiment=dubins_circle", "logging=minimal"))


def _rmse(e, gains, delay):
    controller = type(e.controller)()
    controller.set_gains_vector(gains)
    return float(tracking_rmse(e.loss, delayed_rollout(e.plant, controller, e.reference, e.x0, e.times, delay))[0])


def test_the_margins_are_where_the_loop_stops_holding(experiment):
    e = experiment
    gains = torch.tensor([20.0, 20.0, 20.0, 20.0])
    margins = stability_margins(e.plant, e.controller, e.reference, e.x0, e.times, e.loss, gains=gains, max_delay=4)
    threshold = margins.threshold
    assert threshold == pytest.approx(2 * margins.rmse)
    assert 1 <= margins.delay_margin_samples <= 4
    for delay in range(margins.delay_margin_samples + 1):
        assert _rmse(e, gains, delay) <= threshold
    if margins.delay_margin_samples < 4:
        assert not _rmse(e, gains, margins.delay_margin_samples + 1) <= threshold
    lower, upper = margins.gain_margin_lower, margins.gain_margin_upper
    assert lower < 1 < upper
    resolution = 2.0 ** (1 / 32)  # two rounds of 8ths of an octave: brackets of 2^(1/64)
    assert _rmse(e, gains * upper, 0) <= threshold and not _rmse(e, gains * upper * resolution, 0) <= threshold
    assert _rmse(e, gains * lower, 0) <= threshold and not _rmse(e, gains * lower / resolution, 0) <= threshold
    assert margins.spectral_radius_max is None  # no model given


def test_gains_at_the_sampled_data_limit_have_no_margin(experiment):
    e = experiment
    margins = stability_margins(
        e.plant, e.controller, e.reference, e.x0, e.times, e.loss, gains=CLIFF, model=e.model, initial_rmse=0.0615
    )
    assert margins.delay_margin_samples == 0
    assert margins.gain_margin_upper == 1.0
    assert margins.spectral_radius_max == pytest.approx(1.0, abs=1e-9)
    assert margins.threshold == pytest.approx(0.00615)  # 0.1 x the initial RMSE, above 2 x its own
    record = margins.as_dict()
    assert set(record) >= {"delay_margin_samples", "gain_margin", "spectral_radius_max"}


def test_the_threshold_is_twice_the_rmse_or_a_tenth_of_the_initial():
    rmse = torch.tensor([0.01, 0.001])
    assert holding_threshold(rmse, 0.05).tolist() == pytest.approx([0.02, 0.005])


def test_the_guard_keeps_moderate_gains_and_refuses_the_cliff(experiment):
    e = experiment
    guard = DelayMarginGuard(e.plant, e.controller, e.reference, e.x0, e.times, e.loss, 1)
    assert guard.start(e.controller.gains_vector()).tolist() == [True]
    assert guard.keeps(torch.stack([torch.tensor([20.0, 20.0, 20.0, 20.0]), CLIFF])).tolist() == [True, False]
    with pytest.raises(ValueError, match="required"):
        DelayMarginGuard(e.plant, e.controller, e.reference, e.x0, e.times, e.loss, 0)


@pytest.mark.slow
def test_the_quickstart_keeps_one_sample_of_delay_margin_and_without_it_reaches_the_cliff():
    kept = run_experiment(compose("logging=minimal", "logging.margins=true"))
    cliff = run_experiment(compose("logging=minimal", "logging.margins=true", "delay_margin=0"))
    assert kept["margins"]["final"]["delay_margin_samples"] >= 1
    assert kept["final_rmse"] <= 0.2 * kept["initial_rmse"]
    assert (kept["status"], kept["stop_test"]) == ("converged", "gtol") and "delay margin" in kept["message"]
    assert cliff["margins"]["final"]["delay_margin_samples"] == 0
    assert math.isclose(cliff["gains"]["k_v"], 200.0, rel_tol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("trials", [1, 2])
def test_gauss_newton_stops_at_the_delay_margin_instead_of_the_cliff(trials):
    # GN's undamped steps run to the sampled-data limit within a few iterations; with delay_margin=1 the
    # step that would lose the margin is shortened, and the direction no halving admits becomes a kept bound
    overrides = ["experiment=dubins_circle", "optimizer=gn", "iterations=12", "experiment.duration=2.0"]
    overrides += ["logging=minimal", f"trials={trials}"]
    kept = run_experiment(compose(*overrides))
    free = run_experiment(compose(*overrides, "delay_margin=0"))
    assert kept["status"] != "diverged" and kept["frozen_trials"] == 0
    e = build_experiment(compose(*overrides))
    guard = DelayMarginGuard(e.plant, type(e.controller)(), e.reference, e.x0, e.times, e.loss, 1)
    guard.start(e.controller.gains_vector()[:1] if trials > 1 else e.controller.gains_vector())

    def flat(gains):
        return torch.tensor([gains[n] if trials == 1 else gains[n][0] for n in ("k_p", "k_v", "k_psi", "k_omega")])

    assert guard.keeps(flat(kept["gains"])).tolist() == [True]
    assert guard.keeps(flat(free["gains"])).tolist() == [False]


def test_a_run_writes_the_margins_to_results_tensorboard_and_the_summary_line(tmp_path):
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from difftune_torch.app import _margins_line

    cfg = compose("experiment.duration=1.0", "iterations=1", "logging.figures=false", "logging.checkpoint=false")
    summary = run_experiment(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    for key in ("initial", "final"):
        record = written["margins"][key]
        assert set(record) >= {"delay_margin_samples", "gain_margin", "spectral_radius_max"}
        assert record["delay_margin_samples"] >= 1 and record["gain_margin"]["lower"] < 1
    assert written["initial_rmse_nominal"] == pytest.approx(written["initial_rmse"])
    assert written["final_rmse_nominal"] == pytest.approx(written["final_rmse"])
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    delays = [(e.step, e.value) for e in events.Scalars("margins/delay_margin_samples")]
    assert delays == [
        (0, summary["margins"]["initial"]["delay_margin_samples"]),
        (1, summary["margins"]["final"]["delay_margin_samples"]),
    ]
    assert _margins_line(summary).startswith("margins (initial -> tuned): delay ")
