"""A controller that acts on the leading entries of a longer state (its model's own, augmented one)."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from .base import Controller


class StateSliceController(Controller):
    """``controller`` applied to ``x[..., :state_dim]`` and the reference's ``state[..., :state_dim]``.

    For models whose state extends the plant's (the pending controls of a delay, a member's
    parameters): the feedback law sees the physical state only. The gains are ``controller``'s
    own parameters (the same tensors), so an optimizer built over either tunes both.
    """

    def __init__(self, controller: Controller, state_dim: int) -> None:
        super().__init__()
        if not isinstance(controller, Controller):
            raise TypeError(f"StateSliceController: controller must be a Controller, got {type(controller).__name__}")
        if isinstance(state_dim, bool) or not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"StateSliceController: state_dim must be an integer >= 1, got {state_dim!r}")
        self.controller = controller
        self.state_dim = state_dim
        self._gain_specs = controller._gain_specs  # the same gains, read through __getattr__
        self.num_trials = controller.num_trials

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            inner = self.__dict__.get("_modules", {}).get("controller")
            if inner is None or name.startswith("__"):
                raise
            return getattr(inner, name)

    def _sliced(self, x: Tensor, ref: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        n = self.state_dim
        return x[..., :n], {**ref, "state": ref["state"][..., :n]}

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        return self.controller(*self._sliced(x, ref))

    def control_with_gains(self, x: Tensor, ref: Mapping[str, Tensor], theta: Tensor) -> Tensor:
        return self.controller.control_with_gains(*self._sliced(x, ref), theta)

    def batch_gains(self, num_trials: int) -> Controller:
        self.controller.batch_gains(num_trials)
        self.num_trials = self.controller.num_trials
        return self
