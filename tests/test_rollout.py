import pytest
import torch

from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities

from .dubins_setup import dubins_problem


@pytest.mark.parametrize("plant_kind", ["discrete", "ode"])
def test_batched_rollout_equals_separate_rollouts(plant_kind):
    model, controller, times, reference, _, loss = dubins_problem(control_weight=1e-3, duration=2.0)
    plant = DiscretePlant(model) if plant_kind == "discrete" else ODEPlant(model)
    x0s = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.3, 0.5, 0.0], [-0.3, 0.1, -0.2, 0.0, 1.0]])
    gains = torch.tensor([[5.0, 5.0, 5.0, 5.0], [8.0, 2.0, 4.0, 6.0], [1.0, 9.0, 3.0, 2.0]])
    controller.batch_gains(3)
    controller.set_gains_vector(gains)
    batched = rollout(plant, controller, reference, x0s, times)
    batched_sens = propagate_sensitivities(model, controller, batched.states, batched.reference, times, loss)
    for b in range(3):
        _, single_controller, *_ = dubins_problem()
        single_controller.set_gains_vector(gains[b])
        single = rollout(plant, single_controller, reference, x0s[b], times)
        sens = propagate_sensitivities(model, single_controller, single.states, single.reference, times, loss)
        torch.testing.assert_close(batched.states[b], single.states[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(batched_sens.grad[b], sens.grad[0], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(batched_sens.gram[b], sens.gram[0], rtol=1e-10, atol=1e-12)


def test_initial_rmse_matches_the_paper_setup():
    # SPEC.md: initial RMSE ≈ 0.0615 m with the continuous plant.
    model, controller, times, reference, x0, loss = dubins_problem()
    assert times.numel() == 629
    run = rollout(ODEPlant(model, method="rk4"), controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    assert sens.rmse.item() == pytest.approx(0.0615, rel=0.01)
    # An adaptive solver agrees with one RK4 step per sample to far below the check value.
    fine = rollout(ODEPlant(model, method="dopri5"), controller, reference, x0, times)
    assert (fine.states - run.states).abs().max() < 1e-6


def test_unstable_gains_are_reported_as_diverged_not_raised():
    model, controller, times, reference, x0, _ = dubins_problem(duration=3.0)
    controller.set_gains_vector(torch.tensor([5.0, 5.0, 5.0, 1e4]))  # dt·k_ω far past RK4's stability limit
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    assert run.diverged.tolist() == [True]


def test_inconsistent_batches_are_rejected():
    model, controller, times, reference, _, _ = dubins_problem(duration=1.0)
    controller.batch_gains(2)
    with pytest.raises(ValueError, match="inconsistent trial counts"):
        rollout(DiscretePlant(model), controller, reference, torch.zeros(3, 5), times)
    with pytest.raises(ValueError, match="samples"):
        rollout(DiscretePlant(model), controller, reference, torch.zeros(5), times[:-1])
