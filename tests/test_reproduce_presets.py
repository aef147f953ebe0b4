"""The paper presets compose to the paper's setup; the paper's literal stop rule."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from difftune_torch.config import register_configs
from difftune_torch.rollout import ODEPlant
from difftune_torch.tuner import Tuner

from .dubins_setup import dubins_problem

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
PAPER = {"ls_paper": "LineSearch", "gn_paper": "GaussNewton", "lm_paper": "LevenbergMarquardt", "bfgs_paper": "BFGS"}


def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize("case", ["dubins_circle", "quad_circle"])
@pytest.mark.parametrize("preset", sorted(PAPER))
def test_a_paper_preset_composes_to_the_paper_setup(preset, case):
    cfg = _compose(f"experiment={case}", f"optimizer={preset}")
    assert cfg.optimizer.name == preset
    assert cfg.optimizer._target_ == f"difftune_torch.optim.{PAPER[preset]}"
    assert cfg.optimizer.projection == "clip"
    assert cfg.optimizer.get("safeguard", False) is False
    assert cfg.experiment.model_step == "system"
    assert cfg.stop_on_rise is True
    assert cfg.stall_iterations is None and cfg.max_backtracks == 0  # run the iterations, as the paper does
    assert cfg.rtol == cfg.experiment.rtol  # the experiment's tolerance: 1e-4 Dubins, none (100 it.) quadrotor
    if preset == "lm_paper":
        assert cfg.optimizer.damping == {"dubins_circle": 0.01, "quad_circle": 20.0}[case]


@pytest.mark.parametrize("case", ["dubins_circle", "quad_circle", "quad_figure8"])
def test_the_plain_presets_follow_the_experiment(case):
    experiment_default = OmegaConf.select(_compose(f"experiment={case}", "optimizer=alm"), "experiment.model_step")
    assert experiment_default == "plant"  # exact gradients by default in simulation
    for name in ("gn", "ls", "lm", "bfgs", "dbfgs"):
        cfg = _compose(f"experiment={case}", f"optimizer={name}")
        assert cfg.experiment.model_step == experiment_default
        assert cfg.stop_on_rise is False
        assert cfg.optimizer.get("projection", "pinned") == "pinned"


def test_the_command_line_overrides_a_preset():
    cfg = _compose("experiment=quad_circle", "optimizer=gn_paper", "experiment.model_step=plant", "stop_on_rise=false")
    assert cfg.experiment.model_step == "plant" and cfg.stop_on_rise is False


def _uphill_tuner():
    model, controller, times, reference, x0, loss = dubins_problem(duration=1.0)
    optimizer = torch.optim.SGD(controller.parameters(), lr=0.05, maximize=True)  # every step raises the loss
    return Tuner(model, controller, reference, times, x0, loss, optimizer, plant=ODEPlant(model))


def test_the_paper_stop_rule_fires_when_the_loss_rises():
    result = _uphill_tuner().run(5, rtol=1e-4, stop_on_rise=True)
    assert result.iterations == 1
    assert result.loss_history[1] > result.loss_history[0]
    assert result.status == "stalled" and "rose" in result.message


def test_without_stop_on_rise_a_rising_loss_runs_on():
    result = _uphill_tuner().run(3, rtol=1e-4)
    assert result.iterations == 3 and result.status == "max_iterations"
    assert (result.loss_history[1:] > result.loss_history[:-1]).all()
    # rtol = 0 means no tolerance test: stop_on_rise alone never stops a run
    assert _uphill_tuner().run(2, rtol=0.0, stop_on_rise=True).iterations == 2


@pytest.mark.parametrize("case", ["dubins_circle", "quad_circle"])
@pytest.mark.parametrize("name", ["gd", "gdm"])
def test_gd_and_gdm_are_paper_presets_with_the_papers_model_step(case, name):
    cfg = _compose(f"experiment={case}", f"optimizer={name}")
    assert cfg.experiment.model_step == "system"
    assert cfg.optimizer.lr == cfg.experiment.hparams[f"{name}_lr"]
    overridden = _compose(f"experiment={case}", f"optimizer={name}", "experiment.model_step=plant")
    assert overridden.experiment.model_step == "plant"
