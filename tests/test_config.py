"""Every preset and optimizer composes; wrong values fail before any computation, naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import MISSING, OmegaConf

from difftune_torch import RunOptions
from difftune_torch.builder import build_experiment, build_optimizer
from difftune_torch.config import register_configs, validate
from difftune_torch.runner import run_experiment

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))
OPTIMIZERS = sorted(p.stem for p in (CONFIG_DIR / "optimizer").glob("*.yaml") if p.stem != "custom")
PAPER = {
    "dubins_circle": (2.0, 2.0, 0.99, 0.01),
    "quad_circle": (1e-3, 1e-3, 0.5, 20.0),
    "quad_figure8": (1e-3, 1e-3, 0.5, 20.0),
}


def make_cfg(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_the_paper_presets_and_methods_exist():
    assert {"dubins_circle", "quad_circle", "quad_figure8"} <= set(EXPERIMENTS)
    assert {"gd", "gdm", "ls", "gn", "lm", "bfgs", "alm", "dbfgs"} <= set(OPTIMIZERS)


def _composes(experiment: str, optimizer: str) -> None:
    cfg = make_cfg(f"experiment={experiment}", f"optimizer={optimizer}")
    validate(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved["optimizer"]["name"] == optimizer
    assert resolved["experiment"]["name"] == experiment
    assert resolved["iterations"] == resolved["experiment"]["iterations"]


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_preset_composes(experiment):
    # gd and lm read the experiment's paper hyperparameters: every preset must provide them
    for optimizer in ("gd", "lm"):
        _composes(experiment, optimizer)


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimizer_composes(optimizer):
    _composes("quad_circle", optimizer)


@pytest.mark.parametrize("experiment", sorted(PAPER))
def test_paper_hyperparameters_follow_the_experiment(experiment):
    gd_lr, gdm_lr, momentum, damping = PAPER[experiment]
    assert make_cfg(f"experiment={experiment}", "optimizer=gd").optimizer.lr == gd_lr
    gdm = make_cfg(f"experiment={experiment}", "optimizer=gdm").optimizer
    assert (gdm.lr, gdm.momentum) == (gdm_lr, momentum)
    assert make_cfg(f"experiment={experiment}", "optimizer=lm").optimizer.damping == damping
    cfg = make_cfg(f"experiment={experiment}")
    assert cfg.iterations == 100
    assert cfg.rtol == (1e-4 if experiment == "dubins_circle" else 0.0)


def test_quadrotor_presets_match_the_spec():
    exp = make_cfg("experiment=quad_figure8").experiment
    assert (exp.dt, exp.duration) == (0.0025, 10.0)
    assert list(exp.x0) == [0.0] * 8 + [0.001] + [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    assert list(exp.loss.state_weights) == [1.0] * 3 + [0.0] * 15
    assert (exp.controller.k_x, exp.controller.k_v, exp.controller.k_R, exp.controller.k_Omega) == (16, 5.6, 8.81, 2.54)
    assert exp.controller.lower == 0.5


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimizer_builds_on_the_controllers_gains(optimizer):
    cfg = make_cfg(f"optimizer={optimizer}", "experiment.duration=0.5")
    experiment = build_experiment(cfg)
    opt = build_optimizer(cfg, experiment.controller)
    assert isinstance(opt, torch.optim.Optimizer)
    assert [g["name"] for g in opt.param_groups] == ["k_p", "k_v", "k_psi", "k_omega"]


def test_plant_group_overrides_the_preset_plant():
    assert make_cfg("experiment=quad_circle").experiment.plant.kind == "ode"
    cfg = make_cfg("experiment=quad_circle", "plant=discrete")
    assert cfg.experiment.plant.kind == "discrete"
    assert make_cfg("plant=ode_rk4_fine").experiment.plant.substeps == 4


def test_logging_group():
    cfg = make_cfg("logging=minimal")
    assert not (cfg.logging.tensorboard or cfg.logging.figures or cfg.logging.checkpoint or cfg.logging.progress)


@pytest.mark.parametrize(
    "override, key",
    [
        ("iterations=abc", "iterations"),
        ("trials=1.5", "trials"),
        ("experiment.dt=fast", "experiment.dt"),
        ("optimizer.lr=big", "optimizer.lr"),
        ("logging.figures=maybe", "logging.figures"),
        ("experiment.plant.substeps=two", "experiment.plant.substeps"),
    ],
)
def test_a_wrong_type_is_rejected_naming_the_key(override, key):
    with pytest.raises(ConfigCompositionException) as info:
        make_cfg(override)
    assert f"full_key: {key}" in str(info.value.__cause__)


def test_a_wrong_type_for_a_method_option_is_rejected():
    with pytest.raises(ConfigCompositionException) as info:
        make_cfg("optimizer=ls", "optimizer.safeguard=sometimes")
    assert "optimizer.safeguard" in str(info.value.__cause__)


def test_an_unknown_optimizer_lists_the_available_ones():
    with pytest.raises(MissingConfigException) as info:
        make_cfg("optimizer=adamw_typo")
    message = str(info.value)
    assert "optimizer/adamw_typo" in message
    for name in ("gd", "lm", "alm", "dbfgs"):
        assert f"\t{name}\n" in message
    assert "schema" not in message.split("Config search path")[0]  # the schemas are not offered


@pytest.mark.parametrize(
    "override, key",
    [
        ("trials=0", "trials"),
        ("iterations=-1", "iterations"),
        ("experiment.dt=-0.1", "experiment.dt"),
        ("experiment.plant.kind=analog", "experiment.plant.kind"),
        ("experiment.plant.method=rk5", "experiment.plant.method"),
        ("experiment.plant.substeps=0", "experiment.plant"),
        ("experiment.loss.state_weights=[1,-1,0,0,0]", "experiment.loss"),
        ("experiment.loss.control_weight=-1", "experiment.loss"),
        ("experiment.loss.state_weights=[1,1]", "experiment.loss"),
        ("experiment.model_step=plant experiment.plant.method=dopri5", "experiment.model_step"),
        ("dtype=float16", "dtype"),
        ("~experiment.hparams.gd_lr", "optimizer.lr"),
        ("experiment.model_step=exact", "experiment.model_step"),
        ("plant=discrete experiment.model_step=plant", "experiment.model_step"),
        ("device=gpu", "device"),
        ("device=cuda:99", "device"),  # no machine has that many (or, on a CPU-only torch, any)
    ],
)
def test_a_wrong_value_is_rejected_before_any_computation(override, key):
    cfg = make_cfg("optimizer=gd", *override.split())
    with pytest.raises(ValueError, match=f"config error at '{key}'"):
        run_experiment(cfg)


def test_custom_optimizer_without_target_is_rejected():
    with pytest.raises(ValueError, match="config error at 'optimizer._target_'"):
        run_experiment(make_cfg("optimizer=custom"))


def test_a_users_optimizer_plugs_in_from_the_command_line():
    cfg = make_cfg(
        "optimizer=custom",
        "optimizer._target_=torch.optim.Adam",
        "+optimizer.lr=0.05",
        "experiment.duration=1.0",
        "iterations=2",
        "logging=minimal",
    )
    summary = run_experiment(cfg)
    assert summary["optimizer"] == "custom" and summary["iterations"] == 2
    assert summary["final_rmse"] < summary["initial_rmse"]


def test_a_users_controller_plugs_in_by_target():
    cfg = make_cfg(
        "experiment.controller._target_=tests.test_config.HalfGainDubins",
        "experiment.duration=1.0",
        "iterations=1",
        "logging=minimal",
    )
    summary = run_experiment(cfg)
    assert summary["initial_gains"]["k_p"] == 2.5


def test_a_target_that_is_no_controller_is_rejected():
    cfg = make_cfg(
        "experiment.controller._target_=torch.nn.Identity",
        "~experiment.controller.k_p",
        "~experiment.controller.k_v",
        "~experiment.controller.k_psi",
        "~experiment.controller.k_omega",
        "~experiment.controller.lower",
        "~experiment.controller.mass",
        "~experiment.controller.inertia",
    )
    with pytest.raises(ValueError, match="config error at 'experiment.controller'"):
        run_experiment(cfg)


from difftune_torch.controllers import DubinsTrackingController  # noqa: E402


class HalfGainDubins(DubinsTrackingController):
    """A user's controller: the Dubins controller started at half the configured k_p."""

    def __init__(self, k_p: float = 5.0, **kwargs):
        super().__init__(k_p=k_p / 2, **kwargs)


def test_the_so3_plant_keeps_the_attitude_orthonormal_at_large_gains():
    # Plain RK4 drifts to ~5e-7 over 10 s at the LS-tuned figure-8 gains; the wrapped
    # plant re-orthonormalises R after every sample, so round-off is all that is left.
    from difftune_torch.lie import orthogonality_error
    from difftune_torch.rollout import rollout
    from difftune_torch.systems.quadrotor import SO3ProjectedPlant

    experiment = build_experiment(make_cfg("experiment=quad_figure8", "plant=ode_rk4_so3", "experiment.duration=0.5"))
    assert isinstance(experiment.plant, SO3ProjectedPlant)
    experiment.controller.set_gains_vector(
        torch.tensor([81.8, 95.3, 20.0, 56.1, 52.7, 25.3, 53.8, 17.2, 10.1, 0.62, 0.5, 5.46])
    )
    run = rollout(experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times)
    R = run.states[..., 9:].reshape(*run.states.shape[:-1], 3, 3)
    assert orthogonality_error(R).max() < 1e-13


def test_a_plant_wrapper_that_builds_no_plant_is_rejected():
    with pytest.raises(ValueError, match="config error at 'experiment.plant.wrapper'"):
        build_experiment(
            make_cfg("+experiment.plant.wrapper._target_=builtins.dict", "+experiment.plant.wrapper._partial_=true")
        )


def test_compile_flag_reaches_plant_estimator_and_tuner_and_names_bad_methods():
    exp = build_experiment(make_cfg("experiment=dubins_circle_noisy", "compile=true", "trials=3"))
    assert exp.plant.compile and exp.simulate.compile
    assert exp.options == RunOptions(trials=3, per_trial=True, compile=True)
    assert exp.simulate.noise.num_trials == 3 and exp.controller.num_trials == 3
    exp = build_experiment(make_cfg("experiment=dubins_circle", "plant=discrete", "compile=true"))
    assert exp.plant.compile
    with pytest.raises(ValueError, match="'compile'.*dopri5"):
        build_experiment(make_cfg("experiment=dubins_circle", "plant=ode_dopri5", "compile=true"))
    assert not build_experiment(make_cfg("experiment=quad_circle_noisy")).simulate.compile


def test_model_step_plant_gives_the_sensitivities_the_plants_integrator():
    from difftune_torch.systems import IntegratedSystem, Quadrotor

    exp = build_experiment(
        make_cfg("experiment=quad_circle", "experiment.model_step=plant", "experiment.plant.substeps=2")
    )
    assert isinstance(exp.model, IntegratedSystem) and isinstance(exp.model.system, Quadrotor)
    assert (exp.model.method, exp.model.substeps) == ("rk4", 2)
    assert isinstance(exp.plant.system, Quadrotor)  # the plant still integrates the system itself
    assert isinstance(build_experiment(make_cfg("experiment=quad_circle")).model, IntegratedSystem)  # the default
    paper = build_experiment(make_cfg("experiment=quad_circle", "experiment.model_step=system")).model
    assert isinstance(paper, Quadrotor) and not isinstance(paper, IntegratedSystem)


def test_the_optimizer_schemas_take_their_defaults_from_the_constructors():
    """One place for each default: a schema field without a default of its own is the constructor's."""
    import dataclasses

    from hydra.utils import get_class

    from difftune_torch.config import OPTIMIZER_SCHEMAS, LineSearchConfig, constructor_default

    checked = 0
    for schema in OPTIMIZER_SCHEMAS.values():
        cls = get_class(schema._target_)
        for f in dataclasses.fields(schema):
            if f.name in ("name", "_target_", "delay_margin") or f.default is MISSING:
                continue
            assert f.default == constructor_default(cls, f.name), (schema.__name__, f.name)
            checked += 1
    assert checked >= 15
    assert LineSearchConfig.safeguard is True  # LineSearch(safeguard=True): ls.yaml and the schema agree with it
    with pytest.raises(TypeError, match="no keyword 'nope'"):
        constructor_default(torch.optim.SGD, "nope")


# -- values the type check lets through, dtype of the gains, the schemas -----------------------------------


@pytest.mark.parametrize(
    "override, key",
    [
        ("experiment.dt=nan", "experiment.dt"),
        ("experiment.duration=inf", "experiment.duration"),
        ("rtol=nan", "rtol"),
        ("experiment.plant.atol=nan", "experiment.plant.atol"),
        ("experiment.x0=[0,nan,0,0,0]", "experiment.x0[1]"),
        ("experiment.loss.control_weight=nan", "experiment.loss.control_weight"),
    ],
)
def test_a_non_finite_value_is_refused_naming_the_key(override, key):
    with pytest.raises(ValueError, match=rf"config error at '{key.replace('[', '[[]')}': must be a finite number"):
        validate(make_cfg(override))


def test_a_huge_duration_is_refused_before_any_allocation_with_the_memory_it_needs():
    from difftune_torch.config import required_memory

    cfg = make_cfg("experiment.duration=1e9")
    samples, needed = required_memory(cfg)
    assert samples == 100_000_000_001 and needed > 1e12  # times, reference and states: more than any machine here
    message = (
        r"config error at 'experiment.duration': .* 100000000001 samples: the run "
        r"would need at least [0-9.e+]+ GiB, and [0-9.e+]+ GiB of memory is available"
    )
    with pytest.raises(ValueError, match=message):
        validate(cfg)


def test_rtol_nan_is_refused_before_the_run_starts_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="config error at 'rtol'"):
        run_experiment(make_cfg("rtol=nan"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_gains_are_built_in_the_runs_dtype(tmp_path):
    """k_p=0.3 in a float64 run is the double 0.3, not the float32 0.30000001192092896."""
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)  # torch's own default: float32 gains unless built in the run's dtype
    try:
        experiment = build_experiment(make_cfg("experiment.controller.k_p=0.3"))
        assert torch.get_default_dtype() == torch.float32  # restored
        results = run_experiment(
            make_cfg("experiment.controller.k_p=0.3", "iterations=0", "experiment.duration=1.0", "logging=minimal"),
            tmp_path,
        )
    finally:
        torch.set_default_dtype(saved)
    assert experiment.controller.k_p.dtype == torch.float64 and experiment.controller.k_p.item() == 0.3
    import json

    assert json.loads((tmp_path / "results.json").read_text())["initial_gains"]["k_p"] == 0.3
    assert results["rmse_unit"] == "m"
    f32 = build_experiment(make_cfg("experiment.controller.k_p=0.3", "dtype=float32"))
    assert f32.controller.k_p.dtype == torch.float32


def test_choosing_a_schema_as_a_preset_is_a_named_error():
    with pytest.raises(
        ValueError,
        match=r"config error at 'experiment\.\w+': has no value .*'experiment_schema' "
        r"and other schemas are the types the presets fill in, not presets",
    ):
        validate(make_cfg("experiment=experiment_schema"))


def test_an_unknown_preset_lists_the_presets_not_the_schemas():
    from difftune_torch import compose

    with pytest.raises(ValueError, match=r"available: dubins_circle, .*quad_figure8_noisy\)") as info:
        compose("experiment=nope")
    assert "schema" not in str(info.value)


@pytest.mark.parametrize(
    ("preset", "name"),
    [
        ("ls", "LineSearch"),
        ("gn", "GaussNewton"),
        ("lm", "LevenbergMarquardt"),
        ("alm", "AdaptiveLevenbergMarquardt"),
        ("bfgs", "BFGS"),
        ("dbfgs", "DampedBFGS"),
    ],
)
def test_each_method_has_one_description_in_its_docstring_preset_and_help(preset, name):
    from pathlib import Path

    from difftune_torch import optim
    from difftune_torch.builder import config_dir

    description = getattr(optim, name).__doc__.strip().splitlines()[0]
    lines = (Path(config_dir()) / "optimizer" / f"{preset}.yaml").read_text().splitlines()
    comment = next(line for line in lines if line.startswith("#") and not line.startswith("# @package"))
    assert comment == f"# {description}"
    help_text = (Path(config_dir()) / "hydra" / "help" / "difftune.yaml").read_text()
    assert f"    {preset:<11} {description}\n" in help_text


@pytest.mark.parametrize(("preset", "name"), [("gn", "GaussNewton"), ("alm", "AdaptiveLevenbergMarquardt")])
def test_the_gn_and_alm_presets_build_the_library_defaults(preset, name):
    from difftune_torch import compose as compose_run
    from difftune_torch import optim

    cfg = compose_run("experiment=dubins_circle", f"optimizer={preset}")
    controller = build_experiment(cfg).controller
    built = build_optimizer(cfg, controller)
    default = getattr(optim, name)(controller.gain_param_groups())
    assert type(built) is type(default) and built.defaults == default.defaults
