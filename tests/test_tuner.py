import pytest
import torch

from difftune_torch.rollout import ODEPlant
from difftune_torch.tuner import Tuner

from .dubins_setup import dubins_problem


def _tuner(optimizer_factory, plant_factory=ODEPlant, **problem):
    model, controller, times, reference, x0, loss = dubins_problem(**problem)
    optimizer = optimizer_factory(controller)
    return Tuner(model, controller, reference, times, x0, loss, optimizer, plant=plant_factory(model)), controller


def test_gd_reproduces_the_paper_on_the_dubins_car():
    # SPEC.md: GD with lr 2 for 100 updates ends near 0.022 m (paper: 0.021).
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=2.0))
    result = tuner.run(100)
    assert result.iterations == 100 and result.status == "max_iterations"
    assert result.initial_rmse.item() == pytest.approx(0.0615, rel=0.01)
    assert result.final_rmse.item() == pytest.approx(0.022, rel=0.05)
    assert (result.loss_history[1:] <= result.loss_history[:-1]).all()
    assert result.gains_history.shape == (101, 4)
    assert result.gain_names == ["k_p", "k_v", "k_psi", "k_omega"]


def test_gdm_runs_with_the_paper_settings():
    tuner, _ = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=2.0, momentum=0.99), duration=6.28)
    result = tuner.run(15, rtol=1e-4)
    assert result.iterations == 15
    assert torch.isfinite(result.final_gains).all()
    assert result.final_rmse < result.initial_rmse


def test_projection_keeps_gains_at_their_lower_bound():
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=200.0, maximize=True), duration=2.0)
    result = tuner.run(3)
    assert (result.gains_history >= 0.1).all()
    assert (result.final_gains == 0.1).any()


def test_a_step_into_instability_is_undone_and_reported():
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e6), duration=3.0)
    result = tuner.run(10)
    assert result.status == "diverged"
    assert "blew up" in result.message
    assert result.iterations == 0
    assert torch.equal(controller.gains_vector(), result.final_gains)
    assert torch.isfinite(controller.gains_vector()).all()


def test_unstable_initial_gains_raise_a_clear_error():
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1.0), duration=3.0)
    controller.set_gains_vector(torch.tensor([5.0, 5.0, 5.0, 1e4]))
    with pytest.raises(ValueError, match="diverges at the initial gains"):
        tuner.run(5)


def test_relative_reduction_stops_the_run():
    tuner, _ = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e-4), duration=2.0)
    result = tuner.run(50, rtol=1e-2)
    assert result.status == "converged" and result.iterations < 50


def test_shared_gains_over_several_trials_add_their_losses():
    model, controller, times, reference, _, loss = dubins_problem(duration=2.0)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0, 0.0]])
    tuner = Tuner(model, controller, reference, times, x0, loss, torch.optim.SGD(controller.parameters(), lr=1.0))
    evaluation = tuner.evaluate()
    model_ = tuner.quadratic_model()
    assert model_.loss.ndim == 0
    assert torch.allclose(model_.loss, evaluation.sensitivities.loss.sum())
    result = tuner.run(2)
    assert result.loss_history.shape == (3, 2)


def test_optimizer_with_foreign_parameters_is_rejected():
    model, controller, times, reference, x0, loss = dubins_problem(duration=1.0)
    stray = torch.nn.Parameter(torch.zeros(1))
    with pytest.raises(ValueError, match="not one of the controller's gains"):
        Tuner(model, controller, reference, times, x0, loss, torch.optim.SGD([stray], lr=1.0))


def test_line_search_reaches_the_papers_level_and_adaptive_lm_gets_there_sooner():
    # SPEC.md / paper Table 1: LS ends at 8.5e-5 m on the Dubins car; issue 3 asks for
    # ≤ 1e-4 m, and for the robust second-order method to get there in fewer iterations.
    from difftune_torch.optim import AdaptiveLevenbergMarquardt, LineSearch

    first_below = {}
    for name, factory in [("ls", LineSearch), ("alm", AdaptiveLevenbergMarquardt)]:
        tuner, controller = _tuner(lambda c: factory(c.gain_param_groups()))
        result = tuner.run(100, rtol=1e-4)
        assert result.status == "converged", result.message
        assert result.final_rmse.item() <= 1e-4
        assert (result.loss_history[1:] <= result.loss_history[:-1]).all()  # both never accept a rise
        assert (result.gains_history >= 0.1).all()
        below = (result.rmse_history[:, 0] <= 1e-4).nonzero()
        first_below[name] = int(below[0])
        assert tuner.step_info and "decision" in tuner.step_info[-1]
    assert first_below["alm"] < first_below["ls"], first_below


def test_line_search_trials_cost_a_rollout_and_no_sensitivities():
    from difftune_torch.optim import LineSearch

    class Overshooting(LineSearch):  # every step's first trial 8 α*: backtracks at every step
        def prepare(self, model, theta, state):
            state["scale"] = torch.full_like(model.loss, 8.0)

    tuner, _ = _tuner(lambda c: Overshooting(c.gain_param_groups()))
    result = tuner.run(6)
    trials = sum(info["n_evals"] - 1 for info in result.step_info)
    assert trials > result.iterations  # some steps backtracked
    assert tuner.num_propagations == result.iterations + 1  # the accepted points only
    assert tuner.num_rollouts == 1 + trials  # every trial once: the accepted one is not simulated again
