"""The quadratic tracking loss that DiffTune minimises."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:  # rollout imports the controllers and systems; the loss needs none of them at run time
    from .rollout import ClosedLoopTrajectory


@dataclass
class TrackingLoss:
    """``L = Σ_k Σ_i w_i (x_k,i − x_d,k,i)² + λ Σ_k ‖u_k‖²`` over the samples of one trial.

    ``state_weights`` has one non-negative entry per state (zero drops a state
    from the loss); ``control_weight`` is λ. The RMSE reported beside the loss is
    ``sqrt(weighted state error / N)``, without the control penalty: with unit
    weights on the position it is the position RMSE.
    """

    state_weights: Sequence[float] | Tensor
    control_weight: float = 0.0
    _weights: Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        weights = torch.as_tensor(self.state_weights, dtype=torch.float64).flatten()
        if not torch.isfinite(weights).all() or (weights < 0).any():
            raise ValueError(f"TrackingLoss.state_weights must be finite and >= 0, got {weights.tolist()}")
        if not (weights > 0).any():
            raise ValueError("TrackingLoss.state_weights must weight at least one state")
        if not (self.control_weight >= 0 and self.control_weight < float("inf")):
            raise ValueError(f"TrackingLoss.control_weight must be finite and >= 0, got {self.control_weight}")
        self._weights = weights

    def weighted_indices(self, state_dim: int) -> tuple[Tensor, Tensor]:
        """Indices of the weighted states and the square roots of their weights."""
        if self._weights.numel() != state_dim:
            raise ValueError(
                f"TrackingLoss has {self._weights.numel()} state weights, the system has {state_dim} states"
            )
        index = torch.nonzero(self._weights > 0).flatten()
        return index, self._weights[index].sqrt()

    def state_errors(self, states: Tensor, desired: Tensor) -> Tensor:
        """Weighted errors ``√w_i (x_i − x_d,i)`` on the weighted states, ``(..., q)``."""
        index, root = self.weighted_indices(states.shape[-1])
        root = root.to(states)
        return root * (states[..., index.to(states.device)] - desired[..., index.to(states.device)])

    def __call__(self, trajectory: "ClosedLoopTrajectory") -> Tensor:
        """``(B,)``: the loss of every trial of a closed-loop run (its seen states and controls).

        ``inf`` for a trial that blew up (see :attr:`ClosedLoopTrajectory.diverged`),
        as in the :class:`~difftune_torch.sensitivity.Sensitivities`; no
        sensitivities are computed (what a line search needs at a trial point).
        """
        states = trajectory.states
        errors = self.state_errors(states, trajectory.reference["state"].to(states))
        total = (errors * errors).sum(dim=(1, 2))
        if self.control_weight > 0:
            total = total + self.control_weight * (trajectory.controls * trajectory.controls).sum(dim=(1, 2))
        unusable = trajectory.diverged | ~torch.isfinite(total)
        return torch.where(unusable, torch.full_like(total, float("inf")), total)
