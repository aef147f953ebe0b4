"""The quadratic tracking loss that DiffTune minimises."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor
from torch.func import jacfwd, vmap

from .optim.robust import RobustLoss, irls_weights, robust_loss

if TYPE_CHECKING:  # rollout imports the controllers and systems; the loss needs none of them at run time
    from .rollout import ClosedLoopTrajectory


@dataclass
class TrackingLoss:
    """``L = Σ_k Σ_i w_i (x_k,i − x_d,k,i)² + λ Σ_k ‖u_k‖²`` over the samples of one trial.

    ``state_weights`` has one non-negative entry per state (zero drops a state
    from the loss); ``control_weight`` is λ. The RMSE reported beside the loss is
    ``sqrt(weighted state error / N)``, without the control penalty: with unit
    weights on the position it is the position RMSE.

    ``gram_state_weights`` (one entry per state) and ``gram_control_weight``
    choose the metric of the curvature matrix the sensitivities report,
    ``G = Σ_k S_kᵀ W_G S_k + λ_G Σ_k D_kᵀ D_k`` (``S_k = ∂x_k/∂θ``,
    ``D_k = ∂u_k/∂θ``), apart from the loss: ``None`` (the default) takes the
    loss's own weights, which makes ``G = JᵀJ`` the exact Gauss-Newton matrix of
    the loss. The loss ``L`` and its gradient ``g`` always use the loss weights;
    a different metric changes only the curvature a second-order step uses
    (weighting the velocities too, say, to regularise an ill-conditioned ``G``).

    ``robust`` (a :class:`~difftune_torch.optim.robust.RobustLoss` or its name:
    ``"huber"``, ``"soft_l1"``, ``"cauchy"``, ``"linear"``; scale
    ``robust_scale`` for a name) makes the state part robust to outlying
    samples, per sample ``k`` on the norm of its weighted error ``e_k``:
    ``Σ_k s² ρ(‖e_k‖²/s²)`` instead of ``Σ_k ‖e_k‖²``. The sensitivities then
    give the iteratively reweighted model: the rows of sample ``k`` in ``r`` and
    ``J`` are scaled by ``√ρ'(‖e_k‖²/s²)``, so ``g = 2 J̃ᵀ r̃`` is the exact
    gradient and ``G = J̃ᵀ J̃`` the IRLS Gram matrix. The RMSE stays the plain
    one. ``None`` (the default) is the quadratic loss.

    ``difference`` replaces ``x − x_d`` for states that do not live in a vector space (a
    quaternion): ``difference(x, x_d)`` maps states ``(..., n)`` and desired states to
    errors ``(..., n)``, elementwise over the leading dimensions, differentiable by
    ``torch.func``; the weights apply to its entries, and the sensitivities carry its
    Jacobian in ``x`` (:meth:`difference_jacobian`). ``None`` (the default) is ``x − x_d``.
    :meth:`weights_by_name` builds ``state_weights`` from state or joint names.
    """

    state_weights: Sequence[float] | Tensor
    control_weight: float = 0.0
    gram_state_weights: Sequence[float] | Tensor | None = None
    gram_control_weight: float | None = None
    robust: str | RobustLoss | None = None
    robust_scale: float = 1.0
    difference: Callable[[Tensor, Tensor], Tensor] | None = None
    _weights: Tensor = field(init=False, repr=False)
    _robust: RobustLoss | None = field(init=False, repr=False)
    _gram_weights: Tensor | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        weights = torch.as_tensor(self.state_weights, dtype=torch.float64).flatten()
        if not torch.isfinite(weights).all() or (weights < 0).any():
            raise ValueError(f"TrackingLoss.state_weights must be finite and >= 0, got {weights.tolist()}")
        if not (weights > 0).any():
            raise ValueError("TrackingLoss.state_weights must weight at least one state")
        if not (self.control_weight >= 0 and self.control_weight < float("inf")):
            raise ValueError(f"TrackingLoss.control_weight must be finite and >= 0, got {self.control_weight}")
        self._weights = weights
        try:
            self._robust = None if self.robust is None else robust_loss(self.robust, scale=self.robust_scale)
        except ValueError as error:
            raise ValueError(f"TrackingLoss.robust: {error}") from None
        self._gram_weights = None
        if self.gram_state_weights is not None:
            gram = torch.as_tensor(self.gram_state_weights, dtype=torch.float64).flatten()
            if not torch.isfinite(gram).all() or (gram < 0).any():
                raise ValueError(f"TrackingLoss.gram_state_weights must be finite and >= 0, got {gram.tolist()}")
            if gram.numel() != weights.numel():
                raise ValueError(
                    f"TrackingLoss.gram_state_weights has {gram.numel()} entries, state_weights {weights.numel()}"
                )
            self._gram_weights = gram
        if self.gram_control_weight is not None and not (
            self.gram_control_weight >= 0 and self.gram_control_weight < float("inf")
        ):
            raise ValueError(
                f"TrackingLoss.gram_control_weight must be None or finite and >= 0, got {self.gram_control_weight}"
            )
        if (
            self._gram_weights is not None
            and not (self._gram_weights > 0).any()
            and not (self.gram_metric_control_weight > 0)
        ):
            raise ValueError("TrackingLoss: the Gram metric weights nothing (all gram weights are zero)")

    @property
    def separate_gram(self) -> bool:
        """Whether the Gram metric differs from the loss's weights (either gram weight given)."""
        return self.gram_state_weights is not None or self.gram_control_weight is not None

    @property
    def gram_metric_control_weight(self) -> float:
        """λ_G: ``gram_control_weight``, or the loss's ``control_weight`` when that is ``None``."""
        return float(self.control_weight if self.gram_control_weight is None else self.gram_control_weight)

    def weighted_indices(self, state_dim: int) -> tuple[Tensor, Tensor]:
        """Indices of the weighted states and the square roots of their weights."""
        return self._indices(self._weights, state_dim, "state weights")

    def gram_indices(self, state_dim: int) -> tuple[Tensor, Tensor]:
        """:meth:`weighted_indices` for the Gram metric (the loss's own when ``gram_state_weights`` is None)."""
        if self._gram_weights is None:
            return self.weighted_indices(state_dim)
        return self._indices(self._gram_weights, state_dim, "gram state weights")

    @staticmethod
    def _indices(weights: Tensor, state_dim: int, what: str) -> tuple[Tensor, Tensor]:
        if weights.numel() != state_dim:
            raise ValueError(f"TrackingLoss has {weights.numel()} {what}, the system has {state_dim} states")
        index = torch.nonzero(weights > 0).flatten()
        return index, weights[index].sqrt()

    def state_errors(self, states: Tensor, desired: Tensor) -> Tensor:
        """Weighted errors ``√w_i (x_i − x_d,i)`` on the weighted states, ``(..., q)``."""
        index, root = self.weighted_indices(states.shape[-1])
        root = root.to(states)
        index = index.to(states.device)
        if self.difference is None:
            return root * (states[..., index] - desired[..., index])
        return root * self.difference(states, desired)[..., index]

    def difference_jacobian(self, states: Tensor, desired: Tensor) -> Tensor | None:
        """``∂ difference(x, x_d)/∂x`` ``(..., n, n)`` at every state, ``None`` for the plain ``x − x_d``."""
        if self.difference is None:
            return None
        n = states.shape[-1]
        desired = desired.expand_as(states)
        jac = vmap(jacfwd(self.difference, argnums=0))(states.reshape(-1, n), desired.reshape(-1, n))
        return jac.reshape(*states.shape, n)

    @staticmethod
    def weights_by_name(names: Sequence[str], weights: Mapping[str, float]) -> list[float]:
        """One weight per state from ``weights`` by name: a key names a state (``"elbow"``,
        ``"base.x"``) or every state whose name starts with the key and a dot (``"base"`` for
        ``"base.x"``, ``"base.qw"``, ...); a state that no key names gets 0. A key that names
        no state is a ``ValueError`` listing the names."""
        out = [0.0] * len(names)
        for key, value in weights.items():
            hits = [i for i, name in enumerate(names) if name == key or name.startswith(f"{key}.")]
            if not hits:
                raise ValueError(f"TrackingLoss: no state is named {key!r} (the states: {', '.join(names)})")
            for i in hits:
                out[i] = float(value)
        return out

    def sample_weights(self, errors: Tensor) -> Tensor | None:
        """IRLS weights ``ρ'(‖e_k‖²/s²)`` of the samples, ``(..., N)`` for errors ``(..., N, q)``;
        ``None`` without a robust loss (every weight 1)."""
        if self._robust is None:
            return None
        return irls_weights(errors.detach().norm(dim=-1), self._robust)

    def error_loss(self, errors: Tensor) -> Tensor:
        """The state part of the loss, ``(B,)`` for errors ``(B, N, q)``: ``Σ_k ‖e_k‖²``, or
        ``Σ_k s² ρ(‖e_k‖²/s²)`` with a robust loss."""
        if self._robust is None:
            return (errors * errors).sum(dim=(-2, -1))
        scale = self._robust.scale
        return scale**2 * self._robust.rho((errors * errors).sum(dim=-1) / scale**2).sum(dim=-1)

    def __call__(self, trajectory: ClosedLoopTrajectory) -> Tensor:
        """``(B,)``: the loss of every trial of a closed-loop run (its seen states and controls).

        ``inf`` for a trial that blew up (see :attr:`ClosedLoopTrajectory.diverged`),
        as in the :class:`~difftune_torch.sensitivity.Sensitivities`; no
        sensitivities are computed (what a line search needs at a trial point).
        """
        states = trajectory.states
        errors = self.state_errors(states, trajectory.reference["state"].to(states))
        total = self.error_loss(errors)
        if self.control_weight > 0:
            total = total + self.control_weight * (trajectory.controls * trajectory.controls).sum(dim=(1, 2))
        unusable = trajectory.diverged | ~torch.isfinite(total)
        return torch.where(unusable, torch.full_like(total, float("inf")), total)
