"""The quadrotor study of the paper (section 5.2, appendix B), end to end.

- The initial RMSEs the paper quotes come from the continuous model (ODE plant, RK4 with
  the control held over each 2.5 ms sample), which also keeps R on SO(3) to 1e-9.
- The sensitivity gradient equals finite differences of the loss of the discrete-model
  rollout (the model the sensitivities differentiate).
- Batches of trials and trajectories roll out and propagate together as they would apart.
"""

import pytest
import torch

from difftune_torch.controllers import GeometricController
from difftune_torch.lie import orthogonality_error
from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems import Quadrotor
from difftune_torch.trajectories import Circle3D, Figure8, sample_times, stack_references
from difftune_torch.tuner import Tuner

DTYPE = torch.float64
REFERENCES = {"circle": Circle3D, "figure8": Figure8}
PAPER_INITIAL_RMSE = {"circle": 0.282, "figure8": 0.576}


def position_loss() -> TrackingLoss:
    return TrackingLoss([1.0, 1.0, 1.0] + [0.0] * 15)


def setup(name: str, duration: float = 10.0):
    """The paper's setting: model, controller at the initial gains, reference samples, times, x0."""
    quad = Quadrotor()
    times = sample_times(duration, 0.0025)
    return quad, GeometricController.for_system(quad), REFERENCES[name]()(times), times, Quadrotor.hover_state()


def position_losses(states: torch.Tensor, reference) -> torch.Tensor:
    return ((states[..., :3] - reference["p_d"]) ** 2).sum(dim=(-1, -2))


@pytest.mark.parametrize("name", ["circle", "figure8"])
def test_initial_rmse_and_so3_drift_on_the_ode_plant(name):
    quad, controller, reference, times, x0 = setup(name)
    assert times.shape == (4001,)
    run = rollout(ODEPlant(quad, "rk4"), controller, reference, x0, times)
    rmse = torch.sqrt(position_losses(run.states[0], reference) / 4001)
    assert rmse.item() == pytest.approx(PAPER_INITIAL_RMSE[name], rel=0.02)
    drift = orthogonality_error(run.states[0, :, 9:].unflatten(-1, (3, 3))).max()
    assert drift <= 1e-9
    # the loss the sensitivities report at these states is the same number
    sens = propagate_sensitivities(quad, controller, run.states, reference, times, position_loss())
    assert torch.allclose(sens.rmse, rmse)


def _finite_difference_check(name, directions, rel_tol=1e-6, h_rel=1e-4):
    """Directional derivatives gᵀv against a 4th-order central difference of the discrete-model loss."""
    quad, controller, reference, times, x0 = setup(name)
    plant = DiscretePlant(quad)
    theta = controller.gains_vector()
    h = h_rel * theta.norm()
    steps = torch.tensor([2.0, 1.0, -1.0, -2.0])
    thetas = (theta + h * steps[:, None, None] * directions).reshape(-1, theta.numel())
    # the nominal gains and all perturbed ones in one batched rollout (trial 0 is nominal)
    batch = GeometricController.for_system(quad).batch_gains(thetas.shape[0] + 1)
    batch.set_gains_vector(torch.cat([theta[None], thetas]))
    states = rollout(plant, batch, reference, x0, times).states
    sens = propagate_sensitivities(quad, controller, states[:1], reference, times, position_loss())
    losses = position_losses(states, reference)
    L2, L1, Lm1, Lm2 = losses[1:].reshape(4, -1)
    fd = (8 * (L1 - Lm1) - (L2 - Lm2)) / (12 * h)
    analytic = directions @ sens.grad[0]
    assert torch.isclose(sens.loss[0], losses[0])
    rel = (fd - analytic).abs() / analytic.abs()
    assert rel.max() <= rel_tol, rel.tolist()
    return rel


@pytest.mark.parametrize("name", ["circle", "figure8"])
def test_sensitivity_gradient_matches_finite_differences(name):
    gen = torch.Generator().manual_seed(7)
    random = torch.randn(3, 12, generator=gen)
    directions = torch.cat([random / random.norm(dim=1, keepdim=True), torch.eye(12)[[9]]])
    _finite_difference_check(name, directions)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["circle", "figure8"])
def test_sensitivity_gradient_matches_finite_differences_all_coordinates(name):
    _finite_difference_check(name, torch.eye(12))


def test_batches_of_trials_and_trajectories_match_separate_runs():
    quad = Quadrotor()
    times = sample_times(0.5, 0.0025)
    refs = [Circle3D()(times), Figure8()(times), Figure8()(times)]
    gen = torch.Generator().manual_seed(1)
    base = GeometricController().gains_vector()
    thetas = base * (1 + 0.2 * torch.rand(3, 12, generator=gen))
    x0 = Quadrotor.hover_state()
    x0s = x0.expand(3, 18).clone()
    x0s[2, :3] = torch.tensor([0.1, -0.1, 0.05])
    batched = GeometricController().batch_gains(3)
    batched.set_gains_vector(thetas)
    reference = stack_references(refs)
    loss = position_loss()
    for plant in (DiscretePlant(quad), ODEPlant(quad, "rk4")):
        run = rollout(plant, batched, reference, x0s, times)
        sens = propagate_sensitivities(quad, batched, run.states, reference, times, loss)
        for i in range(3):
            single = GeometricController()
            single.set_gains_vector(thetas[i])
            alone = rollout(plant, single, refs[i], x0s[i], times)
            assert torch.allclose(run.states[i], alone.states[0], rtol=0, atol=1e-12)
            s = propagate_sensitivities(quad, single, alone.states, refs[i], times, loss)
            assert torch.allclose(sens.loss[i], s.loss[0], rtol=1e-12)
            assert torch.allclose(sens.grad[i], s.grad[0], rtol=1e-10, atol=1e-10)
            assert torch.allclose(sens.gram[i], s.gram[0], rtol=1e-10, atol=1e-10)


def test_gradient_descent_lowers_the_loss_on_a_short_horizon():
    quad, controller, reference, times, x0 = setup("circle", duration=1.0)
    optimizer = torch.optim.SGD(controller.parameters(), lr=1e-3)
    tuner = Tuner(quad, controller, reference, times, x0, position_loss(), optimizer, plant=ODEPlant(quad, "rk4"))
    result = tuner.run(2)
    assert result.iterations == 2
    losses = result.loss_history[:, 0]
    assert torch.all(losses[1:] < losses[:-1])
    lower, _ = controller.bounds()
    assert torch.all(controller.gains_vector() >= lower)


@pytest.mark.slow
def test_gradient_descent_reaches_the_paper_rmse_on_the_circle():
    """GD, lr 1e-3, 100 iterations, θ ≥ 0.5: the paper reports 0.197 m."""
    quad, controller, reference, times, x0 = setup("circle")
    optimizer = torch.optim.SGD(controller.parameters(), lr=1e-3)
    tuner = Tuner(quad, controller, reference, times, x0, position_loss(), optimizer, plant=ODEPlant(quad, "rk4"))
    result = tuner.run(100)
    assert result.iterations == 100
    assert result.initial_rmse == pytest.approx(0.282, rel=0.02)
    assert result.final_rmse == pytest.approx(0.197, rel=0.05)


def test_gauss_newton_takes_its_metric_from_the_whole_state_on_the_quadrotor_only():
    # The position loss leaves the attitude-rate gains nearly undetermined: optimizer=gn's Gram metric is
    # the whole state's on the quadrotor (the loss and its gradient stay the position error's); on the
    # Dubins car it stays the loss's own (the exact Gauss-Newton matrix); no other plain preset changes
    # its metric, and the command line still picks another.
    from difftune_torch import compose

    for name in ("quad_circle", "quad_figure8_noisy"):
        loss = compose(f"experiment={name}", "optimizer=gn").experiment.loss
        assert list(loss.gram_state_weights) == [1.0] * 18
        assert list(loss.state_weights) == [1.0] * 3 + [0.0] * 15
    assert compose("experiment=quad_circle", "optimizer=lm").experiment.loss.gram_state_weights is None
    assert compose("experiment=dubins_circle", "optimizer=gn").experiment.loss.gram_state_weights is None
    chosen = compose("experiment=quad_figure8", "optimizer=gn", "experiment.loss.gram_state_weights=null")
    assert chosen.experiment.loss.gram_state_weights is None and chosen.optimizer.name == "gn"


@pytest.mark.slow
@pytest.mark.parametrize("optimizer", ["gn", "lm", "bfgs"])
def test_second_order_methods_tune_the_circle_without_diverging(optimizer, tmp_path):
    # optimizer=gn with G from the position alone ended at iteration 2 (every shortened step diverged,
    # 0.996x); with the presets each method lowers the RMSE to at most 0.7x of the initial 0.2819 m in
    # 20 iterations (docs/reference/runner.md has the figures).
    from difftune_torch import compose
    from difftune_torch.runner import run_experiment

    cfg = compose(
        "experiment=quad_circle", f"optimizer={optimizer}", "iterations=20", "logging=minimal", "compile=true"
    )
    summary = run_experiment(cfg, tmp_path)
    assert summary["status"] != "diverged", summary["message"]
    assert summary["initial_rmse"] == pytest.approx(0.2819, abs=1e-4)
    assert summary["final_rmse"] <= 0.7 * summary["initial_rmse"], summary["message"]
