import copy
import math

import pytest
import torch

from difftune_torch.rollout import DiscretePlant, ODEPlant
from difftune_torch.systems.base import IntegratedSystem
from difftune_torch.tuner import Tuner

from .dubins_setup import dubins_problem


def _tuner(optimizer_factory, plant_factory=ODEPlant, **problem):
    model, controller, times, reference, x0, loss = dubins_problem(**problem)
    optimizer = optimizer_factory(controller)
    return Tuner(model, controller, reference, times, x0, loss, optimizer, plant=plant_factory(model)), controller


@pytest.mark.slow
def test_gd_reproduces_the_paper_on_the_dubins_car():
    # SPEC.md: GD with lr 2 for 100 updates ends near 0.022 m (paper: 0.021).
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=2.0))
    result = tuner.run(100)
    assert result.iterations == 100 and result.status == "max_iterations"
    assert result.initial_rmse == pytest.approx(0.0615, rel=0.01)
    assert result.final_rmse == pytest.approx(0.022, rel=0.05)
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


def test_a_step_into_instability_ends_the_run_as_diverged_without_backtracking():
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e6), duration=3.0)
    result = tuner.run(10, max_backtracks=0)
    assert result.status == "diverged" and result.stop_test == "stability_limit"
    assert "blow up" in result.message
    assert result.iterations == 0
    assert torch.equal(controller.gains_vector(), result.final_gains)
    assert torch.isfinite(controller.gains_vector()).all()


def test_a_step_into_instability_is_halved_until_the_loop_is_stable():
    # lr 1e3: the first full step blows the loop up, its half does not; the run goes on.
    tuner, _ = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e3), plant_factory=DiscretePlant, duration=2.0)
    result = tuner.run(3)
    assert result.status == "max_iterations" and result.iterations == 3
    assert result.step_info[0]["backtracks"] == 1
    assert torch.isfinite(result.loss_history).all() and result.final_rmse < result.initial_rmse
    # the step taken is half the optimizer's: its predicted reduction is recomputed, the actual one measured
    assert result.step_info[0]["actual_reduction"] == pytest.approx(
        float(result.loss_history[0].sum() - result.loss_history[1].sum())
    )


def test_when_even_tiny_steps_diverge_the_run_stalls_at_a_stability_limit():
    tuner, controller = _tuner(
        lambda c: torch.optim.SGD(c.parameters(), lr=1e6), plant_factory=DiscretePlant, duration=2.0
    )
    result = tuner.run(3)
    assert result.status == "stalled" and result.stop_test == "stability_limit"
    assert "halved 10 times" in result.message and "stability limit" in result.message
    assert result.iterations == 0 and torch.equal(controller.gains_vector(), result.final_gains)


def test_a_trial_that_diverges_is_frozen_and_the_others_go_on():
    model, controller, times, reference, x0, loss = dubins_problem(duration=2.0)
    controller.batch_gains(2)
    controller.set_gains_vector(torch.tensor([[5.0, 5.0, 5.0, 5.0], [5.0, 5.0, 5.0, 199.0]]))
    tuner = Tuner(
        model,
        controller,
        reference,
        times,
        x0.expand(2, -1).clone(),
        loss,
        torch.optim.SGD(controller.parameters(), lr=300.0),
        plant=DiscretePlant(model),
    )
    result = tuner.run(3, max_backtracks=0)  # trial 1 at k_omega = 199 is pushed past the limit 2/dt
    assert result.status == "max_iterations" and result.frozen_trials == 1
    assert result.trial_status == ["running", "stalled"] and result.trial_stop_test[1] == "stability_limit"
    assert torch.equal(result.gains_history[-1, 1], result.gains_history[0, 1])  # frozen at its last good gains
    assert torch.isfinite(result.loss_history).all()
    assert result.rmse_history[-1, 0] < result.rmse_history[0, 0]  # trial 0 kept tuning
    assert "1 trial frozen" in result.message


def test_unstable_initial_gains_raise_a_clear_error():
    tuner, controller = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1.0), duration=3.0)
    controller.set_gains_vector(torch.tensor([5.0, 5.0, 5.0, 1e4]))
    with pytest.raises(ValueError, match="diverges at the initial gains"):
        tuner.run(5)


def test_a_relative_reduction_below_rtol_with_more_to_gain_is_a_stall_not_convergence():
    tuner, _ = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e-4), duration=2.0)
    result = tuner.run(50, rtol=1e-2)
    assert result.status == "stalled" and result.stop_test == "no_progress" and result.iterations < 50
    assert "the optimizer's steps are too short" in result.message  # the probe along the model's step found more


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


@pytest.mark.slow
def test_line_search_reaches_the_papers_level_and_adaptive_lm_gets_there_sooner():
    # SPEC.md / paper Table 1: LS ends at 8.5e-5 m on the Dubins car (≤ 1e-4 m here), and the
    # robust second-order method gets there in fewer iterations. Neither ends "converged": the
    # model's gradients (forward Euler under the RK4 plant) are wrong at the end.
    from difftune_torch.optim import AdaptiveLevenbergMarquardt, LineSearch

    first_below = {}
    for name, factory in [("ls", LineSearch), ("alm", AdaptiveLevenbergMarquardt)]:
        tuner, controller = _tuner(lambda c: factory(c.gain_param_groups()))
        result = tuner.run(100, rtol=1e-4)
        assert result.status in ("stalled", "converged"), result.message
        assert result.final_rmse <= 1e-4
        assert (result.loss_history[1:] <= result.loss_history[:-1]).all()  # both never accept a rise
        assert (result.gains_history >= 0.1).all()
        below = (result.rmse_history[:, 0] <= 1e-4).nonzero()
        first_below[name] = int(below[0])
        assert tuner.step_info and "decision" in tuner.step_info[-1]
    assert first_below["alm"] < first_below["ls"], first_below


def test_golden_line_search_on_the_dubins_car_with_the_papers_mixed_model_step():
    # The paper's setup (Euler-model sensitivities on the RK4 plant, rtol 1e-4): the same 45
    # iterations and RMSE as before the honest status, which now calls the stop a stall: the
    # last step was rejected although the model predicted a reduction.
    from difftune_torch.optim import LineSearch

    tuner, _ = _tuner(lambda c: LineSearch(c.gain_param_groups(), safeguard=True))
    result = tuner.run(100, rtol=1e-4)
    assert result.iterations == 45
    assert result.final_rmse == pytest.approx(7.8056e-5, rel=1e-4)
    assert result.status == "stalled" and result.stop_test in ("no_progress", "step_collapse")
    assert "a step of 1e-3 |theta| along the model's Gauss-Newton step" in result.message  # what stopped the steps


def test_line_search_trials_cost_a_rollout_and_no_sensitivities():
    from difftune_torch.optim import LineSearch

    class Overshooting(LineSearch):  # every step's first trial 8 α*: backtracks at every step
        def prepare(self, model, theta, state):
            state["length_factor"] = torch.full_like(model.loss, 8.0)

    tuner, _ = _tuner(lambda c: Overshooting(c.gain_param_groups()))
    result = tuner.run(6)
    trials = sum(info["n_evals"] - 1 for info in result.step_info)
    assert trials > result.iterations  # some steps backtracked
    assert tuner.num_propagations == result.iterations + 1  # the accepted points only
    assert tuner.num_rollouts == 1 + trials  # every trial once: the accepted one is not simulated again


# -- the stopping tests: every status path, reached for real -----------------------------------------------


def _exact(optimizer_factory, duration=2.0, control_weight=1e-2):
    """The Dubins car on its own discrete model: exact sensitivities, an interior optimum (control penalty)."""
    return _tuner(optimizer_factory, plant_factory=DiscretePlant, duration=duration, control_weight=control_weight)


def _quiet_gauss_newton(controller):
    """GN with its own stopping tests off: the tuner's tests decide."""
    from difftune_torch.optim import GaussNewton

    return GaussNewton(controller.gain_param_groups(), ftol=0.0, xtol=0.0, gtol=0.0)


def test_an_optimizers_own_convergence_is_reported_when_the_tuner_confirms_it():
    from difftune_torch.optim import GaussNewton

    tuner, _ = _exact(lambda c: GaussNewton(c.gain_param_groups()))
    result = tuner.run(30)
    assert result.status == "converged" and result.stop_test in ("ftol", "xtol", "gtol"), result.message
    assert result.step_info[-1]["status"] == "converged"


def test_the_dubins_car_in_a_box_ends_converged_gtol_at_its_corner_as_the_runner_says():
    # The gains boxed in [0.1, 50]: LineSearch reaches the corner (50, 50, 50, 50), where the projected
    # gradient is zero: converged (gtol), as the runner says with experiment.controller.upper=50.
    from difftune_torch.optim import LineSearch

    def boxed(c):
        groups = c.gain_param_groups()
        for group in groups:
            group["upper"] = 50.0
        return LineSearch(groups)

    tuner, _ = _tuner(boxed)
    result = tuner.run(100, rtol=1e-4)
    assert (result.status, result.stop_test) == ("converged", "gtol"), result.message
    assert (result.final_gains == 50.0).all() and result.iterations == 12


def test_a_boxed_run_ends_the_same_through_the_tuner_and_the_bare_optimizer():
    # The Dubins car with the gains boxed in [0.1, 8]: the optimizer says how its steps end, and the Tuner
    # reports exactly that (status, test and message).
    from difftune_torch.optim import LineSearch

    def boxed(c):
        groups = c.gain_param_groups()
        for group in groups:
            group["upper"] = 8.0
        return LineSearch(groups)

    tuner, controller = _exact(boxed)
    result = tuner.run(30)
    assert result.status == "converged", result.message
    assert (result.final_gains <= 8.0).all()
    info = tuner.optimizer.last_step_info()
    assert (info.status, info.stop_test) == (result.status, result.stop_test)
    assert result.message == f"iteration {result.iterations}: {info.message}"
    assert result.num_rollouts == tuner.num_rollouts and result.num_propagations == tuner.num_propagations


def test_gauss_newton_converges_by_the_relative_reduction_test():
    tuner, _ = _exact(_quiet_gauss_newton)
    result = tuner.run(30, rtol=1e-6)
    assert result.status == "converged" and result.stop_test == "ftol", result.message
    record = result.step_info[-1]
    assert record["model_reducible"] < 1e-6
    loss = result.total_loss_history
    assert 0 <= float((loss[-2] - loss[-1]) / loss[-2]) < 1e-6


def test_steps_that_collapse_stall_the_run():
    tuner, _ = _tuner(lambda c: torch.optim.SGD(c.parameters(), lr=1e-20), plant_factory=DiscretePlant, duration=1.0)
    result = tuner.run(20, stall_iterations=3)
    assert result.status == "stalled" and result.stop_test == "step_collapse" and result.iterations == 3
    assert "the optimizer's steps are too short" in result.message


def test_bfgs_stopped_by_negative_curvature_is_a_stall():
    # BFGS stops for good once the curvature sᵀy turns negative; the tuner reports the optimizer's stall.
    from difftune_torch.optim import BFGS

    tuner, _ = _tuner(lambda c: BFGS(c.gain_param_groups()), duration=2.0)
    result = tuner.run(30)
    assert result.status == "stalled" and result.stop_test == "curvature", result.message
    assert result.message.count("(curvature)") == 1, result.message  # the test named once, not twice
    assert result.iterations < 30


@pytest.mark.parametrize(
    ("claimed", "expected", "in_message"),
    [
        # calls the second step converged by xtol: the optimizer decides how its steps end, the tuner reports it
        (("converged", "xtol", "converged (xtol)"), ("converged", "xtol"), "converged (xtol)"),
        # says it stalled: believed
        (
            ("stalled", "curvature", "the curvature turned negative"),
            ("stalled", "curvature"),
            "the curvature turned negative",
        ),
    ],
    ids=["an-optimizer-convergence-is-believed", "an-optimizer-stall-is-believed"],
)
def test_the_tuner_checks_what_the_optimizer_says_about_its_stop(claimed, expected, in_message):
    from difftune_torch.optim import GaussNewton

    class Claiming(GaussNewton):
        def last_step_info(self):
            info = super().last_step_info()
            if info.n_steps >= 2:
                info.status, info.stop_test, info.message = claimed
            return info

    tuner, _ = _exact(lambda c: Claiming(c.gain_param_groups(), ftol=0.0, xtol=0.0, gtol=0.0))
    result = tuner.run(30)
    assert (result.status, result.stop_test, result.iterations) == (*expected, 2)
    assert in_message in result.message


def test_the_time_limit_stops_a_run_and_run_continues_it():
    tuner, _ = _exact(lambda c: torch.optim.SGD(c.parameters(), lr=1.0), duration=1.0)
    result = tuner.run(5, time_limit=0.0)
    assert result.status == "time_limit" and result.iterations == 0 and "time_limit" in result.message
    result = tuner.run(2)
    assert result.status == "max_iterations" and result.iterations == 2


def test_run_is_reentrant_and_continues_to_the_total_count():
    from difftune_torch.optim import LineSearch

    first, _ = _tuner(lambda c: LineSearch(c.gain_param_groups(), safeguard=True), duration=2.0)
    assert first.run(2).iterations == 2
    again = first.run(4)
    assert again.iterations == 4 and again.status == "max_iterations"
    straight, _ = _tuner(lambda c: LineSearch(c.gain_param_groups(), safeguard=True), duration=2.0)
    want = straight.run(4)
    assert torch.equal(again.loss_history, want.loss_history)
    assert torch.equal(again.gains_history, want.gains_history)
    assert first.run(3).iterations == 4  # a smaller budget does nothing


def test_a_converged_run_continues_when_asked_for_more():
    from difftune_torch.optim import GaussNewton

    tuner, _ = _exact(lambda c: GaussNewton(c.gain_param_groups()))
    done = tuner.run(30, rtol=1e-6)
    assert done.status == "converged"
    more = tuner.run(done.iterations + 1, rtol=0.0)
    assert more.iterations == done.iterations + 1


def test_run_rejects_bad_options():
    tuner, _ = _exact(lambda c: torch.optim.SGD(c.parameters(), lr=1.0), duration=0.2)
    for kwargs, match in [
        ({"iterations": -1}, "iterations"),
        ({"iterations": 1, "xtol": -1.0}, "xtol"),
        ({"iterations": 1, "gtol": math.inf}, "gtol"),
        ({"iterations": 1, "time_limit": -1}, "time"),
        ({"iterations": 1, "stall_iterations": 0}, "stall_iterations"),
        ({"iterations": 1, "max_backtracks": 1.5}, "max_backtracks"),
    ]:
        with pytest.raises(ValueError, match=match):
            tuner.run(**kwargs)


def test_the_status_survives_a_checkpoint():
    from difftune_torch.optim import GaussNewton

    tuner, _ = _exact(lambda c: GaussNewton(c.gain_param_groups()))
    tuner.run(3)
    state = copy.deepcopy(tuner.state_dict())  # as a checkpoint file holds it (the optimizer's tensors are live)
    straight = tuner.run(30)
    other, _ = _exact(lambda c: GaussNewton(c.gain_param_groups()))
    other.load_state_dict(state)
    resumed = other.run(30)
    assert (resumed.status, resumed.stop_test, resumed.iterations) == (
        straight.status,
        straight.stop_test,
        straight.iterations,
    )
    assert torch.equal(resumed.gains_history, straight.gains_history)


def test_results_json_names_the_test_and_counts_frozen_trials(tmp_path):
    import json

    from difftune_torch import compose as make_cfg
    from difftune_torch.runner import run_experiment

    cfg = make_cfg(
        "experiment.duration=1.0",
        "iterations=2",
        "optimizer=gn",
        "logging.figures=false",
        "logging.progress=false",
        "experiment.model_step=plant",
    )
    summary = run_experiment(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written["status"] == summary["status"] and "stop_test" in written and written["frozen_trials"] == 0
    assert written["message"]


@pytest.mark.slow
def test_exact_gradients_converge_at_the_sampled_data_optimum_of_the_dubins_car():
    # With the plant's own RK4 step differentiated (model_step=plant), GN converges by the
    # relative-reduction test at about 4e-6 m, at the sampled-data limit k_v = k_omega = 2/dt that the
    # tuner keeps (before it kept it: 5e-9 m, with the gains a hair from the cliff).
    from difftune_torch.optim import GaussNewton

    model, controller, times, reference, x0, loss = dubins_problem()
    tuner = Tuner(
        IntegratedSystem(model),
        controller,
        reference,
        times,
        x0,
        loss,
        GaussNewton(controller.gain_param_groups()),
        plant=ODEPlant(model),
    )
    result = tuner.run(30, rtol=1e-4)
    assert result.status == "converged" and result.stop_test == "ftol", result.message
    # the tuner keeps the loop's stability limit (k_v, k_omega stay below where a step crossed it)
    assert any("kept_limit" in record for record in result.step_info)
    assert result.final_rmse < 1e-5
