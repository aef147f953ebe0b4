"""check_model turns interface mistakes into named errors; check_sensitivities is a FD self-check."""

import math
import time
import warnings

import pytest
import torch

from difftune_torch.checks import (
    ModelCheckError,
    ModelCheckWarning,
    SensitivityCheck,
    check_model,
    check_sensitivities,
)
from difftune_torch.controllers import Controller
from difftune_torch.loss import TrackingLoss
from difftune_torch.trajectories import sample_times
from examples.pendulum import Pendulum, PendulumPD, Swing

from .dubins_setup import dubins_problem


def _problem():
    times = sample_times(1.0, 0.01)
    return Swing()(times), torch.tensor([0.3, 0.0]), times


def _check(system=None, controller=None, **kwargs):
    reference, x0, _ = _problem()
    return check_model(system or Pendulum(), controller or PendulumPD(), reference, x0, 0.01, **kwargs)


def _raises(match_function, *matches, system=None, controller=None):
    with pytest.raises(ModelCheckError) as info:
        _check(system, controller)
    message = str(info.value)
    assert info.value.function == match_function, message
    for text in matches:
        assert text in message, message
    return info.value


# -- well-formed models pass, quickly -------------------------------------------------------------


def test_good_models_pass_without_warnings_and_fast():
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelCheckWarning)
        report = _check()
        assert report.gain_names == ["k_p", "k_d"] and report.warnings == []
        model, controller, times, reference, x0, _ = dubins_problem()
        check_model(model, controller, reference, x0, 0.01)  # warm-up of torch.func is paid once
        started = time.perf_counter()
        report = check_model(model, controller, reference, x0, times[1] - times[0])
    assert time.perf_counter() - started < 1.0
    assert report.system == "DubinsCar" and report.state_dim == 5 and report.control_dim == 2


def test_accepts_batched_x0_reference_and_gains():
    model, controller, times, reference, _, _ = dubins_problem(duration=1.0)
    controller.batch_gains(3)
    batched = {k: v.expand(3, *v.shape) for k, v in reference.items()}
    check_model(model, controller, batched, torch.zeros(3, 5), 0.01)


# -- torch.func problems -------------------------------------------------------------------------


class ItemPendulum(Pendulum):
    def rhs(self, x, u):
        gain = x[..., 0].sum().item()
        return torch.stack([x[..., 1], gain * x[..., 0] + u[..., 0]], dim=-1)


class FloatPendulum(Pendulum):
    def rhs(self, x, u):
        accel = self.g_over_l * math.sin(x[..., 0]) + u[..., 0]
        return torch.stack([x[..., 1], accel + 0 * x[..., 0]], dim=-1)


class BranchPD(PendulumPD):
    def forward(self, x, ref):
        u = super().forward(x, ref)
        if (x[..., 0] > 1.0).any():
            return 0 * u
        return u


class PreallocatedPD(PendulumPD):
    def forward(self, x, ref):
        out = torch.zeros(*x.shape[:-1], 1)
        out[..., 0] = self.k_p * (ref["state"][..., 0] - x[..., 0])
        return out


class MaskPD(PendulumPD):
    def forward(self, x, ref):
        error = ref["state"] - x
        return (self.k_p * error[error.abs() > -1.0].sum() + 0 * x[..., 0]).unsqueeze(-1)


def test_item_is_named_with_function_and_line():
    error = _raises("ItemPendulum.step", ".item()", "x[..., i]", system=ItemPendulum())
    assert error.location is not None and "test_checks.py" in error.location and "item()" in error.location


def test_python_float_conversion():
    _raises("FloatPendulum.step", "Python number", "torch.sin", system=FloatPendulum())


def test_data_dependent_control_flow():
    _raises("BranchPD.forward", "data-dependent Python control flow", "torch.where", controller=BranchPD())


def test_in_place_write_into_a_preallocated_output():
    _raises("PreallocatedPD.forward", "in place", "torch.stack", controller=PreallocatedPD())


def test_boolean_mask_indexing():
    _raises("MaskPD.forward", "boolean mask", controller=MaskPD())


# -- shapes, batching, in-place on inputs, hidden dependencies -----------------------------------------


class FirstIndexPendulum(Pendulum):
    def rhs(self, x, u):  # x[0] instead of x[..., 0]
        return torch.stack([x[1], self.g_over_l * torch.sin(x[0]) + u[0]], dim=-1)


class ScalarPD(PendulumPD):
    def forward(self, x, ref):
        return super().forward(x, ref)[..., 0]


class MutatingPendulum(Pendulum):
    def step(self, x, u, dt):
        x[..., 0] += 0.0
        return super().step(x, u, dt)


class DetachPendulum(Pendulum):
    def rhs(self, x, u):
        return super().rhs(x.detach(), u)


class UnbatchedGainsPD(PendulumPD):
    def forward(self, x, ref):
        gains = torch.stack([self.k_p, self.k_d], dim=-1)  # (2,), or (B, 2) with per-trial gains
        return ((ref["state"] - x) @ gains).unsqueeze(-1)  # a matrix product: wrong for (B, 2)


def test_first_index_instead_of_last_dimension():
    _raises("FirstIndexPendulum.step", "x[..., i]", system=FirstIndexPendulum())


def test_wrong_output_shape():
    _raises("ScalarPD.forward", "returns shape ()", "expected (1,)", controller=ScalarPD())


def test_in_place_change_of_an_input():
    _raises("MutatingPendulum.step", "modifies its input x in place", system=MutatingPendulum())


def test_detach_hides_a_dependence():
    _raises("DetachPendulum.step", "finite differences", ".detach()", system=DetachPendulum())


def test_per_trial_gains_that_do_not_broadcast_warn_then_fail_when_batched():
    with pytest.warns(ModelCheckWarning, match="trials > 1"):
        _check(controller=UnbatchedGainsPD())
    controller = UnbatchedGainsPD().batch_gains(2)
    with pytest.raises(ModelCheckError, match="per-trial gains"):
        _check(controller=controller)


# -- gains -----------------------------------------------------------------------------------


class NoGains(Controller):
    def __init__(self):
        super().__init__()
        self.k = torch.nn.Parameter(torch.tensor(1.0))

    def forward(self, x, ref):
        return (self.k * x[..., 0]).unsqueeze(-1)


class UnboundedPD(PendulumPD):
    def __init__(self):
        Controller.__init__(self)
        self.add_gain("k_p", 12.0)
        self.add_gain("k_d", 1.0, lower=0.0)


def test_no_gains_is_an_error_that_points_at_add_gain():
    with pytest.raises(ModelCheckError, match=r"declares no gains \(it has parameters \['k'\]") as info:
        _check(controller=NoGains())
    assert "add_gain" in str(info.value)


def test_unbounded_gains_warn_and_fail_when_strict():
    with pytest.warns(ModelCheckWarning, match=r"\['k_p'\] have no finite bound"):
        report = _check(controller=UnboundedPD())
    assert len(report.warnings) == 1
    with pytest.raises(ModelCheckError, match="no finite bound"):
        _check(controller=UnboundedPD(), strict=True)


def test_gains_outside_bounds():
    controller = PendulumPD()
    controller.set_gains_vector(torch.tensor([1.0, 1.0]))
    with pytest.raises(ModelCheckError, match=r"\['k_p'\] lie outside their bounds"):
        _check(controller=controller)


def test_model_check_error_is_a_value_error():
    assert issubclass(ModelCheckError, ValueError)


# -- finite-difference self-check ------------------------------------------------------------------


@pytest.mark.parametrize("trials", [None, 2])
def test_sensitivity_check_passes_with_control_penalty_and_per_trial_gains(trials):
    reference, x0, times = _problem()
    controller = PendulumPD()
    if trials:
        controller.batch_gains(trials)
        controller.set_gains_vector(torch.tensor([[12.0, 1.0], [20.0, 3.0]]))
    before = controller.gains_vector()
    loss = TrackingLoss([1.0, 0.0], control_weight=1e-3)
    check = check_sensitivities(Pendulum(), controller, reference, times, x0, loss, directions=2)
    assert isinstance(check, SensitivityCheck) and check.passed, str(check)
    assert check.max_error < 1e-7
    assert check.analytic.shape == (2, trials or 1)
    assert torch.equal(controller.gains_vector(), before)
    check.raise_if_failed()


def test_sensitivity_check_fails_when_a_jacobian_is_wrong():
    reference, x0, times = _problem()
    check = check_sensitivities(
        DetachPendulum(), PendulumPD(), reference, times, x0, TrackingLoss([1.0, 0.0]), directions=torch.eye(2)
    )
    assert not check.passed and "FAILED" in str(check)
    with pytest.raises(AssertionError):
        check.raise_if_failed()


class WrongJacobianPendulum(Pendulum):
    """A hand-derived step Jacobian with a sign error."""

    def step_jacobians(self, x, u, dt):
        df_dx, df_du = super().step_jacobians(x, u, dt)
        return df_dx, -df_du


def test_hand_derived_step_jacobians_are_checked_against_torch_func():
    _raises("WrongJacobianPendulum.step_jacobians", "∂x⁺/∂u", "differs from torch.func", system=WrongJacobianPendulum())


class WrongControlJacobianPD(PendulumPD):
    """A hand-derived control Jacobian that forgets the gain k_d."""

    def control_jacobians(self, x, ref, theta):
        u, du_dx, du_dtheta = super().control_jacobians(x, ref, theta)
        return u, du_dx, du_dtheta * torch.tensor([1.0, 0.0], dtype=du_dtheta.dtype)


def test_hand_derived_control_jacobians_are_checked_against_torch_func():
    wrong = WrongControlJacobianPD()
    _raises("WrongControlJacobianPD.control_jacobians", "∂u/∂θ", "differs from torch.func", controller=wrong)


def test_quadrotor_hand_derived_jacobians_pass_the_model_check():
    from difftune_torch.controllers.geometric import GeometricController
    from difftune_torch.systems.quadrotor import Quadrotor
    from difftune_torch.trajectories.quadrotor import Circle3D

    quad = Quadrotor()
    times = sample_times(0.05, 0.0025)
    check_model(quad, GeometricController.for_system(quad), Circle3D()(times), Quadrotor.hover_state(), 0.0025)


# -- gains without effect, the user's line for x[0], the Tuner's inputs ----------------------------------


class IdleGainPD(PendulumPD):
    def forward(self, x, ref):  # k_d is declared but a constant 1.0 is used in its place
        error = ref["state"] - x
        return (self.k_p * error[..., 0] + 1.0 * error[..., 1]).unsqueeze(-1)


def test_a_gain_with_no_effect_warns_and_fails_when_strict():
    with pytest.warns(ModelCheckWarning, match=r"IdleGainPD.forward: gains \['k_d'\] have no effect"):
        report = _check(controller=IdleGainPD())
    assert len(report.warnings) == 1 and "'k_p'" not in report.warnings[0]
    with pytest.raises(ModelCheckError, match=r"gains \['k_d'\] have no effect") as info:
        _check(controller=IdleGainPD(), strict=True)
    assert info.value.function == "IdleGainPD.forward" and str(info.value).count("IdleGainPD.forward") == 1


def test_first_index_error_points_at_the_users_line():
    error = _raises("FirstIndexPendulum.step", "x[..., i]", system=FirstIndexPendulum())
    assert error.location is not None and "systems/base.py" not in error.location, error.location
    assert "test_checks.py" in error.location and "in rhs:" in error.location and "x[0]" in error.location


class FirstRefPD(PendulumPD):
    def forward(self, x, ref):  # ref["state"][0] instead of ref["state"][..., 0]: broadcasts wrongly on a batch
        error = ref["state"][0] - x[..., 0]
        return (self.k_p * error + self.k_d * (ref["state"][..., 1] - x[..., 1])).unsqueeze(-1)


def test_first_index_of_a_reference_entry_points_at_the_users_line():
    error = _raises("FirstRefPD.forward", "x[..., i]", controller=FirstRefPD())
    assert error.location is not None and 'ref["state"][0]' in error.location, error.location


def test_check_model_is_split_into_short_functions():
    """One function per check: none of checks.py is longer than 120 lines."""
    import ast
    import inspect

    from difftune_torch import checks

    tree = ast.parse(inspect.getsource(checks))
    lengths = {
        node.name: node.end_lineno - node.lineno + 1
        for node in ast.walk(tree)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
    }
    assert max(lengths.values()) <= 120, sorted(lengths.items(), key=lambda item: -item[1])[:3]
    assert lengths["check_model"] <= 80


def _tuner(reference, times, x0, controller=None):
    from difftune_torch import Tuner
    from difftune_torch.optim import LevenbergMarquardt

    controller = controller or PendulumPD()
    optimizer = LevenbergMarquardt(controller.gain_param_groups(), damping=0.1)
    return Tuner(Pendulum(), controller, reference, times, x0, TrackingLoss([1.0, 0.0]), optimizer)


def test_tuner_samples_a_reference_object_and_converts_a_list_of_times():
    times = sample_times(0.5, 0.01)
    tuner = _tuner(Swing(), times.tolist(), [0.3, 0.0])
    assert isinstance(tuner.times, torch.Tensor) and tuner.times.dtype == torch.float64
    torch.testing.assert_close(tuner.times, times)
    assert tuner.x0.dtype == torch.float64 and tuner.x0.tolist() == [0.3, 0.0]
    torch.testing.assert_close(tuner.reference["state"], Swing()(times)["state"])
    result = tuner.run(1)
    assert result.iterations == 1 and torch.isfinite(result.loss_history).all()


def test_tuner_refuses_mixed_dtypes_and_bad_times():
    times = sample_times(0.5, 0.01)
    reference = Swing()(times)
    with pytest.raises(ValueError, match=r"x0 is torch.float32, the controller's gains are torch.float64"):
        _tuner(reference, times, torch.tensor([0.3, 0.0], dtype=torch.float32))
    with pytest.raises(ValueError, match=r"times is torch.float32"):
        _tuner(reference, times.float(), torch.tensor([0.3, 0.0]))
    with pytest.raises(ValueError, match=r"reference\['state'\] is torch.float32"):
        _tuner({"state": reference["state"].float()}, times, torch.tensor([0.3, 0.0]))
    with pytest.raises(ValueError, match="strictly increasing"):
        _tuner(reference, times.flip(0), torch.tensor([0.3, 0.0]))
    with pytest.raises(ValueError, match=r"reference must be a Reference or its samples.*MyReference\(\)\(times\)"):
        _tuner([1.0, 2.0], times, torch.tensor([0.3, 0.0]))
    with pytest.raises(ValueError, match=r"times must be a tensor or a sequence of numbers"):
        _tuner(reference, "0.0, 0.1", torch.tensor([0.3, 0.0]))
