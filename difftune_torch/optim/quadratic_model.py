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

    θ is the concatenation, in ``param_groups`` order, of every parameter
    flattened (per problem, in the batched case).

    A loss of ``+inf`` marks a point where the model could not be evaluated (a
    diverged simulation, for instance); ``grad`` and ``gram`` are then ignored.
    """

    loss: Tensor
    grad: Tensor
    gram: Tensor

    def __post_init__(self) -> None:
        loss, grad, gram = self.loss, self.grad, self.gram
        if loss.ndim not in (0, 1):
            raise ValueError(f"QuadraticModel.loss must be a scalar or (B,), got shape {tuple(loss.shape)}")
        batch = tuple(loss.shape)
        if grad.ndim != loss.ndim + 1 or tuple(grad.shape[:-1]) != batch:
            raise ValueError(
                f"QuadraticModel.grad must have shape {batch + ('p',)}, got {tuple(grad.shape)}"
            )
        p = grad.shape[-1]
        if tuple(gram.shape) != batch + (p, p):
            raise ValueError(
                f"QuadraticModel.gram must have shape {batch + (p, p)}, got {tuple(gram.shape)}"
            )

    @property
    def batched(self) -> bool:
        return self.loss.ndim == 1

    def predicted_loss(self, step: Tensor) -> Tensor:
        """``L̃(θ + step)``; ``step`` has the shape of ``grad``."""
        linear = (self.grad * step).sum(-1)
        quadratic = (step * (self.gram @ step.unsqueeze(-1)).squeeze(-1)).sum(-1)
        return self.loss + linear + quadratic

    @classmethod
    def from_residuals(cls, residuals: Tensor, jacobian: Tensor) -> "QuadraticModel":
        """Build the model from ``r (..., M)`` and ``J = ∂r/∂θ (..., M, p)``."""
        loss = (residuals * residuals).sum(-1)
        grad = 2.0 * torch.einsum("...m,...mp->...p", residuals, jacobian)
        gram = torch.einsum("...mp,...mq->...pq", jacobian, jacobian)
        return cls(loss=loss, grad=grad, gram=gram)
