"""Ensemble tuning: members on the trial batch, each with its own model, and held-out members."""

import math

import pytest
import torch

from difftune_torch import build_tuner, compose
from difftune_torch.ensemble import MemberLoss
from difftune_torch.loss import TrackingLoss
from difftune_torch.systems.delayed import DelayedSystem
from difftune_torch.systems.parameters import ParameterStates

torch.set_default_dtype(torch.float64)

SHORT = ("experiment=dubins_circle", "experiment.duration=1.0", "logging=minimal", "delay_margin=0")
RANGES = (
    "experiment.ensemble.mass_scale=[0.7,1.3]",
    "experiment.ensemble.inertia_scale=[0.8,1.2]",
    "experiment.ensemble.delay_samples=[1,2]",
)


def _directional_errors(tuner, directions: int = 3) -> list[float]:
    """|gᵀd − central difference of the simulated loss| / |gᵀd| along random unit directions."""
    controller = tuner.controller
    theta = controller.gains_vector()
    grad = tuner.evaluate().sensitivities.grad.sum(0)
    generator = torch.Generator().manual_seed(0)
    errors = []
    h = 1e-5 * float(theta.norm())
    for _ in range(directions):
        d = torch.randn(theta.shape, generator=generator)
        d = d / d.norm()
        controller.set_gains_vector(theta + h * d)
        up = float(tuner.rollout_loss())
        controller.set_gains_vector(theta - h * d)
        down = float(tuner.rollout_loss())
        controller.set_gains_vector(theta)
        analytic = float(grad @ d)
        errors.append(abs(analytic - (up - down) / (2 * h)) / abs(analytic))
    return errors


def test_each_members_sensitivities_are_the_exact_derivatives_of_its_delayed_plant():
    # members with scaled mass and inertia and delays of 1-2 samples, the model the plant's own RK4 step:
    # the gradient of the members' mean loss agrees with central differences of the simulated loss
    experiment, tuner = build_tuner(compose(*SHORT, "experiment.ensemble.members=3", *RANGES, "optimizer=gn"))
    assert isinstance(experiment.model, DelayedSystem) and isinstance(experiment.model.system, ParameterStates)
    assert [m.delay for m in experiment.members][1:] != [0, 0]
    assert max(_directional_errors(tuner)) < 1e-6


def test_the_worst_k_objective_has_the_worst_members_gradient():
    _, tuner = build_tuner(compose(*SHORT, "experiment.ensemble.members=3", *RANGES, "experiment.ensemble.worst=1"))
    assert max(_directional_errors(tuner)) < 1e-6


def test_member_weights_are_the_mean_or_the_worst_k():
    loss = MemberLoss([1.0], members=4, worst=2)
    weights = loss.member_weights(torch.tensor([1.0, 4.0, 3.0, 2.0]))
    assert weights.tolist() == [0.0, 0.5, 0.5, 0.0]
    assert MemberLoss([1.0], members=4).member_weights(torch.ones(4)).tolist() == [0.25] * 4
    with pytest.raises(ValueError, match="worst"):
        MemberLoss([1.0], members=2, worst=3)


def test_the_mean_over_members_is_the_tuned_loss_and_member_zero_is_nominal():
    experiment, tuner = build_tuner(compose(*SHORT, "experiment.ensemble.members=3", *RANGES))
    evaluation = tuner.evaluate()
    plain = TrackingLoss(experiment.loss.state_weights)  # each member's own loss, unweighted
    assert float(evaluation.sensitivities.loss.sum()) == pytest.approx(float(plain(evaluation.trajectory).mean()))
    assert experiment.members[0].scales == {} and experiment.members[0].delay == 0
    nominal_rmse = float(tuner.evaluate().sensitivities.rmse[0])
    _, plain = build_tuner(compose(*SHORT))
    assert nominal_rmse == pytest.approx(float(plain.evaluate().sensitivities.rmse[0]), rel=1e-12)


def test_one_member_is_the_nominal_problem_unchanged():
    experiment, _ = build_tuner(compose(*SHORT, *RANGES))
    assert experiment.members is None and experiment.model.state_dim == 5


def test_heldout_members_are_fresh_and_the_same_whatever_the_member_count():
    one, _ = build_tuner(compose(*SHORT, *RANGES, "experiment.ensemble.heldout=4"))
    three, _ = build_tuner(compose(*SHORT, *RANGES, "experiment.ensemble.heldout=4", "experiment.ensemble.members=3"))
    gains = one.controller.gains_vector()
    first, second = one.heldout(gains), three.heldout(gains)
    assert first == second
    assert first["members"] == 4 and first["diverged"] == 0 and math.isfinite(first["worst_rmse"])
    assert first["worst_rmse"] >= first["mean_rmse"]
    # large gains diverge under delay: a diverged member makes the worst RMSE None (inf) and is counted
    diverged = one.heldout(torch.tensor([100.0, 400.0, 100.0, 400.0]))
    assert diverged["diverged"] > 0 and diverged["worst_rmse"] is None


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (("experiment.ensemble.members=2", "trials=2"), "trials"),
        (("experiment.ensemble.members=0",), "experiment.ensemble.members"),
        (("experiment.ensemble.members=2", "experiment.ensemble.worst=3"), "experiment.ensemble.worst"),
        (("experiment.ensemble.delay_samples=[2,1]",), "experiment.ensemble.delay_samples"),
        (("experiment.ensemble.mass_scale=[0,1]",), "experiment.ensemble.mass_scale"),
        (("experiment.plant.delay=-1",), "experiment.plant.delay"),
        (("delay_margin=-1",), "delay_margin"),
    ],
)
def test_bad_ensemble_settings_name_their_key(overrides, key):
    with pytest.raises(ValueError, match=f"config error at '{key}'"):
        compose(*SHORT[:-1], *overrides)


def test_an_ensemble_with_an_estimator_is_refused():
    with pytest.raises(ValueError, match="experiment.estimator"):
        compose("experiment=dubins_circle_noisy", "experiment.ensemble.members=2")


def test_an_ensemble_run_reports_the_heldout_members_and_the_nominal_rmse(tmp_path):
    import json

    from difftune_torch.runner import run_experiment

    overrides = (*SHORT, "iterations=1", "experiment.ensemble.members=2", "experiment.ensemble.heldout=3", *RANGES)
    run_experiment(compose(*overrides), tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert set(written["heldout"]) == {"initial", "final"}
    for record in written["heldout"].values():
        assert set(record) >= {"mean_rmse", "worst_rmse", "diverged"} and record["members"] == 3
    assert written["initial_rmse_nominal"] != pytest.approx(written["initial_rmse"])  # member 1 differs
    assert len(written["members"]) == 2 and written["members"][0] == {"scales": {}, "values": {}, "delay": 0}
