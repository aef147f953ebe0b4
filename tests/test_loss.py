"""TrackingLoss on a closed-loop run: the loss the sensitivities report, without them."""

import pytest
import torch

from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import DiscretePlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities

from .dubins_setup import dubins_problem


def test_loss_of_a_trajectory_equals_the_sensitivities_loss_and_is_inf_where_a_trial_blew_up():
    model, controller, times, reference, _, _ = dubins_problem(duration=1.0)
    loss = TrackingLoss([1.0, 1.0, 0.0, 0.0, 0.0], control_weight=1e-3)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.2, -0.1, 0.3, 0.5, 0.0]])
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    torch.testing.assert_close(loss(run), sens.loss, rtol=1e-12, atol=0)
    blown = run.states.clone()
    blown[1, -1, 0] = float("nan")
    run.states = blown
    got = loss(run)
    assert torch.isfinite(got[0]) and got[1] == float("inf")


def test_weights_by_name_take_a_state_or_every_coordinate_of_a_joint():
    names = ["base.x", "base.qw", "elbow", "elbow_vel"]
    assert TrackingLoss.weights_by_name(names, {"base": 2.0, "elbow_vel": 0.5}) == [2.0, 2.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="no state is named 'wrist'"):
        TrackingLoss.weights_by_name(names, {"wrist": 1.0})


def test_a_difference_hook_replaces_x_minus_x_desired_and_reports_its_jacobian():
    import math

    wrapped = TrackingLoss([1.0, 1.0], difference=lambda x, d: torch.atan2(torch.sin(x - d), torch.cos(x - d)))
    x, d = torch.tensor([[3.0, 0.1]]), torch.tensor([[-3.0, 0.0]])
    assert wrapped.state_errors(x, d)[0].tolist() == pytest.approx([6.0 - 2 * math.pi, 0.1])
    torch.testing.assert_close(wrapped.difference_jacobian(x, d), torch.eye(2).unsqueeze(0))
    assert TrackingLoss([1.0, 1.0]).difference_jacobian(x, d) is None
