"""What a closure may return and how bad input is reported; lr groups; memoised closures."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import ALM, GN, LS, QuadraticModel
from tests.optim.helpers import DT, OPTIMIZERS, exp_fit_data, exp_residuals


def _params():
    return torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT)), torch.nn.Parameter(torch.zeros(1, dtype=DT))


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_residual_without_a_graph_is_an_error_not_convergence(name):
    t, y = exp_fit_data()
    ab, c = _params()
    opt = OPTIMIZERS[name]([ab, c])

    def closure():
        with torch.no_grad():
            return exp_residuals(ab, c, t, y)

    with pytest.raises(ValueError, match=r"no autograd graph.*no_grad\(\) or detached r"):
        opt.step(closure)
    with pytest.raises(ValueError, match="no autograd graph"):
        opt.step(lambda: exp_residuals(ab, c, t, y).detach())


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_frozen_parameters_are_skipped(name):
    t, y = exp_fit_data()
    ab, c = _params()
    c.requires_grad_(False)
    opt = OPTIMIZERS[name]([ab, c])
    for _ in range(3):
        opt.step(lambda: exp_residuals(ab, c, t, y))
    assert c.item() == 0.0 and not torch.equal(ab.detach(), torch.tensor([1.0, 0.5], dtype=DT))
    ab.requires_grad_(False)
    with pytest.raises(ValueError, match="no parameter requires a gradient"):
        opt.step(lambda: exp_residuals(ab, c, t, y))


def test_mixed_dtypes_name_both_and_the_fix():
    a = torch.nn.Parameter(torch.zeros(2, dtype=torch.float32))
    b = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"one dtype.*float32.*float64.*double\(\)"):
        ALM([a, b])
    opt = ALM([a])
    with pytest.raises(ValueError, match="one dtype"):
        opt.add_param_group({"params": [b]})


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_a_scalar_loss_closure_is_told_to_return_the_residuals(name):
    t, y = exp_fit_data()
    ab, c = _params()
    opt = OPTIMIZERS[name]([ab, c])
    with pytest.raises(ValueError, match=r"scalar.*residual vector r.*L = ‖r‖²"):
        opt.step(lambda: (exp_residuals(ab, c, t, y) ** 2).sum())


def test_qtr_that_does_not_match_grad_is_rejected():
    J = torch.eye(2, dtype=DT)
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    model = QuadraticModel(
        torch.tensor(1.0, dtype=DT), torch.ones(2, dtype=DT), factor=J, qtr=torch.tensor([5.0, 0.0], dtype=DT)
    )
    with pytest.raises(ValueError, match=r"qtr does not match its grad"):
        GN([x]).step(lambda: model)


def test_group_lr_scales_the_step_and_a_scheduler_drives_it():
    A = torch.tensor([[2.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=DT)
    b = torch.tensor([1.0, 2.0, 0.5], dtype=DT)
    x_full, x_half = (torch.nn.Parameter(torch.zeros(2, dtype=DT)) for _ in range(2))
    GN([x_full]).step(lambda: A @ x_full - b)
    GN([{"params": [x_half], "lr": 0.5}]).step(lambda: A @ x_half - b)
    torch.testing.assert_close(x_half.detach(), 0.5 * x_full.detach())
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = LS([x], safeguard=False)
    assert opt.param_groups[0]["lr"] == 1.0
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    opt.step(lambda: A @ x - b)
    sched.step()
    assert opt.param_groups[0]["lr"] == 0.5
    with pytest.raises(ValueError, match="'lr'"):
        LS([{"params": [torch.nn.Parameter(torch.zeros(1))], "lr": -1.0}])


def test_a_memoised_residual_closure_keeps_its_graph_and_saves_evaluations():
    t, y = exp_fit_data()
    ab, c = _params()
    cache: dict = {}
    computed = []

    def closure():
        key = tuple(ab.detach().tolist() + c.detach().tolist())
        if key not in cache:
            computed.append(key)
            cache.clear()  # keep the last residual only, graph and all
            cache[key] = exp_residuals(ab, c, t, y)
        return cache[key]

    opt = ALM([ab, c])
    reference = ALM([torch.nn.Parameter(ab.detach().clone()), torch.nn.Parameter(c.detach().clone())])
    ra, rc = reference.param_groups[0]["params"]
    evals = 0
    for _ in range(15):
        opt.step(closure)  # an accepted trial's residual is reused for the next Jacobian
        reference.step(lambda: exp_residuals(ra, rc, t, y))
        evals += opt.last_step_info().n_evals
    torch.testing.assert_close(ab.detach(), ra.detach(), rtol=1e-12, atol=1e-14)
    assert len(computed) < evals  # fewer residual computations than closure calls


def test_weights_and_blocks_equal_the_hand_weighted_residual():
    t, y = exp_fit_data()
    w = torch.linspace(0.5, 2.0, 20, dtype=DT)
    runs = []
    for how in ("hand", "weights", "blocks"):
        ab, c = _params()
        if how == "hand":
            opt, closure = ALM([ab, c]), lambda ab=ab, c=c: torch.sqrt(w) * exp_residuals(ab, c, t, y)
        elif how == "weights":
            opt, closure = ALM([ab, c], weights=w), lambda ab=ab, c=c: exp_residuals(ab, c, t, y)
        else:
            opt = ALM([ab, c], weights=(w[:8], w[8:]))

            def closure(ab=ab, c=c):
                return exp_residuals(ab, c, t, y)[:8], exp_residuals(ab, c, t, y)[8:]

        losses = [float(opt.step(closure)) for _ in range(6)]
        runs.append((ab.detach().clone(), losses))
    for ab, losses in runs[1:]:
        torch.testing.assert_close(ab, runs[0][0], rtol=1e-12, atol=1e-14)
        assert losses == pytest.approx(runs[0][1], rel=1e-12)


def test_weight_blocks_must_match_the_residual_blocks():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = ALM([x], weights=(torch.ones(2, dtype=DT),))
    with pytest.raises(ValueError, match="'weights' has 1 block"):
        opt.step(lambda: (x - 1.0, x + 1.0))
    with pytest.raises(ValueError, match="non-negative"):
        ALM([x], weights=-torch.ones(2, dtype=DT))


def test_robust_model_gradient_is_the_robust_loss_gradient():
    # the IRLS model's grad = 2 J̃ᵀ r̃ against central finite differences of Σ s² ρ((r/s)²)
    from difftune_torch.optim.robust import robust_loss

    t, y = exp_fit_data()
    y = y.clone()
    y[3] += 2.0  # an outlier
    theta = torch.tensor([1.7, 0.9, 0.3], dtype=DT)
    loss_fn = robust_loss("cauchy", scale=0.1)

    def loss_at(v):
        return float(loss_fn.loss(exp_residuals(v[:2], v[2:], t, y)))

    class Grab(ALM):
        def compute_step(self, model, state):
            self.grad = model.grad[0].clone()
            return super().compute_step(model, state)

    v = torch.nn.Parameter(theta.clone())
    opt = Grab([v], robust=loss_fn)
    start = opt.step(lambda: exp_residuals(v[:2], v[2:], t, y))
    assert float(start) == pytest.approx(loss_at(theta), rel=1e-14)
    h = 1e-6
    fd = torch.tensor([(loss_at(theta + h * e) - loss_at(theta - h * e)) / (2 * h) for e in torch.eye(3, dtype=DT)])
    torch.testing.assert_close(opt.grad, fd, rtol=1e-6, atol=1e-8)


def test_huber_fit_matches_scipy_and_resists_the_outliers():
    scipy_opt = pytest.importorskip("scipy.optimize")
    t, y = exp_fit_data()
    y = y.clone()
    y[[2, 9, 15]] += torch.tensor([3.0, -2.0, 4.0], dtype=DT)
    ab, c = _params()
    opt = ALM([ab, c], robust="huber", ftol=1e-14, xtol=1e-14, gtol=1e-14)
    for _ in range(200):
        opt.step(lambda: exp_residuals(ab, c, t, y))
        if opt.last_step_info().status != "running":
            break

    def fun(v):
        vt = torch.tensor(v, dtype=DT)
        return exp_residuals(vt[:2], vt[2:], t, y).numpy()

    ref = scipy_opt.least_squares(
        fun, [1.0, 0.5, 0.0], loss="huber", method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15
    ).x
    torch.testing.assert_close(torch.cat([ab.detach(), c.detach()]), torch.tensor(ref, dtype=DT), rtol=1e-6, atol=1e-8)
