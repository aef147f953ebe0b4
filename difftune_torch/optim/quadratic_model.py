"""The local quadratic model that a closure may hand to a DiffTune optimizer."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class QuadraticModel:
    """Local model of a least-squares loss ``L(θ) = ‖r(θ)‖²`` around the current θ.

    ``L̃(θ + ε) = loss + gradᵀ ε + εᵀ gram ε`` with ``grad = 2 Jᵀ r`` and
    ``gram = Jᵀ J``, where ``J = ∂r/∂θ``.

    Shapes: unbatched ``loss ()``, ``grad (p,)``, ``gram (p, p)``; batched over
    ``B`` independent problems ``loss (B,)``, ``grad (B, p)``, ``gram (B, p, p)``.
    In the batched case every parameter of the optimizer carries the same leading
    dimension ``B`` and problem ``b`` owns slice ``b`` of every parameter.

    Square-root form (optional): ``factor`` ``R`` of shape ``(..., k, p)`` with
    ``gram = Rᵀ R`` (the ``R`` of a QR of the stacked Jacobian, or ``J`` itself
    with ``k = M``), and ``qtr`` of shape ``(..., k)`` with ``grad = 2 Rᵀ qtr``
    (``Qᵀ r``, or ``r`` itself when ``factor = J``) when the model is an exact
    Gauss-Newton model.  The optimizers then solve on ``R`` (its singular
    values are those of ``J``) instead of on ``gram``, whose condition number is
    the square of ``J``'s.  When ``factor`` is given ``gram`` may be omitted
    (``None``): it is then formed as ``Rᵀ R`` on first access only, so a solver
    that works on the factor never builds the ``p × p`` matrix.

    θ is the concatenation, in ``param_groups`` order, of every parameter
    flattened (per problem, in the batched case).

    A loss of ``+inf`` marks a point where the model could not be evaluated (a
    diverged simulation, for instance); ``grad`` and ``gram`` are then ignored.

    ``untrusted`` (optional, a bool tensor of the shape of ``loss``) marks the problems
    whose model describes itself rather than the loss (e.g. sensitivities of a locally
    unstable model along states that stayed bounded,
    :attr:`~difftune_torch.sensitivity.Sensitivities.trust`): a convergence test that
    fires there is reported as the stall ``"model_untrusted"``.
    """

    loss: Tensor
    grad: Tensor
    gram: Tensor | None = None
    factor: Tensor | None = None
    qtr: Tensor | None = None
    untrusted: Tensor | None = None

    def __post_init__(self) -> None:
        loss, grad, gram, factor, qtr = self.loss, self.grad, self._gram, self.factor, self.qtr
        if loss.ndim not in (0, 1):
            raise ValueError(f"QuadraticModel.loss must be a scalar or (B,), got shape {tuple(loss.shape)}")
        batch = tuple(loss.shape)
        if grad.ndim != loss.ndim + 1 or tuple(grad.shape[:-1]) != batch:
            raise ValueError(f"QuadraticModel.grad must have shape {batch + ('p',)}, got {tuple(grad.shape)}")
        p = grad.shape[-1]
        if gram is None and factor is None:
            raise ValueError("QuadraticModel needs 'gram' (G = JᵀJ) or 'factor' (R with RᵀR = G)")
        if gram is not None and tuple(gram.shape) != batch + (p, p):
            raise ValueError(f"QuadraticModel.gram must have shape {batch + (p, p)}, got {tuple(gram.shape)}")
        if factor is not None:
            if not hasattr(factor, "shape") or not hasattr(factor, "ndim"):
                raise ValueError(f"QuadraticModel.factor must be a tensor, got {type(factor).__name__}")
            if factor.ndim != grad.ndim + 1 or tuple(factor.shape[:-2]) != batch or factor.shape[-1] != p:
                raise ValueError(f"QuadraticModel.factor must have shape {batch + ('k', p)}, got {tuple(factor.shape)}")
        if qtr is not None:
            if factor is None:
                raise ValueError("QuadraticModel.qtr (Qᵀr) needs 'factor' (the R it goes with)")
            k = factor.shape[-2]
            if tuple(qtr.shape) != batch + (k,):
                raise ValueError(f"QuadraticModel.qtr must have shape {batch + (k,)}, got {tuple(qtr.shape)}")
        if self.untrusted is not None:
            if not isinstance(self.untrusted, Tensor) or tuple(self.untrusted.shape) != batch:
                raise ValueError(f"QuadraticModel.untrusted must be a bool tensor of shape {batch}")
            self.untrusted = self.untrusted.to(torch.bool)

    @property
    def batched(self) -> bool:
        return self.loss.ndim == 1

    def curvature(self, step: Tensor) -> Tensor:
        """``stepᵀ gram step``, computed as ``‖R step‖²`` when the model carries a factor."""
        if self.factor is not None and self._gram is None:
            if isinstance(self.factor, Tensor):
                rs = (self.factor @ step.unsqueeze(-1)).squeeze(-1)
            else:  # a matrix-free operator
                rs = self.factor.mv(step)
            return (rs * rs).sum(-1)
        return (step * (self.gram @ step.unsqueeze(-1)).squeeze(-1)).sum(-1)

    def gram_diagonal(self) -> Tensor:
        """``diag(gram)`` ``(..., p)``: the squared column norms of the factor when it is given."""
        if self.factor is not None and self._gram is None:
            _dense(self, "diag(G)")
            return (self.factor * self.factor).sum(-2)
        return torch.diagonal(self.gram, dim1=-2, dim2=-1)

    def predicted_loss(self, step: Tensor) -> Tensor:
        """``L̃(θ + step)``; ``step`` has the shape of ``grad``."""
        linear = (self.grad * step).sum(-1)
        return self.loss + linear + self.curvature(step)

    @classmethod
    def from_residuals(cls, residuals: Tensor, jacobian: Tensor, square_root: bool = False) -> QuadraticModel:
        """Build the model from ``r (..., M)`` and ``J = ∂r/∂θ (..., M, p)``.

        With ``square_root=True`` the model also carries ``factor = R`` and
        ``qtr = Qᵀ r`` from a reduced QR ``J = Q R`` (``k = min(M, p)`` rows)."""
        loss = (residuals * residuals).sum(-1)
        grad = 2.0 * torch.einsum("...m,...mp->...p", residuals, jacobian)
        gram = torch.einsum("...mp,...mq->...pq", jacobian, jacobian)
        if not square_root:
            return cls(loss=loss, grad=grad, gram=gram)
        q, r = torch.linalg.qr(jacobian, mode="reduced")
        qtr = torch.einsum("...mk,...m->...k", q, residuals)
        return cls(loss=loss, grad=grad, gram=gram, factor=r, qtr=qtr)


def _dense(model: QuadraticModel, what: str) -> None:
    if not isinstance(model.factor, Tensor):
        raise ValueError(  # noqa: TRY004 - a matrix-free model, not a wrong argument type
            f"this model is matrix-free (the residual closure's Jacobian has more entries than the optimizer's "
            f"jacobian_limit), so {what} is not formed; use model.curvature(v) and the solvers "
            "solve_least_squares / solve_damped, or raise jacobian_limit to work on a dense J"
        )


def _get_gram(self: QuadraticModel) -> Tensor:
    if self._gram is None:
        _dense(self, "G = JᵀJ")
        f = self.factor
        self._gram = f.transpose(-1, -2) @ f
    return self._gram


def _set_gram(self: QuadraticModel, value: Tensor | None) -> None:
    self._gram = value


# ``gram`` stays a dataclass field (positional, in repr and eq) but is formed lazily from ``factor``
QuadraticModel.gram = property(_get_gram, _set_gram)  # type: ignore[assignment]
