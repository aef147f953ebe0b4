"""The model-trust diagnostic: spectral radii of the closed-loop step Jacobians, and the
gymnasium-style pendulum whose Euler model goes unstable before its RK4 plant does."""

import warnings

import pytest
import torch

from difftune_torch.diagnostics import ModelTrustWarning, check_model_trust
from difftune_torch.optim import LineSearch, ModelClosure
from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout
from difftune_torch.sensitivity import RADIUS_TOLERANCE, propagate_sensitivities
from difftune_torch.systems.base import IntegratedSystem
from difftune_torch.tuner import Tuner

from .dubins_setup import dubins_problem
from .pendulum_setup import pendulum_problem


def _euler_closed_loop_radii(states, k_p, k_d, dt, gravity=10.0):
    """``ρ(A_k)`` of the Euler pendulum under the PD law, written out:
    ``A_k = [[1, dt], [−dt(g cos φ + k_p), 1 − dt k_d]]``."""
    phi = states[:-1, 0]
    rows = [torch.tensor([[1.0, dt], [-dt * (gravity * torch.cos(p) + k_p), 1.0 - dt * k_d]]) for p in phi]
    return torch.stack([torch.linalg.eigvals(a).abs().max() for a in rows])


@pytest.mark.parametrize("gains", [(5.0, 1.0), (60.0, 2.0)])
def test_the_spectral_radii_are_those_of_the_closed_loop_step_jacobians(gains):
    model, controller, times, reference, x0, loss = pendulum_problem(duration=4.0)
    controller.set_gains_vector(torch.tensor(gains))
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    want = _euler_closed_loop_radii(run.states[0], *gains, dt=0.05)
    above = want > 1 + RADIUS_TOLERANCE
    assert sens.spectral_radius_max.item() == pytest.approx(want.max().item(), rel=1e-12)
    assert sens.unstable_fraction.item() == pytest.approx(above.double().mean().item(), abs=1e-12)
    assert sens.unstable_growth.item() == pytest.approx(want[above].log().sum().item(), rel=1e-10, abs=1e-14)


def test_long_runs_evaluate_the_radius_on_strided_steps_and_switching_it_off_changes_nothing_else():
    model, controller, times, reference, x0, loss = pendulum_problem(duration=60.0)  # 1200 steps: stride 2
    controller.set_gains_vector(torch.tensor([60.0, 2.0]))
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss, chunk_size=97)
    want = _euler_closed_loop_radii(run.states[0], 60.0, 2.0, dt=0.05)[::2]
    assert sens.spectral_radius_max.item() == pytest.approx(want.max().item(), rel=1e-12)
    assert sens.unstable_growth.item() == pytest.approx(
        2 * want[want > 1 + RADIUS_TOLERANCE].log().sum().item(), rel=1e-10
    )
    plain = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, chunk_size=97, spectral_radius=False
    )
    assert plain.spectral_radius_max is None and check_model_trust(plain) is None
    assert torch.equal(plain.grad, sens.grad) and torch.equal(plain.gram, sens.gram)


def test_marginal_eigenvalues_and_diverged_trials_are_not_distrusted():
    # The Dubins car has an eigenvalue at 1 (up to round-off) at every sample: not "unstable".
    model, controller, times, reference, x0, loss = dubins_problem(duration=2.0)
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    states = run.states.expand(2, -1, -1).clone()
    states[1, 50:, 0] = float("nan")
    sens = propagate_sensitivities(model, controller, states, reference, times, loss)
    assert sens.spectral_radius_max[0].item() == pytest.approx(1.0, abs=1e-12)
    assert sens.unstable_fraction[0].item() == 0.0
    assert torch.isnan(sens.spectral_radius_max[1]) and torch.isnan(sens.unstable_fraction[1])
    trust = check_model_trust(sens)
    assert trust.trusted and trust.message == ""


def test_check_model_trust_flags_sustained_instability_along_bounded_states_and_says_why():
    model, controller, times, reference, x0, loss = pendulum_problem()
    controller.set_gains_vector(torch.tensor([40.0, 2.0]))  # Euler model unstable (dt (g + k_p) > k_d), plant not
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    assert not run.diverged.any()
    euler_sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    euler = check_model_trust(euler_sens)
    assert not euler.trusted and euler.unstable_fraction.item() == 1.0
    assert "grow instead of decaying" in euler.message and "IntegratedSystem(system, method)" in euler.message
    runner = check_model_trust(euler_sens, advice="try experiment.model_step=plant")
    assert "model_step=plant" in runner.message and "IntegratedSystem" not in runner.message
    exact = propagate_sensitivities(IntegratedSystem(model), controller, run.states, run.reference, times, loss)
    assert check_model_trust(exact).trusted and exact.spectral_radius_max.item() < 1
    controller.set_gains_vector(torch.tensor([100.0, 2.0]))  # the RK4 loop itself grows here (bounded over 10 s)
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    unstable = propagate_sensitivities(IntegratedSystem(model), controller, run.states, run.reference, times, loss)
    loop = check_model_trust(unstable, exact_model=True)
    assert not loop.trusted and "the loop itself grows" in loop.message and "model_step=plant" not in loop.message
    with pytest.raises(ValueError, match="growth limits"):
        check_model_trust(exact, growth_limit=1.0)
    with pytest.raises(ValueError, match="sustained_fraction"):
        check_model_trust(exact, sustained_fraction=0.0)


def _pendulum_tuner(model_step: str):
    model, controller, times, reference, x0, loss = pendulum_problem(semi_implicit=model_step == "semi_implicit")
    sensitivities_model = IntegratedSystem(model) if model_step == "plant" else model
    return Tuner(
        sensitivities_model,
        controller,
        reference,
        times,
        x0,
        loss,
        LineSearch(controller.gain_param_groups()),
        plant=ODEPlant(model),
    )


def test_the_gymnasium_pendulum_with_an_euler_model_stalls_with_the_diagnostic():
    # Forward Euler goes unstable at k_p > 20 k_d - 10 (k_d ≤ 2 here) where the RK4 plant is still
    # stable: the model's gradient vanishes at its own optimum, k_p ≈ 36, which is not the plant's.
    tuner = _pendulum_tuner("system")
    with pytest.warns(ModelTrustWarning, match="grow instead of decaying"):
        result = tuner.run(60, rtol=1e-4)
    assert result.status == "stalled" and result.stop_test == "model_untrusted", result.message
    assert "not to be trusted" in result.message and "IntegratedSystem(system, method)" in result.message
    assert result.step_info[-1]["model_trusted"] is False and result.step_info[-1]["spectral_radius_max"] > 1


def test_the_same_pendulum_run_converges_with_the_plants_own_step():
    tuner = _pendulum_tuner("plant")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelTrustWarning)
        result = tuner.run(60, rtol=1e-4)
    assert result.status == "converged" and result.stop_test in ("ftol", "gtol", "xtol"), result.message
    assert all(record["model_trusted"] for record in result.step_info)
    euler = _pendulum_tuner("system")
    with pytest.warns(ModelTrustWarning):
        euler_result = euler.run(60, rtol=1e-4)
    assert result.final_rmse < euler_result.final_rmse


def test_a_semi_implicit_model_step_is_trusted_and_tunes_further_than_euler():
    # The symplectic Euler step keeps det A = 1 - dt k_d: stable where forward Euler is not. Its
    # gradient is still an O(dt) approximation of the RK4 plant's, which the status reports honestly.
    semi = _pendulum_tuner("semi_implicit")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelTrustWarning)
        result = semi.run(60, rtol=1e-4)
    assert all(record["model_trusted"] for record in result.step_info)
    assert result.status in ("converged", "stalled") and result.stop_test != "model_untrusted"
    assert result.final_rmse < 0.1  # forward Euler stops at 0.129


def test_a_step_that_raises_the_loss_across_the_stability_margin_is_halved():
    # Uphill steps from k_p = 40, k_d = 2 with the RK4 model: the full first step leaves the loop
    # growing exponentially within the horizon (states bounded, loss up 300x); its half does not.
    def uphill(margin):
        model, controller, times, reference, x0, loss = pendulum_problem(k_p=40.0, k_d=2.0)
        tuner = Tuner(
            IntegratedSystem(model),
            controller,
            reference,
            times,
            x0,
            loss,
            torch.optim.SGD(controller.parameters(), lr=10.0, maximize=True),
            plant=ODEPlant(model),
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ModelTrustWarning)
            return tuner.run(1, stability_margin=margin)

    halved, taken = uphill(True), uphill(False)
    assert halved.step_info[0]["backtracks"] == 1 and halved.step_info[0]["model_trusted"] is True
    assert taken.step_info[0]["backtracks"] == 0 and taken.step_info[0]["model_trusted"] is False
    assert halved.loss_history[1].item() < 20 < 1000 < taken.loss_history[1].item()


def _long_pendulum(gains):
    # dt = 0.1 over 400 s: at k_p = 40, k_d = 2 the forward-Euler model's sensitivities overflow
    # (ρ(A) ≈ 1.14 on every step) while the RK4 loop stays bounded.
    model, controller, times, reference, x0, loss = pendulum_problem(duration=400.0, dt=0.1)
    controller.set_gains_vector(torch.tensor(gains))
    return model, controller, times, reference, x0, loss


def test_sensitivities_that_overflow_along_a_bounded_loop_at_the_start_raise_a_clear_error():
    model, controller, times, reference, x0, loss = _long_pendulum([40.0, 2.0])
    tuner = Tuner(
        model, controller, reference, times, x0, loss, LineSearch(controller.gain_param_groups()), plant=ODEPlant(model)
    )
    with pytest.raises(ValueError, match="stays bounded .* sensitivities are not finite.*IntegratedSystem"):
        tuner.run(3)


def test_a_step_to_where_the_sensitivities_overflow_is_undone_and_stalls_the_run():
    class Jump(torch.optim.Optimizer):  # one step to k_p = 40 (where the Euler model's sensitivities overflow)
        def __init__(self, params):
            super().__init__(params, {})

        @torch.no_grad()
        def step(self, closure=None):
            self.param_groups[0]["params"][0].fill_(40.0)

    model, controller, times, reference, x0, loss = _long_pendulum([15.0, 1.5])
    tuner = Tuner(model, controller, reference, times, x0, loss, Jump([controller.k_p]), plant=ODEPlant(model))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelTrustWarning)
        result = tuner.run(3)
    assert result.status == "stalled" and result.stop_test == "model_unstable", result.message
    assert "sensitivities overflowed" in result.message and result.iterations == 0
    assert controller.gains_vector().tolist() == [15.0, 1.5]


def test_sensitivities_carry_their_trust_and_warn_where_untrusted():
    model, controller, times, reference, x0, loss = pendulum_problem()
    controller.set_gains_vector(torch.tensor([40.0, 2.0]))  # the Euler model unstable, the RK4 plant not
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    with pytest.warns(ModelTrustWarning, match="grow instead of decaying"):
        sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    assert not sens.trust.trusted and sens.trust.untrusted.tolist() == [True]
    assert sens.quadratic_model(per_trial=False).untrusted.item() is True
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelTrustWarning)
        exact = propagate_sensitivities(IntegratedSystem(model), controller, run.states, run.reference, times, loss)
        quiet = propagate_sensitivities(model, controller, run.states, run.reference, times, loss, warn_untrusted=False)
    assert exact.trust.trusted and exact.quadratic_model(per_trial=True).untrusted.tolist() == [False]
    assert not quiet.trust.trusted


def test_a_bare_optimizer_on_logged_states_of_an_untrusted_model_does_not_end_a_silent_converged():
    # Gains tuned on states logged from another simulator (the RK4 plant), through propagate_sensitivities
    # and a ModelClosure, on the Euler model that is locally unstable along them: the sensitivities say so
    # (a warning), their model carries the finding, and the optimizer reports it instead of a convergence.
    model, controller, times, reference, x0, loss = pendulum_problem()
    controller.set_gains_vector(torch.tensor([40.0, 2.0]))
    logged = rollout(ODEPlant(model), controller, reference, x0, times)

    class Logged(ModelClosure):
        def _sensitivities(self):
            return propagate_sensitivities(model, controller, logged.states, logged.reference, times, loss)

        def model(self):
            return self._sensitivities().quadratic_model(per_trial=False)

        def loss(self):
            return self._sensitivities().loss.sum()

    optimizer = LineSearch(controller.gain_param_groups())
    with pytest.warns(ModelTrustWarning, match="not to be trusted"):
        for _ in range(60):
            optimizer.step(Logged())
            info = optimizer.last_step_info()
            if info.status != "running":
                break
    assert (info.status, info.stop_test) == ("stalled", "model_untrusted"), info.message
