import pytest
import torch
from hydra import compose, initialize_config_dir

from difftune_torch.builder import build_experiment
from difftune_torch.config import register_configs
from difftune_torch.estimation import (
    EstimatedClosedLoop,
    ExtendedKalmanFilter,
    NoiseStream,
    StateSensor,
    TrueRMSERecorder,
    true_rmse,
)
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.systems import DubinsCar
from difftune_torch.tuner import Tuner
from tests.dubins_setup import dubins_problem

CONFIGS = str(__import__("pathlib").Path(__file__).resolve().parents[2] / "configs")


def _loop(model, times, reference, x0, trials, std=0.02, seed=0, plant_model=None, offset=0):
    sensor = StateSensor([0, 1, 2, 3, 4], [std] * 5, angle_indices=(2,))
    ekf = ExtendedKalmanFilter(model, sensor, [1e-4, 1e-4, 1e-4, 1e-3, 1e-3], 1e-3)
    plant = ODEPlant(plant_model if plant_model is not None else model)
    return EstimatedClosedLoop(plant, ekf, reference, times, x0, NoiseStream(seed, trials, trial_offset=offset))


def test_controller_sees_estimate_plant_evolves_truth():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.5)
    traj = _loop(model, times, reference, x0, 2)(controller)
    assert traj.true_states is not None
    assert not torch.allclose(traj.states, traj.true_states)
    # the recorded controls are the controller's at the *estimates*
    u0 = controller(traj.states[:, 3], {k: v[:, 3] for k, v in traj.reference.items()})
    torch.testing.assert_close(traj.controls[:, 3], u0)
    # and the truth is the plant driven by those controls
    plant = ODEPlant(model)
    x1 = plant.advance(traj.true_states[:, 3], traj.controls[:, 3], times[3], times[4])
    torch.testing.assert_close(traj.true_states[:, 4], x1)


def test_tiny_noise_reproduces_full_state_feedback():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.5)
    noisy = _loop(model, times, reference, x0, 1, std=1e-9)(controller)
    clean = rollout(ODEPlant(model), controller, reference, x0, times)
    torch.testing.assert_close(noisy.true_states, clean.states, atol=1e-6, rtol=0)


def test_trial_reproduces_alone_and_in_a_batch():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.3)
    batch = _loop(model, times, reference, x0, 3, seed=4)(controller)
    alone = _loop(model, times, reference, x0, 1, seed=4, offset=2)(controller)
    torch.testing.assert_close(alone.states[0], batch.states[2])
    torch.testing.assert_close(alone.true_states[0], batch.true_states[2])


def test_noisy_tuning_lowers_estimated_and_true_error():
    model, controller, times, reference, x0, loss = dubins_problem(duration=1.0)
    controller.batch_gains(2)
    optimizer = torch.optim.SGD(controller.gain_param_groups(), lr=2.0)
    loop = _loop(model, times, reference, x0, 2, std=0.005)
    tuner = Tuner(model, controller, reference, times, x0.expand(2, -1).clone(), loss, optimizer, simulate=loop)
    recorder = TrueRMSERecorder(loss)
    result = tuner.run(3, callback=recorder)
    assert recorder.history.shape == (4, 2)
    assert (result.loss_history[-1] < result.loss_history[0]).all()
    assert (recorder.history[-1] < recorder.history[0]).all()
    summary = recorder.summary()
    assert set(summary) >= {"true_rmse_history", "initial_true_rmse", "final_true_rmse", "final_true_rmse_std"}
    # the tuner's RMSE is the estimated one, not the truth
    assert not torch.allclose(result.rmse_history[-1], recorder.history[-1])
    torch.testing.assert_close(recorder.history[-1], true_rmse(tuner.evaluate().trajectory, loss))


def test_model_mismatch_plant_uses_nominal_jacobians():
    # plant: mass +20 %; the filter and the sensitivities use the nominal model
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.5)
    heavy = DubinsCar(mass=1.2, inertia=1.0)
    traj = _loop(model, times, reference, x0, 1, std=1e-6, plant_model=heavy)(controller)
    nominal = _loop(model, times, reference, x0, 1, std=1e-6)(controller)
    assert (traj.true_states - nominal.true_states).abs().max() > 1e-4


def test_presets_build_the_estimator():
    register_configs()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(
            "config", overrides=["experiment=dubins_circle_noisy", "trials=2", "seed=3", "experiment.duration=0.2"]
        )
        experiment = build_experiment(cfg)
        assert isinstance(experiment.simulate, EstimatedClosedLoop)
        assert experiment.simulate.noise.seed == 3 and experiment.simulate.noise.num_trials == 2
        traj = experiment.simulate(experiment.controller)
        assert traj.true_states.shape == traj.states.shape == (2, 21, 5)
        for name in ("quad_circle_noisy", "quad_figure8_noisy"):
            cfg = compose("config", overrides=[f"experiment={name}"])
            assert cfg.experiment.estimator.sensor.position_std == 0.014
            assert cfg.experiment.name == name
            assert cfg.experiment.dt == 0.0025  # the noise-free preset underneath


@pytest.mark.parametrize("jacobian_every", [1, 3])
def test_compiled_loop_matches_eager_and_follows_gain_changes(jacobian_every):
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.3)
    controller.batch_gains(2)

    def loop(compile):
        sensor = StateSensor([0, 1, 2, 3, 4], [0.02] * 5, angle_indices=(2,))
        ekf = ExtendedKalmanFilter(model, sensor, [1e-4, 1e-4, 1e-4, 1e-3, 1e-3], 1e-3)
        return EstimatedClosedLoop(
            ODEPlant(model),
            ekf,
            reference,
            times,
            x0.expand(2, 5),
            NoiseStream(7, 2),
            jacobian_every=jacobian_every,
            compile=compile,
        )

    eager, compiled = loop(False), loop(True)
    for gains in ([[5.0, 5.0, 5.0, 5.0], [8.0, 2.0, 4.0, 6.0]], [[6.0, 4.0, 5.0, 3.0], [7.0, 7.0, 2.0, 5.0]]):
        controller.set_gains_vector(torch.tensor(gains))
        want, got = eager(controller), compiled(controller)
        for name in ("states", "true_states", "controls"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=1e-10)
        torch.testing.assert_close(compiled.last_covariances, eager.last_covariances, rtol=0, atol=1e-12)


def test_compiled_loop_needs_a_plant_step_function():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.1)
    sensor = StateSensor([0, 1, 2, 3, 4], [0.02] * 5, angle_indices=(2,))
    ekf = ExtendedKalmanFilter(model, sensor, 1e-3, 1e-3)
    with pytest.raises(ValueError, match="step_function"):
        EstimatedClosedLoop(ODEPlant(model, "dopri5"), ekf, reference, times, x0, NoiseStream(0, 1), compile=True)
