"""RunOptions is the one source of the trial count, per-trial gains and compile: the rollout, the EKF loop
and the Tuner read it; without it each derives it once, the same way (RunOptions.infer)."""

from __future__ import annotations

import pytest
import torch

from difftune_torch import RunOptions, build_tuner, compose
from difftune_torch.estimation import EstimatedClosedLoop, ExtendedKalmanFilter, NoiseStream, StateSensor
from difftune_torch.rollout import DiscretePlant, rollout
from difftune_torch.tuner import Tuner
from tests.dubins_setup import dubins_problem


def _sgd(controller):
    return torch.optim.SGD(controller.parameters(), lr=1e-3)


def test_options_validate_their_fields():
    with pytest.raises(ValueError, match="trials must be an integer >= 1, got 0"):
        RunOptions(trials=0)
    with pytest.raises(ValueError, match="trials must be an integer >= 1, got True"):
        RunOptions(trials=True)
    with pytest.raises(ValueError, match="per_trial must be a bool, got 1"):
        RunOptions(trials=2, per_trial=1)


def test_infer_reads_the_trials_from_the_tensors_and_per_trial_from_the_controller():
    _, controller, times, reference, x0, _ = dubins_problem(duration=0.1)
    assert RunOptions.infer(controller, x0, reference) == RunOptions(1, False, False)
    assert RunOptions.infer(controller, x0.expand(3, -1), reference, compile=True) == RunOptions(3, False, True)
    controller.batch_gains(2)
    assert RunOptions.infer(controller, x0, reference) == RunOptions(2, True, False)
    with pytest.raises(ValueError, match="inconsistent trial counts"):
        RunOptions.infer(controller, x0.expand(3, -1), reference)


def test_checked_names_what_disagrees():
    _, controller, times, reference, x0, _ = dubins_problem(duration=0.1)
    with pytest.raises(ValueError, match=r"per_trial=True.*the controller, which has shared gains.*batch_gains"):
        RunOptions(trials=2, per_trial=True).checked(controller, x0, reference)
    with pytest.raises(ValueError, match=r"trials=3.*x0 has 2 trials"):
        RunOptions(trials=3).checked(controller, x0.expand(2, -1), reference)
    controller.batch_gains(2)
    with pytest.raises(ValueError, match=r"trials=3, per_trial=True.*gains for 2 trial\(s\)"):
        RunOptions(trials=3, per_trial=True).checked(controller, x0, reference)
    options = RunOptions(trials=2, per_trial=True)
    assert options.checked(controller, x0.expand(2, -1), reference) is options


def test_the_rollout_simulates_the_options_trials():
    model, controller, times, reference, x0, _ = dubins_problem(duration=0.1)
    plant = DiscretePlant(model)
    shared = rollout(plant, controller, reference, x0, times, options=RunOptions(trials=3))
    assert shared.states.shape == (3, times.shape[0], 5)  # without options: one trial, from x0's shape
    assert rollout(plant, controller, reference, x0, times).states.shape == (1, times.shape[0], 5)
    torch.testing.assert_close(shared.states, shared.states[:1].expand(3, -1, -1), rtol=0, atol=0)


def test_the_tuner_reads_its_options_and_checks_them():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.1)
    controller.batch_gains(2)
    options = RunOptions(trials=2, per_trial=True)
    tuner = Tuner(model, controller, reference, times, x0.expand(2, -1), loss, _sgd(controller), options=options)
    assert tuner.options is options and tuner.per_trial and tuner.simulate().states.shape[0] == 2
    with pytest.raises(ValueError, match=r"Tuner: RunOptions\(trials=2, per_trial=False.*gains for 2 trial"):
        Tuner(model, controller, reference, times, x0, loss, _sgd(controller), options=RunOptions(trials=2))
    with pytest.raises(ValueError, match="Tuner: compile=True disagrees with options"):
        Tuner(model, controller, reference, times, x0, loss, _sgd(controller), compile=True, options=options)
    inferred = Tuner(model, controller, reference, times, x0, loss, _sgd(controller))  # the old signature
    assert inferred.options == options


def test_the_ekf_loop_reads_the_trials_from_its_options():
    model, controller, times, reference, x0, _ = dubins_problem(duration=0.1)
    sensor = StateSensor([0, 1, 2, 3, 4], [0.02] * 5, angle_indices=(2,))
    ekf = ExtendedKalmanFilter(model, sensor, [1e-4] * 5, 1e-3)
    plant = DiscretePlant(model)
    with pytest.raises(ValueError, match=r"noise stream for 2 trial\(s\), but RunOptions\(trials=3"):
        EstimatedClosedLoop(plant, ekf, reference, times, x0, NoiseStream(0, 2), options=RunOptions(trials=3))
    with pytest.raises(ValueError, match="compile=True disagrees"):
        EstimatedClosedLoop(plant, ekf, reference, times, x0, NoiseStream(0, 3), compile=True, options=RunOptions(3))
    loop = EstimatedClosedLoop(plant, ekf, reference, times, x0, NoiseStream(0, 3), options=RunOptions(trials=3))
    assert loop(controller).states.shape[0] == 3
    controller.batch_gains(3)
    with pytest.raises(ValueError, match="does not fit the controller"):
        loop(controller)  # per-trial gains, but the options say shared


def test_the_builder_hands_one_options_object_to_the_tuner_and_the_estimator():
    experiment, tuner = build_tuner(compose("experiment=dubins_circle_noisy", "trials=2", "experiment.duration=0.1"))
    assert experiment.options == RunOptions(trials=2, per_trial=True, compile=False)
    assert tuner.options is experiment.options and experiment.simulate.options is experiment.options
    assert tuner.per_trial and experiment.controller.num_trials == 2


def test_the_per_trial_key_shares_the_gains_of_several_trials_when_false():
    assert RunOptions.from_config(compose("trials=3")).per_trial
    assert not RunOptions.from_config(compose("trials=1")).per_trial
    shared = RunOptions.from_config(compose("trials=3", "per_trial=false"))
    assert shared.trials == 3 and not shared.per_trial
    experiment, tuner = build_tuner(compose("trials=3", "per_trial=false", "experiment.duration=0.1"))
    assert experiment.controller.num_trials is None and experiment.x0.shape[0] == 3
