"""Robust losses: values and derivatives against scipy's definitions and central finite differences,
the IRLS identities, and a robust fit against scipy.optimize.least_squares."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from difftune_torch.optim import (
    AdaptiveLevenbergMarquardt,
    CauchyLoss,
    HuberLoss,
    QuadraticModel,
    RobustLoss,
    SoftL1Loss,
    TrivialLoss,
    irls_weights,
    robust_loss,
)

DT = torch.float64
NAMES = ["linear", "huber", "soft_l1", "cauchy"]

# z on both sides of Huber's kink at z = 1, from tiny to large, but not at the kink itself
Z = torch.tensor([0.0, 1e-8, 0.01, 0.3, 0.9, 0.999, 1.001, 1.5, 4.0, 37.0, 1e4], dtype=DT)


def _scipy_rho(name: str, z: np.ndarray) -> np.ndarray:
    """scipy's own (ρ, ρ', ρ'') rows for ``z``, from its table of implemented losses."""
    from scipy.optimize._lsq.least_squares import IMPLEMENTED_LOSSES

    rho = np.empty((3, z.size))
    if name == "linear":
        rho[0], rho[1], rho[2] = z, 1.0, 0.0
    else:
        IMPLEMENTED_LOSSES[name](z, rho, cost_only=False)
    return rho


def _closed_form(name: str, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ρ and ρ' written out from scipy.optimize.least_squares' documentation."""
    if name == "linear":
        return z, np.ones_like(z)
    if name == "huber":
        big = z > 1
        zz = np.where(big, z, 1.0)
        return np.where(big, 2 * np.sqrt(zz) - 1, z), np.where(big, 1 / np.sqrt(zz), 1.0)
    if name == "soft_l1":
        return 2 * (np.sqrt(1 + z) - 1), 1 / np.sqrt(1 + z)
    assert name == "cauchy"
    return np.log1p(z), 1 / (1 + z)


@pytest.mark.parametrize("name", NAMES)
def test_rho_and_rho_prime_match_scipy(name):
    loss = robust_loss(name)
    z = Z.numpy()
    ref = _scipy_rho(name, z)
    rho0, rho1 = _closed_form(name, z)
    np.testing.assert_allclose(loss.rho(Z).numpy(), ref[0], rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(loss.rho_prime(Z).numpy(), ref[1], rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(loss.rho(Z).numpy(), rho0, rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(loss.rho_prime(Z).numpy(), rho1, rtol=1e-14, atol=1e-300)
    # the normalisation every leaf promises: rho(0) = 0, rho'(0) = 1
    assert loss.rho(Z[:1]).item() == 0.0
    assert loss.rho_prime(Z[:1]).item() == 1.0


@pytest.mark.parametrize("name", NAMES)
def test_rho_prime_is_the_derivative_of_rho(name):
    """ρ'(z) against a central difference of ρ (h = 1e-6·max(1, z): truncation error O(h²·ρ''') ≪ 1e-7)."""
    loss = robust_loss(name)
    z = Z[Z > 1e-3]
    h = 1e-6 * z.clamp(min=1.0)
    fd = (loss.rho(z + h) - loss.rho(z - h)) / (2 * h)
    torch.testing.assert_close(loss.rho_prime(z), fd, rtol=1e-7, atol=1e-12)
    # and autograd agrees with the analytic derivative, including on both sides of Huber's kink
    zz = z.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(loss.rho(zz).sum(), zz)
    torch.testing.assert_close(auto, loss.rho_prime(z), rtol=1e-13, atol=0.0)


def test_huber_is_continuous_with_its_derivative_at_the_kink():
    hub = HuberLoss()
    z = torch.tensor([1.0 - 1e-12, 1.0, 1.0 + 1e-12], dtype=DT)
    torch.testing.assert_close(hub.rho(z), z.new_tensor([1.0, 1.0, 1.0]), rtol=0, atol=1e-11)
    torch.testing.assert_close(hub.rho_prime(z), z.new_tensor([1.0, 1.0, 1.0]), rtol=0, atol=1e-11)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("scale", [1.0, 0.3, 2.5])
def test_loss_is_twice_scipys_cost(name, scale):
    """scipy's cost is ½ Σ s² ρ((r/s)²); ours is Σ s² ρ((r/s)²) (the package's L = ‖r‖² convention)."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2, 15)
    y = 1.5 * np.exp(-0.7 * t) + 0.05 * rng.standard_normal(t.size)
    y[[3, 9]] += [2.0, -1.5]  # two outliers, beyond every scale tried

    def fun(x):
        return x[0] * np.exp(-x[1] * t) - y

    res = least_squares(fun, [1.0, 1.0], loss=name, f_scale=scale, method="trf", max_nfev=5)
    ours = robust_loss(name, scale=scale).loss(torch.as_tensor(res.fun))
    assert ours.item() == pytest.approx(2.0 * res.cost, rel=1e-13)


@pytest.mark.parametrize("name", ["huber", "soft_l1", "cauchy"])
def test_irls_reweighting_gives_the_exact_gradient(name):
    """2 J̃ᵀr̃ with r̃ = √w r, J̃ = √w J equals the autograd gradient of Σ s²ρ((r/s)²), which matches a
    central finite difference; and autograd of the reweighted residual gives exactly √w J."""
    loss = robust_loss(name, scale=0.4)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(12, 3, generator=g, dtype=DT)
    b = torch.randn(12, generator=g, dtype=DT) * 2.0

    def resid(x):
        return torch.tanh(a @ x) * 3.0 - b

    x = torch.randn(3, generator=g, dtype=DT)
    r = resid(x)
    jac = torch.autograd.functional.jacobian(resid, x)
    w = irls_weights(r, loss)
    assert not w.requires_grad
    rt, jt = w.sqrt() * r, w.sqrt()[:, None] * jac
    grad_irls = 2.0 * jt.T @ rt

    xx = x.clone().requires_grad_(True)
    (grad_auto,) = torch.autograd.grad(loss.loss(resid(xx)), xx)
    torch.testing.assert_close(grad_irls, grad_auto, rtol=1e-12, atol=1e-14)

    h = 1e-6
    fd = torch.stack(
        [(loss.loss(resid(x + h * e)) - loss.loss(resid(x - h * e))) / (2 * h) for e in torch.eye(3, dtype=DT)]
    )
    torch.testing.assert_close(grad_irls, fd, rtol=1e-6, atol=1e-8)

    # the reweighted residual, with the weights held fixed, differentiates to √w·J
    jac_t = torch.autograd.functional.jacobian(lambda v: irls_weights(resid(x), loss).sqrt() * resid(v), x)
    torch.testing.assert_close(jac_t, jt, rtol=1e-13, atol=0.0)
    # the IRLS Gram matrix is JᵀWJ
    torch.testing.assert_close(jt.T @ jt, jac.T @ torch.diag(w) @ jac, rtol=1e-12, atol=1e-14)


def test_trivial_loss_is_least_squares_at_any_scale():
    r = torch.tensor([0.5, -3.0, 10.0], dtype=DT)
    for scale in (0.1, 1.0, 7.0):
        lin = TrivialLoss(scale)
        assert lin.loss(r).item() == pytest.approx((r**2).sum().item(), rel=1e-15)
        assert torch.equal(irls_weights(r, lin), torch.ones_like(r))
    assert torch.equal(irls_weights(r, None), torch.ones_like(r))


def test_weights_downweight_outliers_only():
    """Inside the scale Huber's weight is 1; beyond it every robust weight is < 1 and decreasing in |r|."""
    r = torch.tensor([0.1, -0.5, 1.0, 2.0, -4.0, 8.0], dtype=DT)
    w = irls_weights(r, HuberLoss(scale=1.0))
    torch.testing.assert_close(w[:3], torch.ones(3, dtype=DT))
    torch.testing.assert_close(w[3:], 1.0 / r[3:].abs())
    for cls in (SoftL1Loss, CauchyLoss):
        wc = irls_weights(r, cls(scale=1.0))
        order = r.abs().argsort()
        assert (wc[order].diff() < 0).all() and (wc < 1).all() and (wc > 0).all()


def test_robust_fit_matches_scipy():
    """Minimising the Huber loss of a line fit with outliers through IRLS models (loss = robust loss,
    grad = 2J̃ᵀr̃, gram = J̃ᵀJ̃) reaches scipy's least_squares(loss='huber') minimiser.  The problem is
    convex (a linear model), so the minimiser is unique."""
    rng = np.random.default_rng(7)
    t = np.linspace(-1, 1, 40)
    y = 0.8 * t - 0.3 + 0.02 * rng.standard_normal(t.size)
    y[[5, 17, 30]] += [1.0, -2.0, 1.5]
    scale = 0.05
    ref = least_squares(
        lambda x: x[0] * t + x[1] - y,
        [0.0, 0.0],
        loss="huber",
        f_scale=scale,
        method="trf",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    tt, yy = torch.as_tensor(t), torch.as_tensor(y)
    jac = torch.stack([tt, torch.ones_like(tt)], dim=-1)
    hub = HuberLoss(scale)
    x = torch.zeros(2, dtype=DT, requires_grad=True)
    opt = AdaptiveLevenbergMarquardt([x])

    def closure():
        with torch.no_grad():
            r = x[0] * tt + x[1] - yy
            w = irls_weights(r, hub).sqrt()
            m = QuadraticModel.from_residuals(w * r, w[:, None] * jac)
            return QuadraticModel(hub.loss(r), m.grad, m.gram)

    for _ in range(100):
        opt.step(closure)
    np.testing.assert_allclose(x.detach().numpy(), ref.x, rtol=0, atol=1e-8)
    assert closure().loss.item() == pytest.approx(2 * ref.cost, rel=1e-10)
    # the least-squares line is pulled away by the outliers; the Huber line is not
    ls = np.linalg.lstsq(np.stack([t, np.ones_like(t)], 1), y, rcond=None)[0]
    assert abs(x[1].item() + 0.3) < 0.02 < abs(ls[1] + 0.3) + abs(ls[0] - 0.8)


def test_robust_loss_specs_and_errors():
    assert isinstance(robust_loss(None), TrivialLoss)
    assert robust_loss("Huber", scale=2.0) == HuberLoss(2.0)
    inst = CauchyLoss(0.5)
    assert robust_loss(inst) is inst
    assert {robust_loss(n).name for n in NAMES} == set(NAMES)
    with pytest.raises(ValueError, match="unknown robust loss 'tukey'"):
        robust_loss("tukey")
    with pytest.raises(ValueError, match="set the scale on the instance"):
        robust_loss(inst, scale=3.0)
    with pytest.raises(ValueError, match="expected a name"):
        robust_loss(3)  # type: ignore[arg-type]
    for bad in (0.0, -1.0, math.inf, math.nan, "1", True):
        with pytest.raises(ValueError, match="HuberLoss: scale must be"):
            HuberLoss(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="residuals must be a Tensor"):
        irls_weights([1.0, 2.0], "huber")  # type: ignore[arg-type]


def test_a_subclass_overrides_two_methods():
    class Arctan(RobustLoss):
        def rho(self, z):
            return torch.atan(z)

        def rho_prime(self, z):
            return 1.0 / (1.0 + z * z)

    r = torch.tensor([0.2, 3.0], dtype=DT)
    loss = Arctan(scale=2.0)
    expected = 4.0 * np.arctan((r.numpy() / 2.0) ** 2)
    np.testing.assert_allclose(loss.loss(r).item(), expected.sum(), rtol=1e-14)
    np.testing.assert_allclose(irls_weights(r, loss).numpy(), _scipy_rho("arctan", (r.numpy() / 2) ** 2)[1], rtol=1e-14)
    with pytest.raises(NotImplementedError, match="must implement rho"):
        RobustLoss().loss(r)
