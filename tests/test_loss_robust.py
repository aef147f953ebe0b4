"""Robust tracking losses: TrackingLoss(robust=...) and the reweighted sensitivities."""

import pytest
import torch

from difftune_torch.controllers.base import Controller
from difftune_torch.loss import TrackingLoss
from difftune_torch.optim import AdaptiveLevenbergMarquardt, HuberLoss
from difftune_torch.rollout import DiscretePlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems.base import System
from difftune_torch.tuner import Tuner

from .dubins_setup import dubins_problem

WEIGHTS = [1.0, 1.0, 0.0, 0.0, 0.0]


def _sensitivities(model, controller, times, reference, x0, loss, theta, **kwargs):
    controller.set_gains_vector(theta)
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    return run, propagate_sensitivities(model, controller, run.states, run.reference, times, loss, **kwargs)


@pytest.mark.parametrize("name", ["huber", "cauchy", "soft_l1"])
def test_robust_gradient_matches_central_differences(name):
    # On the discrete model the sensitivities are exact; the scale (3 cm) sits inside the range of the
    # per-sample errors (up to about 10 cm at these gains), so both sides of each loss are exercised.
    # h = 1e-5 leaves an O(h²) truncation error far below the 1e-6 tolerance.
    model, controller, times, reference, x0, _ = dubins_problem(control_weight=1e-3, duration=3.0)
    loss = TrackingLoss(WEIGHTS, 1e-3, robust=name, robust_scale=0.03)
    theta = torch.tensor([5.0, 5.0, 5.0, 5.0])
    run, sens = _sensitivities(model, controller, times, reference, x0, loss, theta)
    norms = loss.state_errors(run.states, run.reference["state"]).norm(dim=-1)
    assert (norms > 0.03).any() and (norms < 0.03).any()

    def value(th):
        return _sensitivities(model, controller, times, reference, x0, loss, th)[1].loss.sum()

    step = 1e-5
    fd = torch.stack(
        [(value(theta + step * e) - value(theta - step * e)) / (2 * step) for e in torch.eye(4, dtype=theta.dtype)]
    )
    rel = ((sens.grad[0] - fd).norm() / fd.norm()).item()
    assert rel <= 1e-6, (sens.grad, fd)
    # the loss of the trajectory (what a line search evaluates) is the sensitivities' loss
    torch.testing.assert_close(loss(run), sens.loss, rtol=1e-14, atol=0)


def test_robust_model_is_the_irls_model_of_the_kept_sensitivities():
    # L = Σ s²ρ(‖e_k‖²/s²) + λΣ‖u‖², g = 2Σ w_k S_kᵀ W e_k + 2λΣ D_kᵀu_k, G = Σ w_k S_kᵀ W S_k + λΣ D_kᵀD_k
    # with w_k = ρ'(‖e_k‖²/s²); the control penalty stays quadratic.
    model, controller, times, reference, x0, _ = dubins_problem(control_weight=1e-3, duration=2.0)
    hub = HuberLoss(0.02)
    loss = TrackingLoss(WEIGHTS, 1e-3, robust=hub)
    run, sens = _sensitivities(
        model,
        controller,
        times,
        reference,
        x0,
        loss,
        torch.tensor([8.0, 3.0, 6.0, 2.0]),
        keep_sensitivities=True,
        chunk_size=37,
    )
    S, D = sens.state_sensitivities[0][:, :2], sens.control_sensitivities[0]
    e = run.states[0, :, :2] - run.reference["state"][0, :, :2]
    u = run.controls[0]
    z = (e * e).sum(-1) / hub.scale**2
    w = hub.rho_prime(z)
    assert (w < 1).sum() >= 10 and (w == 1).sum() >= 10  # samples inside and outside the scale
    lam = 1e-3
    torch.testing.assert_close(sens.loss[0], hub.scale**2 * hub.rho(z).sum() + lam * (u * u).sum(), rtol=1e-13, atol=0)
    grad = 2 * torch.einsum("k,ki,kip->p", w, e, S) + 2 * lam * torch.einsum("ki,kip->p", u, D)
    gram = torch.einsum("k,kip,kiq->pq", w, S, S) + lam * torch.einsum("kip,kiq->pq", D, D)
    torch.testing.assert_close(sens.grad[0], grad, rtol=1e-11, atol=1e-14)
    torch.testing.assert_close(sens.gram[0], gram, rtol=1e-11, atol=1e-14)
    # and the square-root form is that of the reweighted rows: RᵀR = G, 2Rᵀ(Qᵀr) = g
    R, qtr = sens.factor[0], sens.qtr[0]
    torch.testing.assert_close(R.T @ R, gram, rtol=1e-10, atol=1e-12 * gram.abs().max().item())
    torch.testing.assert_close(2 * R.T @ qtr, grad, rtol=1e-10, atol=1e-12 * grad.abs().max().item())
    # the RMSE stays the plain tracking RMSE
    torch.testing.assert_close(sens.rmse[0], (e * e).sum(-1).mean().sqrt(), rtol=1e-13, atol=0)


def test_the_linear_robust_loss_is_the_quadratic_loss():
    model, controller, times, reference, x0, plain = dubins_problem(control_weight=1e-3, duration=2.0)
    linear = TrackingLoss(WEIGHTS, 1e-3, robust="linear", robust_scale=0.5)
    theta = torch.tensor([5.0, 5.0, 5.0, 5.0])
    _, a = _sensitivities(model, controller, times, reference, x0, plain, theta)
    _, b = _sensitivities(model, controller, times, reference, x0, linear, theta)
    for field in ("loss", "rmse", "grad", "gram"):
        torch.testing.assert_close(getattr(b, field), getattr(a, field), rtol=1e-13, atol=0)


def test_robust_options_are_checked():
    with pytest.raises(ValueError, match="TrackingLoss.robust: .*unknown robust loss 'tukey'"):
        TrackingLoss(WEIGHTS, robust="tukey")
    with pytest.raises(ValueError, match="TrackingLoss.robust: .*scale must be a positive"):
        TrackingLoss(WEIGHTS, robust="huber", robust_scale=0.0)
    with pytest.raises(ValueError, match="TrackingLoss.robust: .*set the scale on the instance"):
        TrackingLoss(WEIGHTS, robust=HuberLoss(0.1), robust_scale=2.0)


class _DoubleIntegrator(System):
    """``ṗ = v``, ``v̇ = u``: linear, so the outliers below reach the residuals and nothing else."""

    state_dim = 2
    control_dim = 1

    def rhs(self, x, u):
        return torch.stack([x[..., 1], u[..., 0]], dim=-1)


class _PD(Controller):
    """``u = k_p (p_c − p) + k_d (v_c − v) + a_c`` for the command ``ref["command"] = (p_c, v_c, a_c)``."""

    def __init__(self, k_p: float, k_d: float):
        super().__init__()
        self.add_gain("k_p", k_p, lower=0.0)
        self.add_gain("k_d", k_d, lower=0.0)

    def forward(self, x, ref):
        c = ref["command"]
        return (self.k_p * (c[..., 0] - x[..., 0]) + self.k_d * (c[..., 1] - x[..., 1]) + c[..., 2])[..., None]


TRUE_GAINS = (4.0, 3.0)


def _tune_against_log(loss: TrackingLoss, outliers: bool) -> torch.Tensor:
    """Fit the PD gains so that the simulated response matches a logged response of the true gains.

    The log (the loss's ``reference["state"]``) is the true closed loop's position, measured; with
    ``outliers`` every 20th measurement is off by +0.5 (a sensor glitch). The controller follows the clean
    command, so the glitches change the residuals only, not the Jacobians.
    """
    model = _DoubleIntegrator()
    times = torch.arange(0.0, 4.0, 0.01, dtype=torch.float64)
    command = torch.stack([torch.sin(2 * times), 2 * torch.cos(2 * times), -4 * torch.sin(2 * times)], dim=-1)
    x0 = torch.tensor([0.5, 0.0], dtype=torch.float64)
    truth = rollout(
        DiscretePlant(model),
        _PD(*TRUE_GAINS).double(),
        {"state": torch.zeros(times.numel(), 2, dtype=torch.float64), "command": command},
        x0,
        times,
    ).states[0]
    log = truth.clone()
    if outliers:
        log[5::20, 0] += 0.5
    reference = {"state": log, "command": command}
    controller = _PD(1.0, 1.0).double()
    optimizer = AdaptiveLevenbergMarquardt(controller.parameters())
    tuner = Tuner(model, controller, reference, times, x0, loss, optimizer, plant=DiscretePlant(model), check=False)
    tuner.run(40)
    return controller.gains_vector().detach().clone()


def test_huber_tuning_against_a_log_with_outliers_is_less_biased():
    # Without outliers both losses recover the true gains (a zero-residual fit); with 5 % outliers of
    # +0.5 least squares is pulled away from them, Huber (scale 0.05) much less.
    truth = torch.tensor(TRUE_GAINS, dtype=torch.float64)
    plain = TrackingLoss([1.0, 0.0])
    huber = TrackingLoss([1.0, 0.0], robust="huber", robust_scale=0.05)
    for loss in (plain, huber):
        torch.testing.assert_close(_tune_against_log(loss, outliers=False), truth, rtol=1e-6, atol=0)
    bias_ls = (_tune_against_log(plain, outliers=True) - truth).norm() / truth.norm()
    bias_huber = (_tune_against_log(huber, outliers=True) - truth).norm() / truth.norm()
    assert bias_huber < bias_ls / 5, (bias_ls, bias_huber)


def test_the_robust_loss_comes_from_the_experiment_config():
    from difftune_torch import compose
    from difftune_torch.builder import build_experiment

    assert build_experiment(compose("experiment.duration=0.5")).loss.robust is None
    loss = build_experiment(
        compose("experiment.duration=0.5", "experiment.loss.robust=huber", "experiment.loss.robust_scale=0.1")
    ).loss
    assert loss.robust == "huber" and loss.sample_weights(torch.tensor([[[0.0, 0.4]]])).item() == pytest.approx(0.25)
    with pytest.raises(ValueError, match="experiment.loss.*unknown robust loss 'tukey'"):
        build_experiment(compose("experiment.duration=0.5", "experiment.loss.robust=tukey"))
