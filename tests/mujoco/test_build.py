"""experiment.mujoco: the presets, a user's model by path, and bad input named before any computation."""

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from difftune_torch import build_tuner, check_sensitivities, compose
from difftune_torch.builder import build_experiment
from difftune_torch.controllers.base import Controller
from difftune_torch.mujoco import JointPD, MuJoCoPlant, MuJoCoSystem
from difftune_torch.mujoco.build import _refuse_options

USER_ARM = Path(__file__).parent / "data" / "user_arm.xml"


class OneOutput(Controller):
    """A controller with one output, for a model with two actuators."""

    def __init__(self, system, **options) -> None:
        super().__init__()
        self.add_gain("k", 1.0, lower=0.0)

    def forward(self, x, ref):
        return self.k * x[..., :1]


def test_the_arm_preset_builds_the_mujoco_problem():
    experiment = build_experiment(compose("experiment=mujoco_arm"))
    assert isinstance(experiment.model, MuJoCoSystem) and experiment.model.substeps == 5
    assert isinstance(experiment.plant, MuJoCoPlant) and isinstance(experiment.controller, JointPD)
    assert experiment.times.shape == (401,) and experiment.x0.tolist() == [0.0, 0.0, 0.0, 0.0]
    assert experiment.loss.weighted_indices(4)[0].tolist() == [0, 1]  # shoulder and elbow positions
    assert experiment.reference["state"].shape == (401, 4)


def test_a_users_model_by_path_gets_its_pd_gains_reference_and_loss_from_the_model():
    cfg = compose("experiment=mujoco_arm", f"experiment.mujoco.xml={USER_ARM}")
    experiment = build_experiment(cfg)
    assert experiment.model.substeps == 2  # 0.01 s / 5 ms
    assert experiment.controller.joint_names == ["hip", "knee"]
    assert experiment.reference["q_d"].shape == (401, 2)
    assert experiment.model.model.opt.integrator == 1  # RK4


def sensitivity_check(preset: str, *overrides: str):
    experiment, _ = build_tuner(compose(f"experiment={preset}", *overrides))
    return check_sensitivities(
        experiment.model,
        experiment.controller,
        experiment.reference,
        experiment.times,
        experiment.x0,
        experiment.loss,
        directions=3,
    )


@pytest.mark.parametrize("preset", ["mujoco_arm", "mujoco_quadrotor"])
def test_sensitivities_match_central_differences_of_the_mujoco_rollout_loss(preset):
    check = sensitivity_check(preset, "experiment.duration=1.0")
    assert check.passed and check.max_error <= 1e-5, str(check)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["mujoco_arm", "mujoco_quadrotor"])
def test_sensitivities_match_central_differences_over_the_presets_whole_horizon(preset):
    check = sensitivity_check(preset)
    assert check.passed and check.max_error <= 1e-5, str(check)
    print(f"{preset}: {check}")


def test_trials_with_randomised_masses_get_models_of_their_own():
    cfg = compose("experiment=mujoco_arm", "trials=3", "experiment.mujoco.mass_spread=0.2", "experiment.duration=0.5")
    experiment = build_experiment(cfg)
    masses = [model.body_mass[1] for model in experiment.model.trial_models]
    assert len(set(masses)) == 3 and all(0.8 * 1.2 <= m <= 1.2 * 1.2 for m in masses)
    assert experiment.model.model.body_mass[1] == pytest.approx(1.2)
    nominal = experiment.nominal  # the margins are measured on the nominal model, batched as they need
    assert nominal.model.trial_models is None and nominal.plant.system is nominal.model


@pytest.mark.parametrize(
    ("overrides", "key", "message"),
    [
        (
            ["experiment.mujoco.xml=/nowhere/robot.xml"],
            "experiment.mujoco.xml",
            "no MuJoCo model at '/nowhere/robot.xml'",
        ),
        (["experiment.dt=0.011"], "experiment.dt", "not a multiple of the model's timestep 0.002"),
        (["experiment.mujoco.substeps=4"], "experiment.mujoco.substeps", "experiment.dt=0.01 s rules"),
        (["compile=true"], "compile", "compile=true cannot apply to a MuJoCo plant"),
        (
            ["experiment.controller._target_=tests.mujoco.test_build.OneOutput"],
            "experiment.controller",
            r"gives \(1,\) controls, the model has 2 actuators \(shoulder_motor, elbow_motor\)",
        ),
        (["+experiment.mujoco.weights.wrist=1.0"], "experiment.mujoco.weights", "no state is named 'wrist'"),
        (["experiment.x0=[0.0, 0.0]"], "experiment.x0", "the model's state .* has 4"),
        (["experiment.ensemble.mass_scale=[0.8,1.2]"], "experiment.ensemble.mass_scale", "cannot apply to a MuJoCo"),
        (["+experiment.ensemble.parameters.g=[9,10]"], "experiment.ensemble.parameters.g", "cannot apply to a MuJoCo"),
    ],
)
def test_bad_input_is_named_before_any_computation(overrides, key, message):
    with pytest.raises(ValueError, match=rf"config error at '{key}': .*{message}"):
        build_experiment(compose("experiment=mujoco_arm", *overrides))


def test_a_model_mujoco_cannot_parse_is_named_with_its_path_and_message(tmp_path):
    bad = tmp_path / "robot.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='sphere'/></body></worldbody></mujoco")
    with pytest.raises(
        ValueError, match=r"config error at 'experiment.mujoco.xml': MuJoCo cannot load '.*robot.xml': "
    ):
        build_experiment(compose("experiment=mujoco_arm", f"experiment.mujoco.xml={bad}"))


def test_without_actuated_joints_the_weights_must_be_named():
    from difftune_torch.mujoco.build import default_weights
    from difftune_torch.mujoco.system import load_model

    with pytest.raises(ValueError, match="config error at 'experiment.mujoco.weights': is empty"):
        default_weights(load_model("quadrotor.xml"))
    cfg = compose("experiment=mujoco_arm", "+experiment.mujoco.weights.elbow_vel=0.5")
    assert build_experiment(cfg).loss.weighted_indices(4)[0].tolist() == [3]


def test_device_cuda_is_refused_by_name():
    cfg = compose("experiment=mujoco_arm")
    cfg = OmegaConf.merge(cfg, {"device": "cuda"})  # past validate, which needs a GPU to accept it
    with pytest.raises(ValueError, match="config error at 'device': device=cuda cannot apply to a MuJoCo plant"):
        _refuse_options(cfg)


def test_a_mujoco_tuner_runs_an_iteration():
    experiment, tuner = build_tuner(compose("experiment=mujoco_arm", "optimizer=alm", "experiment.duration=1.0"))
    result = tuner.run(2)
    assert torch.isfinite(result.loss_history).all() and result.loss_history[-1] < result.loss_history[0]


def test_trials_with_models_of_their_own_pass_the_model_check_and_tune():
    # check_model probes the nominal model: rows one by one and as a batch would otherwise run on different models
    overrides = ("experiment=mujoco_arm", "optimizer=alm", "trials=3", "experiment.mujoco.mass_spread=0.2")
    experiment, tuner = build_tuner(compose(*overrides, "experiment.duration=1.0", "delay_margin=0"))
    assert experiment.model.trial_models is not None and experiment.model.nominal().trial_models is None
    result = tuner.run(2)
    assert result.status != "diverged" and (result.loss_history[-1] < result.loss_history[0]).all()


@pytest.mark.parametrize(
    "overrides",
    [["experiment.plant.delay=1"], ["experiment.ensemble.members=3", "experiment.ensemble.delay_samples=[1,2]"]],
)
def test_a_delayed_arm_tunes_on_the_delayed_mujoco_model(overrides):
    from difftune_torch.delayed_plant import DelayedPlant, delayed_rollout
    from difftune_torch.rollout import DiscretePlant, rollout
    from difftune_torch.systems.delayed import DelayedSystem

    experiment, tuner = build_tuner(compose("experiment=mujoco_arm", "experiment.duration=1.0", *overrides))
    model, plant = experiment.model, experiment.plant
    assert isinstance(model, DelayedSystem) and isinstance(model.system, MuJoCoSystem) and model.is_plant_step
    assert isinstance(plant, DelayedPlant) and isinstance(plant.plant, MuJoCoPlant)
    delays = [int(d) for d in experiment.x0[:, 4]]  # the delay state after (qpos, qvel)
    if len(overrides) == 1:
        assert delays == [1]
    else:  # member 0 is the nominal plant (no delay), the others drawn from [1, 2]
        assert delays[0] == 0 and len(delays) == 3 and all(d in (1, 2) for d in delays[1:])
    args = (experiment.controller, experiment.reference, experiment.x0, experiment.times)
    simulated = rollout(plant, *args)
    # the model's rollout is the delayed MuJoCo plant's bit for bit: the check's differences are of the plant's loss
    assert torch.equal(rollout(DiscretePlant(model), *args).states, simulated.states)
    nominal = experiment.nominal
    plain = delayed_rollout(nominal.plant, nominal.controller, nominal.reference, nominal.x0, nominal.times, delays)
    assert torch.equal(plain.states, simulated.states[..., :4])
    undelayed = rollout(nominal.plant, nominal.controller, nominal.reference, nominal.x0, nominal.times)
    assert not torch.equal(undelayed.states[0], simulated.states[-1, :, :4])  # the delay acts
    check = check_sensitivities(model, *args[:2], experiment.times, experiment.x0, experiment.loss, directions=3)
    assert check.passed and check.max_error <= 1e-5, str(check)
    result = tuner.run(1)
    assert result.total_loss_history[-1] < result.total_loss_history[0]


def test_a_mujoco_run_reports_its_margins_and_keeps_the_delay_margin(tmp_path):
    import json

    from difftune_torch.margins import DelayMarginGuard
    from difftune_torch.runner import run_experiment

    overrides = ["experiment=mujoco_arm", "experiment.duration=1.0", "experiment.plant.delay=1", "iterations=2"]
    overrides += ["experiment.ensemble.heldout=2", "experiment.ensemble.delay_samples=[0,2]"]
    overrides += ["logging.figures=false", "logging.checkpoint=false"]
    cfg = compose(*overrides)
    _, tuner = build_tuner(cfg)
    assert [type(guard) for guard in tuner.guards] == [DelayMarginGuard]
    run_experiment(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    for key in ("initial", "final"):
        assert isinstance(written["margins"][key]["delay_margin_samples"], int)
        assert written["heldout"][key]["members"] == 2
    assert written["margins"]["final"]["delay_margin_samples"] >= 1  # the guard keeps one sample
    assert written["members"] == [{"scales": {}, "values": {}, "delay": 1}]
