"""JointPD (sized and ordered from the actuator → joint map) and the geometric controller through the mixer."""

import math

import mujoco
import pytest
import torch

from difftune_torch.mujoco import JointPD, MuJoCoGeometricController, MuJoCoSystem, initial_joint_gains, joint_inertias
from difftune_torch.mujoco.controllers import joint_actuators, quaternion_to_matrix, rotor_mixer

USER_ARM = __import__("pathlib").Path(__file__).parent / "data" / "user_arm.xml"


def xml_system(tmp_path, body, actuators):
    path = tmp_path / "model.xml"
    path.write_text(f"<mujoco><worldbody>{body}</worldbody><actuator>{actuators}</actuator></mujoco>")
    return MuJoCoSystem(str(path))


TWO_HINGES = (
    "<body><joint name='a' axis='0 1 0'/><geom size='.1' mass='1'/>"
    "<body pos='.5 0 0'><joint name='b' axis='0 1 0'/><geom size='.1' mass='1'/></body></body>"
)


def test_gains_follow_the_joints_and_controls_the_actuators_with_their_gears():
    system = MuJoCoSystem(str(USER_ARM), substeps=2)  # actuators knee (gear 1), hip (gear 2)
    controller = JointPD(system, k_p=[10.0, 20.0], k_d=[1.0, 2.0])
    assert controller.joint_names == ["hip", "knee"]
    x = torch.tensor([0.1, -0.2, 0.3, 0.4])
    ref = {"q_d": torch.tensor([0.5, 0.5]), "qd_d": torch.tensor([0.0, 1.0])}
    acceleration = torch.tensor([10.0 * (0.5 - 0.1) + 1.0 * (0.0 - 0.3), 20.0 * (0.5 + 0.2) + 2.0 * (1.0 - 0.4)])
    inertia = torch.as_tensor(joint_inertias(system.model, system.model.qpos0, [0, 1]))
    torque = inertia @ acceleration  # (hip, knee)
    u = controller(x, ref)
    assert u.tolist() == pytest.approx([torque[1].item(), torque[0].item() / 2.0])
    data = mujoco.MjData(system.model)  # MuJoCo applies exactly those torques
    data.qpos[:], data.qvel[:], data.ctrl[:] = x[:2].numpy(), x[2:].numpy(), u.detach().numpy()
    mujoco.mj_forward(system.model, data)
    assert data.qfrc_actuator.tolist() == pytest.approx(torque.tolist())


def test_the_initial_gains_rule_is_one_bandwidth_for_every_joint_on_the_inertia_at_qpos0():
    system = MuJoCoSystem("arm.xml")
    model, data = system.model, mujoco.MjData(system.model)
    mujoco.mj_forward(model, data)
    inertia = torch.zeros(2, 2).numpy()
    mujoco.mj_fullM(model, data, inertia)
    assert joint_inertias(model, model.qpos0, [0, 1]).tolist() == inertia.tolist()
    assert initial_joint_gains(2, bandwidth=3.0, damping=0.5) == ([9.0, 9.0], [3.0, 3.0])
    default = JointPD(system)
    omega = 4.0 * math.pi
    assert default.gains_dict() == {"k_p": pytest.approx([omega**2] * 2), "k_d": pytest.approx([2 * omega] * 2)}
    # linearised at qpos0 without gravity, the law places every joint's poles at -omega (critical damping)
    K = torch.as_tensor(inertia).inverse() @ (default.inertia * default.k_p.detach())
    assert torch.linalg.eigvals(K).real.tolist() == pytest.approx([omega**2] * 2)


def test_position_servos_take_the_setpoint_plus_the_correction(tmp_path):
    system = xml_system(tmp_path, TWO_HINGES, "<position joint='a' kp='50'/><motor joint='b' gear='3'/>")
    controller = JointPD(system, k_p=[2.0, 3.0], k_d=[0.0, 0.0])
    u = controller(torch.zeros(4), {"q_d": torch.tensor([0.4, 0.2]), "qd_d": torch.zeros(2)})
    torque = controller.inertia @ torch.tensor([2.0 * 0.4, 3.0 * 0.2])
    assert u.tolist() == pytest.approx([0.4 + torque[0].item() / 50.0, torque[1].item() / 3.0])
    with pytest.raises(ValueError, match=r"actuators \['actuator0'\] are position servos"):
        JointPD(system, add_to_setpoints=False)


@pytest.mark.parametrize(
    ("body", "actuators", "message"),
    [
        ("<body><joint name='ball' type='ball'/><geom size='.1'/></body>", "<motor joint='ball'/>", "of type ball"),
        (TWO_HINGES, "<motor joint='a'/><motor name='again' joint='a'/>", "both drive joint 'a'"),
        (
            TWO_HINGES + "<site name='s'/>",
            "<motor joint='a'/><general site='s' gear='0 0 1 0 0 0'/>",
            "mjTRN_SITE transmission",
        ),
    ],
)
def test_actuators_the_joint_pd_cannot_drive_are_named(tmp_path, body, actuators, message):
    system = xml_system(tmp_path, body, actuators)
    with pytest.raises(ValueError, match=message):
        JointPD(system)
    with pytest.raises(ValueError, match=message):
        joint_actuators(system.model)


def test_the_mixer_inverts_the_rotors_wrench():
    system = MuJoCoSystem("quadrotor.xml")
    W = torch.as_tensor(rotor_mixer(system.model, 1))
    assert W[0].tolist() == [1.0, 1.0, 1.0, 1.0]  # every rotor pushes along body z
    controller = MuJoCoGeometricController(system)
    torch.testing.assert_close(W @ controller.mixer, torch.eye(4))


def test_at_rest_on_a_hover_reference_every_rotor_carries_a_quarter_of_the_weight():
    system = MuJoCoSystem("quadrotor.xml")
    controller = MuJoCoGeometricController(system)
    zero = torch.zeros(3)
    ref = {"p_d": zero, "v_d": zero, "a_d": zero, "j_d": zero, "s_d": zero}
    ref.update({"b1d": torch.tensor([1.0, 0.0, 0.0]), "b1d_dot": zero, "b1d_ddot": zero})
    u = controller(system.initial_state(), ref)
    assert u.tolist() == pytest.approx([4.34 * 9.81 / 4] * 4)


def test_the_state_conversion_to_the_controllers_frames():
    system = MuJoCoSystem("quadrotor.xml")
    controller = MuJoCoGeometricController(system)
    yaw = 0.4  # a left turn about MuJoCo's z (up) is a turn by -yaw about the controller's z (down)
    x = system.initial_state()
    x[:3] = torch.tensor([1.0, 2.0, 3.0])
    x[3:7] = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    x[7:10] = torch.tensor([0.1, 0.2, 0.3])
    x[10:13] = torch.tensor([0.01, 0.02, 0.03])
    state = controller.controller_state(x)
    assert state[:9].tolist() == pytest.approx([1.0, -2.0, -3.0, 0.1, -0.2, -0.3, 0.01, -0.02, -0.03])
    c, s = math.cos(-yaw), math.sin(-yaw)
    assert state[9:].tolist() == pytest.approx([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0])
    R = quaternion_to_matrix(x[3:7])
    c, s = math.cos(yaw), math.sin(yaw)
    assert R.flatten().tolist() == pytest.approx([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0])


def test_the_geometric_controller_needs_one_free_body():
    with pytest.raises(ValueError, match="one free joint, it has 0"):
        MuJoCoGeometricController(MuJoCoSystem("arm.xml"))
