"""TrackingLoss on a closed-loop run: the loss the sensitivities report, without them."""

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
