"""Small batched linear-algebra helpers shared by the update rules (private)."""

from __future__ import annotations

import torch
from torch import Tensor

from ._jacobian import JacobianOperator
from .quadratic_model import QuadraticModel


def bdot(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise dot product of two ``(B, p)`` tensors -> ``(B,)``."""
    return (a * b).sum(-1)


def bmv(m: Tensor, v: Tensor) -> Tensor:
    """Batched matrix-vector product ``(B, p, p) @ (B, p) -> (B, p)``."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def symmetrize(m: Tensor) -> Tensor:
    return 0.5 * (m + m.transpose(-1, -2))


def default_rcond(p: int, dtype: torch.dtype) -> float:
    return max(p, 1) * torch.finfo(dtype).eps


def kept_directions(values: Tensor, rcond: float) -> Tensor:
    """The singular values of a factor (or eigenvalues of ``G``) ``(B, q)`` a Gauss-Newton step keeps: positive
    and above ``rcond`` times the largest."""
    return (values > rcond * values.amax(-1, keepdim=True)) & (values > 0)


def pinv_solve(gram: Tensor, rhs: Tensor, rcond: float) -> Tensor:
    """``G⁺ rhs`` for symmetric positive semi-definite ``G (B, p, p)``.

    Eigenvalues at or below ``rcond * λ_max`` (and all non-positive ones) are
    treated as zero, so a singular or ill-conditioned ``G`` gives the
    minimum-norm least-squares solution instead of an error or a NaN.
    """
    evals, evecs = torch.linalg.eigh(symmetrize(gram))
    return _pinv_apply(evals, evecs, rhs, rcond)


def damped_solve(gram: Tensor, damping: Tensor, rhs: Tensor) -> Tensor:
    """``(G + μ I)⁻¹ rhs`` with ``damping μ (B,)`` (``μ > 0``).

    Cholesky first; if a factorisation fails (``μ`` lost in round-off against a
    huge ``G``) that problem falls back to the eigen-decomposition with the
    damping added to the clipped eigenvalues, which cannot fail.
    """
    p = gram.shape[-1]
    eye = torch.eye(p, dtype=gram.dtype, device=gram.device)
    a = symmetrize(gram) + damping[:, None, None] * eye
    chol, info = torch.linalg.cholesky_ex(a)
    out = torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
    bad = (info != 0) | ~torch.isfinite(out).all(-1)
    if bad.any():
        evals, evecs = torch.linalg.eigh(symmetrize(gram[bad]))
        evals = evals.clamp_min(0.0) + damping[bad, None]
        coeff = (evecs.transpose(-1, -2) @ rhs[bad].unsqueeze(-1)).squeeze(-1) / evals
        out = out.clone()
        out[bad] = bmv(evecs, coeff)
    return out


# ----------------------------------------------------------------- square-root solves
def default_rcond_svd(k: int, p: int, dtype: torch.dtype) -> float:
    """Relative singular-value cut-off ``max(k, p)·eps`` (LAPACK's and numpy's ``lstsq`` default)."""
    return max(k, p, 1) * torch.finfo(dtype).eps


def svd_of(model) -> tuple[Tensor, Tensor, Tensor]:
    """Thin SVD ``U S Vᵀ`` of ``model.factor`` ``(B, k, p)``, computed once per model object."""
    cached = getattr(model, "_svd", None)
    if cached is None:
        cached = torch.linalg.svd(model.factor, full_matrices=False)
        model._svd = cached
    return cached


def eigh_of(model) -> tuple[Tensor, Tensor]:
    """Eigen-decomposition ``(λ, V)`` (ascending) of ``model.gram`` ``(B, p, p)``, computed once per model
    object: a model without a factor derives every solve from it, as one with a factor does from
    :func:`svd_of`."""
    cached = getattr(model, "_eigh", None)
    if cached is None:
        cached = torch.linalg.eigh(symmetrize(model.gram))
        model._eigh = cached
    return cached


def _pinv_apply(evals: Tensor, evecs: Tensor, rhs: Tensor, rcond: float) -> Tensor:
    keep = kept_directions(evals, rcond)
    inv = torch.where(keep, 1.0 / torch.where(keep, evals, torch.ones_like(evals)), torch.zeros_like(evals))
    coeff = (evecs.transpose(-1, -2) @ rhs.unsqueeze(-1)).squeeze(-1) * inv
    return bmv(evecs, coeff)


def _is_operator(factor) -> bool:
    return factor is not None and not isinstance(factor, Tensor)


def cgls(
    op, b: Tensor, damping: Tensor | float = 0.0, max_iterations: int | None = None, rtol: float | None = None
) -> Tensor:
    """``argmin ‖A x − b‖² + μ ‖x‖²`` by conjugate gradients on the normal equations (CGLS), with the
    products ``A v`` and ``Aᵀ u`` of a matrix-free operator (``op.mv``, ``op.rmv``); ``x₀ = 0``, so for
    ``μ = 0`` it tends to the minimum-norm solution.  Stops when ``‖Aᵀ(b − Ax) − μx‖ ≤ rtol‖Aᵀb‖``
    (default ``rtol = √eps``) or after ``max_iterations`` (default ``min(M, p, 500)``) iterations."""
    _, m, p = op.shape
    if max_iterations is None:
        max_iterations = min(m, p, 500)
    if rtol is None:
        rtol = torch.finfo(b.dtype).eps ** 0.5
    mu = torch.as_tensor(damping, dtype=b.dtype, device=b.device).reshape(-1)
    x = torch.zeros(1, p, dtype=b.dtype, device=b.device)
    res = b.clone()
    s = op.rmv(res)
    d = s.clone()
    gamma = bdot(s, s)
    stop = (rtol**2) * gamma
    for _ in range(max_iterations):
        if not bool((gamma > stop).any()):
            break
        q = op.mv(d)
        delta = bdot(q, q) + mu * bdot(d, d)
        if not bool((delta > 0).all()):
            break
        alpha = gamma / delta
        x = x + alpha[:, None] * d
        res = res - alpha[:, None] * q
        s = op.rmv(res) - mu[:, None] * x
        new_gamma = bdot(s, s)
        d = s + (new_gamma / gamma)[:, None] * d
        gamma = new_gamma
    return x


def solve_least_squares(model, rcond: float | None = None) -> Tensor:
    """The minimum-norm minimiser ``ε = −½ G⁺ g`` ``(B, p)`` of the model ``L + gᵀε + εᵀGε``.

    With a factor ``R`` (``G = RᵀR``) it is solved on ``R`` by its SVD, singular values at or below
    ``rcond · σ_max`` dropped (default ``max(k, p)·eps``), as ``−V Σ⁺ Uᵀ qtr`` when the model carries
    ``qtr`` and ``−½ V Σ⁺² Vᵀ g`` otherwise; matrix-free by CGLS on ``min ‖Rε + qtr‖``; with ``gram``
    only by the eigen-decomposition of ``G``, eigenvalues at or below ``rcond · λ_max`` dropped
    (default ``p·eps``).
    """
    factor = model.factor
    if _is_operator(factor):
        return cgls(factor, -model.qtr)
    if factor is None:
        p = model.grad.shape[-1]
        cut = default_rcond(p, model.grad.dtype) if rcond is None else rcond
        return -0.5 * _pinv_apply(*eigh_of(model), model.grad, cut)
    k, p = factor.shape[-2:]
    if rcond is None:
        rcond = default_rcond_svd(k, p, factor.dtype)
    u, sv, vh = svd_of(model)
    keep = kept_directions(sv, rcond)
    safe = torch.where(keep, sv, torch.ones_like(sv))
    if model.qtr is not None:
        coeff = torch.where(
            keep, (u.transpose(-1, -2) @ model.qtr.unsqueeze(-1)).squeeze(-1) / safe, torch.zeros_like(sv)
        )
        return -bmv(vh.transpose(-1, -2), coeff)
    coeff = torch.where(keep, bmv(vh, model.grad) / (safe * safe), torch.zeros_like(sv))
    return -0.5 * bmv(vh.transpose(-1, -2), coeff)


def pseudo_rank(model) -> Tensor:
    """The number of singular values of the factor above :func:`solve_least_squares`'s default cut-off
    (eigenvalues of ``G`` with ``gram`` only) ``(B,)``, the rank its Gauss-Newton step works with."""
    factor = model.factor
    if factor is None:
        evals = eigh_of(model)[0]
        cut = default_rcond(evals.shape[-1], evals.dtype)
        return kept_directions(evals, cut).sum(-1)
    k, p = factor.shape[-2:]
    sv = svd_of(model)[1]
    return kept_directions(sv, default_rcond_svd(k, p, sv.dtype)).sum(-1)


def gauss_newton_spectrum(model, rcond: float | None = None) -> tuple[Tensor, Tensor, Tensor] | None:
    """The Gauss-Newton step in the model's singular basis: ``(V, c, rank)`` with ``V`` ``(B, p, q)`` the right
    singular vectors of the factor (eigenvectors of ``G`` with ``gram`` only) in order of decreasing singular
    value, ``c`` ``(B, q)`` the step's coefficients along them and ``rank`` ``(B,)`` how many are kept, so that
    ``−V[..., :k] c[:k]`` is the minimiser of the model over the ``k`` dominant directions and ``k = rank``
    gives :func:`solve_least_squares`'s step (same cut-offs: ``c = 0`` beyond ``rank``).

    With a factor and ``qtr``: ``cᵢ = uᵢᵀqtr / σᵢ``; with a factor only: ``cᵢ = ½ vᵢᵀg / σᵢ²``; with ``gram``
    only: ``cᵢ = ½ vᵢᵀg / λᵢ``.  ``None`` for a matrix-free factor (no basis is formed)."""
    factor = model.factor
    if _is_operator(factor):
        return None
    if factor is None:
        p = model.grad.shape[-1]
        evals, evecs = eigh_of(model)
        evals, basis = evals.flip(-1), evecs.flip(-1)
        cut = default_rcond(p, model.grad.dtype) if rcond is None else rcond
        keep = kept_directions(evals, cut)
        safe = torch.where(keep, evals, torch.ones_like(evals))
        coeff = torch.where(keep, 0.5 * bmv(basis.transpose(-1, -2), model.grad) / safe, torch.zeros_like(evals))
        return basis, coeff, keep.sum(-1)
    k, p = factor.shape[-2:]
    cut = default_rcond_svd(k, p, factor.dtype) if rcond is None else rcond
    u, sv, vh = svd_of(model)
    keep = kept_directions(sv, cut)
    safe = torch.where(keep, sv, torch.ones_like(sv))
    if model.qtr is not None:
        coeff = (u.transpose(-1, -2) @ model.qtr.unsqueeze(-1)).squeeze(-1) / safe
    else:
        coeff = 0.5 * bmv(vh, model.grad) / (safe * safe)
    return vh.transpose(-1, -2), torch.where(keep, coeff, torch.zeros_like(coeff)), keep.sum(-1)


def solve_damped(model, damping: Tensor) -> Tensor:
    """The Levenberg-Marquardt step ``ε = −½ (G + μI)⁻¹ g`` ``(B, p)`` for ``damping μ (B,) > 0``.

    With a factor ``R``: from its SVD, ``−V diag(σ/(σ²+μ)) Uᵀ qtr`` with ``qtr``, else
    ``−½ [V diag(1/(σ²+μ)) Vᵀ g + (g − V Vᵀ g)/μ]``; matrix-free by CGLS on
    ``min ‖Rε + qtr‖² + μ‖ε‖²``; with ``gram`` only by a Cholesky factorisation of ``G + μI``.
    """
    factor = model.factor
    if _is_operator(factor):
        return cgls(factor, -model.qtr, damping)
    if factor is None:
        return -0.5 * damped_solve(model.gram, damping, model.grad)
    u, sv, vh = svd_of(model)
    mu = damping[:, None]
    if model.qtr is not None:
        coeff = sv / (sv * sv + mu) * (u.transpose(-1, -2) @ model.qtr.unsqueeze(-1)).squeeze(-1)
        return -bmv(vh.transpose(-1, -2), coeff)
    half = 0.5 * model.grad
    proj = bmv(vh, half)
    inside = bmv(vh.transpose(-1, -2), proj / (sv * sv + mu))
    outside = (half - bmv(vh.transpose(-1, -2), proj)) / mu
    return -(inside + outside)


def largest_singular_value_squared(op, iterations: int = 20) -> Tensor:
    """``σ_max(A)²`` ``(1,)`` of a matrix-free operator by power iteration on ``AᵀA`` (a lower estimate
    that converges from below)."""
    _, _, p = op.shape
    gen = torch.Generator(device="cpu").manual_seed(0)
    v = torch.randn(1, p, generator=gen, dtype=op.dtype).to(op.r.device)
    v = v / v.norm()
    value = torch.zeros(1, dtype=op.dtype, device=op.r.device)
    for _ in range(iterations):
        w = op.rmv(op.mv(v))
        value = w.norm(dim=-1)
        if not bool((value > 0).all()):
            break
        v = w / value[:, None]
    return value


def _spectral_model(model) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(σ², a, V, keep)`` with ``−½ (G + λI)⁻¹ g = −V (a / (σ² + λ))`` for every ``λ > 0``: from the SVD of
    a dense factor with ``qtr`` (``a = σ·Uᵀqtr``), else from the eigen-decomposition of ``G``
    (``a = ½ Vᵀg``); ``keep`` marks the directions the Gauss-Newton step keeps (``solve_least_squares``'s
    default cut-offs)."""
    factor = model.factor
    if factor is not None and isinstance(factor, Tensor) and model.qtr is not None:
        u, sv, vh = svd_of(model)
        k, p = factor.shape[-2:]
        keep = kept_directions(sv, default_rcond_svd(k, p, sv.dtype))
        a = sv * (u.transpose(-1, -2) @ model.qtr.unsqueeze(-1)).squeeze(-1)
        return sv * sv, a, vh.transpose(-1, -2), keep
    evals, evecs = eigh_of(model)
    evals = evals.clamp_min(0.0)
    keep = kept_directions(evals, default_rcond(evals.shape[-1], evals.dtype))
    a = 0.5 * (evecs.transpose(-1, -2) @ model.grad.unsqueeze(-1)).squeeze(-1)
    return evals, a, evecs, keep


def _default_lm_parameter(lower: Tensor, upper: Tensor) -> Tensor:
    """``λ = max(10⁻³ u, √(l u))``, the secular-equation iteration's restart inside the bracket ``[l, u]``."""
    return torch.maximum(1e-3 * upper, (lower * upper).sqrt())


def trust_region_lm_step(
    model, radius: Tensor, start: Tensor, iterations: int = 10, tolerance: float = 0.1
) -> tuple[Tensor, Tensor]:
    """Moré's trust-region Levenberg-Marquardt step: ``(ε, λ)`` (``(B, p)``, ``(B,)``) with
    ``ε(λ) = −½ (G + λI)⁻¹ g`` and ``‖ε‖`` within ``tolerance · Δ`` of ``radius Δ``, or ``λ = 0`` (the
    Gauss-Newton step) when that is no longer than ``(1 + tolerance) Δ``.

    ``λ`` solves the secular equation ``1/‖ε(λ)‖ = 1/Δ`` by Newton's method, which converges
    monotonically from below: ``λ ← λ + (‖ε‖ − Δ)/Δ · ‖ε‖² / Σ aᵢ²/(σᵢ² + λ)³``, safeguarded in
    ``[l, u]``, ``u = ‖½g‖/Δ`` and ``l`` the Newton step from ``λ = 0`` when ``G`` has full rank
    (J. J. Moré, "The Levenberg-Marquardt algorithm: implementation and theory", 1978; MINPACK ``lmpar``).
    ``start`` is the first guess (the previous ``λ``); at most ``iterations`` Newton steps."""
    if not bool((torch.isfinite(radius) & (radius > 0)).all()):
        raise ValueError(f"trust_region_lm_step: every radius must be positive and finite, got {radius.tolist()}")
    sig2, a, basis, keep = _spectral_model(model)
    safe = torch.where(keep, sig2, torch.ones_like(sig2))
    gn_coeff = torch.where(keep, a / safe, torch.zeros_like(a))
    gn_norm = gn_coeff.norm(dim=-1)
    full_rank = keep.all(-1)
    # Newton step from λ = 0 (a lower bound on the root when G has full rank)
    s3_zero = torch.where(keep, a * a / (safe * safe * safe), torch.zeros_like(a)).sum(-1)
    lower = torch.where(
        full_rank & (s3_zero > 0),
        (gn_norm - radius) / radius * gn_norm**2 / torch.where(s3_zero > 0, s3_zero, torch.ones_like(s3_zero)),
        torch.zeros_like(radius),
    ).clamp_min(0.0)
    upper = a.norm(dim=-1) / radius
    lam = start.to(radius)
    outside = ~((lam > lower) & (lam < upper))
    lam = torch.where(outside, _default_lm_parameter(lower, upper), lam)
    done = gn_norm <= (1.0 + tolerance) * radius
    lam = torch.where(done, torch.zeros_like(lam), lam)
    for _ in range(iterations):
        active = ~done & (lam > 0)
        if not bool(active.any()):
            break
        denom = sig2 + torch.where(active, lam, torch.ones_like(lam))[:, None]
        norm = (a / denom).norm(dim=-1)
        phi = norm - radius
        hit = phi.abs() <= tolerance * radius
        done = done | (active & hit)
        move = active & ~hit
        lower = torch.where(move & (phi > 0), torch.maximum(lower, lam), lower)
        upper = torch.where(move & (phi < 0), torch.minimum(upper, lam), upper)
        s3 = (a * a / (denom * denom * denom)).sum(-1)
        newton = lam + phi / radius * norm**2 / torch.where(s3 > 0, s3, torch.ones_like(s3))
        inside = (newton > lower) & (newton < upper)
        newton = torch.where(inside, newton, _default_lm_parameter(lower, upper))
        lam = torch.where(move, torch.maximum(lower, newton), lam)
    coeff = torch.where(
        (lam > 0)[:, None], a / (sig2 + torch.where(lam > 0, lam, torch.ones_like(lam))[:, None]), gn_coeff
    )
    return -bmv(basis, coeff), lam


def trf_trust_region_step(
    model, radius: Tensor, start: Tensor, iterations: int = 10, tolerance: float = 0.01
) -> tuple[Tensor, Tensor]:
    """The trust-region subproblem step of scipy ``least_squares(method="trf")``: ``(ε, λ)``
    (``(B, p)``, ``(B,)``) with ``ε(λ) = −½ (G + λI)⁻¹ g``.

    Where ``G`` has full rank (a factor with at least ``p`` rows, and no singular value or eigenvalue cut
    off by :func:`_spectral_model`) and the Gauss-Newton step has ``‖ε(0)‖ ≤ Δ``, that step and ``λ = 0``.
    Otherwise ``φ(λ) = ‖ε(λ)‖ − Δ`` is driven towards 0 by at most ``iterations`` steps
    ``λ ← λ − (φ + Δ)/Δ · φ/φ'`` (Newton's method on ``1/‖ε‖ = 1/Δ``), stopping once
    ``|φ| < tolerance · Δ`` (the ``λ`` returned is the one after that update); the bracket starts at
    ``[l, u]``, ``u = ‖½g‖/Δ`` and ``l = −φ(0)/φ'(0)`` for full rank (else 0), is tightened by
    ``l ← max(l, λ − φ/φ')`` and by ``u ← λ`` where ``φ < 0``, and a ``λ`` outside it is reset to
    ``max(10⁻³ u, √(l u))``.  ``start`` is the first guess (the previous ``λ``; reset in the same way,
    and when it is 0 for a rank-deficient ``G``).  The damped step is then rescaled to ``‖ε‖ = Δ`` exactly;
    a ``λ ≤ 0`` after the last update (a singular ``G`` whose minimum-norm Gauss-Newton step is shorter
    than Δ, so the model's minimum lies inside the region) is taken as 0: that minimum-norm step as it
    is.  (J. J. Moré, "The Levenberg-Marquardt algorithm: implementation and theory", 1978, on one SVD
    of ``J``, as scipy's ``trf`` solves it.)"""
    if not bool((torch.isfinite(radius) & (radius > 0)).all()):
        raise ValueError(f"trf_trust_region_step: every radius must be positive and finite, got {radius.tolist()}")
    sig2, a, basis, keep = _spectral_model(model)
    # the thin SVD of a k × p factor has min(k, p) singular values: full rank needs k ≥ p
    full_rank = keep.all(-1) & (keep.shape[-1] >= model.grad.shape[-1])
    safe = torch.where(keep, sig2, torch.ones_like(sig2))
    gn_coeff = torch.where(keep, a / safe, torch.zeros_like(a))
    gn_norm = gn_coeff.norm(dim=-1)
    use_gn = full_rank & (gn_norm <= radius)
    a_norm = a.norm(dim=-1)
    upper = a_norm / radius
    s3_zero = torch.where(keep, a * a / (safe * safe * safe), torch.zeros_like(a)).sum(-1)
    # −φ(0)/φ'(0) = (‖ε(0)‖ − Δ) ‖ε(0)‖ / Σ aᵢ²/σᵢ⁶
    lower = torch.where(
        full_rank & (s3_zero > 0),
        (gn_norm - radius) * gn_norm / torch.where(s3_zero > 0, s3_zero, torch.ones_like(s3_zero)),
        torch.zeros_like(radius),
    )
    lam = start.to(radius)
    lam = torch.where(~torch.isfinite(lam) | (~full_rank & (lam == 0)), _default_lm_parameter(lower, upper), lam)
    # g = 0: nothing to solve (ε = 0); keeps the divisions below away from 0/0
    done = use_gn | ~(a_norm > 0)
    for _ in range(iterations):
        active = ~done
        if not bool(active.any()):
            break
        lam = torch.where(active & ((lam < lower) | (lam > upper)), _default_lm_parameter(lower, upper), lam)
        denom = sig2 + torch.where(active, lam, torch.ones_like(lam))[:, None]
        norm = (a / denom).norm(dim=-1)
        phi = norm - radius
        dphi = -(a * a / (denom * denom * denom)).sum(-1) / torch.where(active, norm, torch.ones_like(norm))
        upper = torch.where(active & (phi < 0), lam, upper)
        ratio = phi / torch.where(active & (dphi < 0), dphi, -torch.ones_like(dphi))
        lower = torch.where(active, torch.maximum(lower, lam - ratio), lower)
        lam = torch.where(active, lam - (phi + radius) * ratio / radius, lam)
        done = done | (active & (phi.abs() < tolerance * radius))
    # the last Newton update can leave λ ≤ 0 where G is singular and the minimum-norm Gauss-Newton step is
    # shorter than Δ (φ < 0 for every λ ≥ 0): the model's minimum lies inside the region, so λ = 0 and that
    # step as it is (stretched to Δ it would overshoot the minimum, and beyond twice it raise the model)
    damped = ~use_gn & (a_norm > 0) & (lam > 0)
    lam = torch.where(damped, lam, torch.zeros_like(lam))
    shift = torch.where(damped, lam, torch.ones_like(lam))
    coeff = torch.where(damped[:, None], a / (sig2 + shift[:, None]), gn_coeff)
    length = coeff.norm(dim=-1)
    stretch = damped & (length > 0)
    rescale = torch.where(stretch, radius / torch.where(length > 0, length, torch.ones_like(length)), 1.0)
    return -bmv(basis, coeff * rescale[:, None]), lam


def reduction(model: QuadraticModel, s: Tensor) -> Tensor:
    """Predicted reduction ``L − L̃(θ + s) = −(gᵀs + sᵀGs)`` (without adding and removing ``L``)."""
    return -(bdot(model.grad, s) + model.curvature(s))


def gram_times(model: QuadraticModel, v: Tensor) -> Tensor:
    """``G v`` ``(B, p)``, through the factor (``Rᵀ(R v)``) where the model carries one."""
    if model.factor is not None and model._gram is None:
        if isinstance(model.factor, JacobianOperator):
            return model.factor.rmv(model.factor.mv(v))
        return (model.factor.transpose(-1, -2) @ (model.factor @ v.unsqueeze(-1))).squeeze(-1)
    return (model.gram @ v.unsqueeze(-1)).squeeze(-1)


def masked(model: QuadraticModel, free: Tensor) -> QuadraticModel:
    """The model with the components where ``free == 0`` removed (their entries of g, rows and
    columns of G and columns of the factor zeroed)."""
    gram = None if model._gram is None else model._gram * free[:, :, None] * free[:, None, :]
    factor = None
    if isinstance(model.factor, JacobianOperator):
        factor = model.factor.masked(free)
    elif model.factor is not None:
        factor = model.factor * free[:, None, :]
    return QuadraticModel(model.loss, model.grad * free, gram, factor, model.qtr)
