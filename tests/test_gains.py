"""``python -m difftune_torch.gains``: the gains of the configured controller, as the runner names them."""

from __future__ import annotations

import pytest

from difftune_torch.gains import gain_table, main


def test_each_preset_lists_its_controllers_gains_with_shape_bounds_and_value():
    assert gain_table() == [
        "dubins_circle: DubinsTrackingController",
        *(f"  {name:<10} scalar  [0.1, inf]  initial 5.0" for name in ("k_p", "k_v", "k_psi", "k_omega")),
    ]
    quad = gain_table("experiment=quad_circle")
    assert quad[1].split()[:3] == ["k_x", "3", "[0.5,"] and quad[1].endswith("initial [16.0, 16.0, 16.0]")
    assert [line.split()[0] for line in quad[1:]] == ["k_x", "k_v", "k_R", "k_Omega"]


def test_a_controller_that_cannot_be_built_is_a_config_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["experiment.controller._target_=no.such.Controller"])
    assert info.value.code == 2
    assert "config error at 'experiment.controller'" in capsys.readouterr().err


def test_a_mujoco_model_given_by_path_lists_one_gain_per_actuated_joint():
    pytest.importorskip("mujoco")
    from pathlib import Path

    user_arm = Path(__file__).parent / "mujoco" / "data" / "user_arm.xml"
    lines = gain_table("experiment=mujoco_arm", f"experiment.mujoco.xml={user_arm}")
    assert lines[0] == "mujoco_arm: JointPD"
    assert [line.split()[:2] for line in lines[1:]] == [["k_p", "2"], ["k_d", "2"]]
