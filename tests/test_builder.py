"""compose + build_tuner: the one way to build a problem; the same problem as the runner's, errors naming the key."""

from __future__ import annotations

import pytest
import torch

import difftune_torch
from difftune_torch import Experiment, Tuner, build_tuner, compose
from difftune_torch.job import default_threads, job_state
from difftune_torch.results import results_summary
from difftune_torch.rollout import ODEPlant
from difftune_torch.runner import run_experiment

SHORT_DUBINS = ("experiment=dubins_circle", "experiment.duration=1.0", "iterations=2", "logging=minimal")


def test_compose_and_build_tuner_are_the_public_builder():
    assert {"compose", "build_tuner", "Experiment"} <= set(difftune_torch.__all__)
    assert difftune_torch.build_tuner is build_tuner and difftune_torch.compose is compose


def test_compose_gives_the_command_lines_configuration():
    cfg = compose("experiment=quad_circle", "optimizer=lm", "trials=3")
    assert (cfg.experiment.name, cfg.optimizer.name, cfg.trials) == ("quad_circle", "lm", 3)
    assert cfg.optimizer.damping == cfg.experiment.hparams.lm_damping == 20.0
    assert "hydra" not in cfg
    default = compose()
    assert (default.experiment.name, default.optimizer.name) == ("dubins_circle", "ls")


def test_build_tuner_builds_the_configured_problem():
    experiment, tuner = build_tuner(
        compose("experiment=quad_circle", "optimizer=lm", "trials=2", "experiment.duration=0.5")
    )
    assert isinstance(experiment, Experiment) and isinstance(tuner, Tuner)
    assert tuner.controller is experiment.controller and tuner.model is experiment.model
    assert tuner.plant is experiment.plant and isinstance(tuner.plant, ODEPlant)
    assert experiment.x0.shape == (2, 18) and experiment.controller.num_trials == 2
    assert type(tuner.optimizer).__name__ == "LevenbergMarquardt"
    assert tuner.optimizer.defaults["damping"] == 20.0
    assert experiment.times.dtype == torch.float64 and experiment.times[-1] <= 0.5


@pytest.mark.parametrize(
    "overrides",
    [
        SHORT_DUBINS,
        ("experiment=dubins_circle_noisy", "experiment.duration=1.0", "iterations=1", "trials=2", "logging=minimal"),
    ],
)
def test_build_tuner_gives_the_runners_problem(overrides):
    cfg = compose(*overrides)
    summary = run_experiment(cfg)
    with job_state(int(cfg.seed), default_threads(int(cfg.trials))):
        experiment, tuner = build_tuner(cfg)
        result = tuner.run(int(cfg.iterations), rtol=float(cfg.rtol))
    mine = results_summary(cfg, experiment, result)
    assert result.iterations == int(cfg.iterations)
    for key in ("rmse_history", "loss_history", "gains", "initial_gains", "status", "steps"):
        assert mine[key] == summary[key], key
    assert (experiment.simulate is not None) == ("noisy" in cfg.experiment.name)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("optimizer=nope",), r"config error at 'optimizer': no preset 'nope'.*\(available: .*lm.*\)"),
        (("plant=nope",), r"config error at 'plant': .*\(available: .*ode_rk4.*\)"),
        (("trials=abc",), r"config error at 'trials': .*'abc'"),
        (("experiment.dt=fast",), r"config error at 'experiment.dt'"),
        (
            ("experiment.nokey=1",),
            r"config error at 'experiment.nokey': 'experiment' has no key 'nokey' \(keys: name",
        ),
        (("optimizer=gd", "optimizer.lr=x"), r"config error at 'optimizer.lr'"),
        (("trials=0",), r"config error at 'trials': must be >= 1"),
        (("experiment.duration=0.001",), r"config error at 'experiment.duration': must exceed dt"),
        (("trials",), r"config error: cannot parse an override: .*'trials'"),
    ],
)
def test_a_bad_override_is_named(overrides, message):
    with pytest.raises(ValueError, match=message):
        compose(*overrides)


def test_compose_rejects_a_non_string_override():
    with pytest.raises(TypeError, match="overrides are strings"):
        compose(["trials=2"])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("experiment.dt=-1", r"config error at 'experiment.dt': dt must be positive"),
        ("experiment.plant.method=rk5", r"config error at 'experiment.plant.method': .*Invalid method \"rk5\""),
        ("experiment.plant.substeps=0", r"config error at 'experiment.plant': ODEPlant: substeps must be >= 1"),
    ],
)
def test_what_a_constructor_checks_is_named_by_the_builder(override, message):
    cfg = compose(*SHORT_DUBINS, override)  # composes: the constructor is the one place that checks it
    with pytest.raises(ValueError, match=message):
        build_tuner(cfg)


def test_build_tuner_validates_a_hand_edited_config():
    cfg = compose(*SHORT_DUBINS)
    cfg.chunk_size = 0
    with pytest.raises(ValueError, match="config error at 'chunk_size'"):
        build_tuner(cfg)


def test_compose_inside_a_running_hydra_app_restores_its_state():
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from difftune_torch.builder import config_dir

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        outer = GlobalHydra.instance().hydra
        assert compose("trials=2").trials == 2
        assert GlobalHydra.instance().hydra is outer
    assert not GlobalHydra.instance().is_initialized()


def test_the_parts_are_built_in_the_configs_dtype():
    """Under a float32 default, dtype=float64 still gives the config's numbers exactly (not float32-rounded)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        experiment, _ = build_tuner(compose("experiment=quad_circle", "experiment.duration=0.1"))
        assert torch.get_default_dtype() == torch.float32  # restored
    finally:
        torch.set_default_dtype(previous)
    assert experiment.controller.gains_dict()["k_v"] == [5.6, 5.6, 5.6]
    assert experiment.model.inertia.dtype == torch.float64
    assert experiment.model.inertia.tolist() == [0.082, 0.0845, 0.1377]
