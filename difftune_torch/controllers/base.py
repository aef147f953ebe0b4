"""The controller interface: an ``nn.Module`` whose gains are named, bounded parameters."""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.func import functional_call, jacrev

from ..optim import flatten_parameters, unflatten_parameters


@dataclass(frozen=True)
class GainSpec:
    """A tunable gain: its name, its shape (per trial) and its feasible box."""

    name: str
    shape: tuple[int, ...]
    lower: float
    upper: float

    @property
    def numel(self) -> int:
        return math.prod(self.shape)

    def element_names(self) -> list[str]:
        if not self.shape:
            return [self.name]
        return [f"{self.name}[{i}]" for i in range(self.numel)]


class Controller(nn.Module, abc.ABC):
    """A feedback law ``u = h(x, xref, θ)`` whose gains θ are ``nn.Parameter``\\ s.

    Declare gains in ``__init__`` with :meth:`add_gain`; read them in
    :meth:`forward` as attributes (``self.k_p``). ``forward(x, ref)`` receives a
    state ``(..., n)`` and a mapping of reference tensors ``(..., ·)`` for the same
    sample times, and returns the control ``(..., m)``. Write it elementwise over
    the leading dimensions (``x[..., i]``): the gains carry the same leading
    dimensions as ``x`` when every trial has gains of its own (see
    :meth:`batch_gains`), and none otherwise.

    The flat gain vector θ concatenates the gains in declaration order
    (:func:`~difftune_torch.optim.flatten_parameters`, the layout the optimizers
    use); its entries are named by :meth:`gain_names` (``k_p``, ``k_x[0]``, ...).
    """

    def __init__(self) -> None:
        super().__init__()
        self._gain_specs: dict[str, GainSpec] = {}
        self.num_trials: int | None = None

    def add_gain(
        self,
        name: str,
        value: float | Sequence[float] | Tensor,
        lower: float = -math.inf,
        upper: float = math.inf,
        shape: Sequence[int] | None = None,
    ) -> None:
        """Register a gain as a parameter named ``name`` with bounds ``[lower, upper]``."""
        if name in self._gain_specs:
            raise ValueError(f"gain {name!r} is declared twice")
        if not lower <= upper:
            raise ValueError(f"gain {name!r}: lower bound {lower} exceeds upper bound {upper}")
        tensor = torch.as_tensor(value, dtype=torch.get_default_dtype())
        if shape is not None:
            tensor = tensor.expand(tuple(shape)).clone()
        if not torch.isfinite(tensor).all():
            raise ValueError(f"gain {name!r}: initial value {tensor.tolist()} is not finite")
        if (tensor < lower).any() or (tensor > upper).any():
            raise ValueError(f"gain {name!r}: initial value {tensor.tolist()} lies outside [{lower}, {upper}]")
        self._gain_specs[name] = GainSpec(name, tuple(tensor.shape), float(lower), float(upper))
        self.register_parameter(name, nn.Parameter(tensor))

    @abc.abstractmethod
    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        """The control for state ``x`` and reference sample ``ref``."""

    # -- the gain vector -------------------------------------------------------------

    @property
    def gain_specs(self) -> list[GainSpec]:
        return list(self._gain_specs.values())

    @property
    def num_gains(self) -> int:
        return sum(spec.numel for spec in self._gain_specs.values())

    def gain_names(self) -> list[str]:
        return [name for spec in self._gain_specs.values() for name in spec.element_names()]

    def gain_parameters(self) -> list[nn.Parameter]:
        return [getattr(self, name) for name in self._gain_specs]

    def gain_param_groups(self) -> list[dict]:
        """One optimizer parameter group per gain, in declaration order, carrying its ``lower``/``upper``
        bounds (an optimizer built over them flattens θ as :meth:`gains_vector` does)."""
        return [
            {"params": [getattr(self, spec.name)], "lower": spec.lower, "upper": spec.upper, "name": spec.name}
            for spec in self._gain_specs.values()
        ]

    def _batch_shape(self) -> tuple[int, ...]:
        return () if self.num_trials is None else (self.num_trials,)

    def gains_vector(self) -> Tensor:
        """θ as ``(p,)``, or ``(B, p)`` when every trial has its own gains (a detached copy)."""
        return flatten_parameters([p.detach() for p in self.gain_parameters()], self._batch_shape())

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Lower and upper bounds of θ as ``(p,)`` tensors."""
        ref = next(iter(self.gain_parameters()))
        lower = flatten_parameters([torch.full(s.shape, s.lower) for s in self.gain_specs])
        upper = flatten_parameters([torch.full(s.shape, s.upper) for s in self.gain_specs])
        return lower.to(ref), upper.to(ref)

    def unflatten_gains(self, theta: Tensor) -> dict[str, Tensor]:
        """Split a θ of shape ``(..., p)`` into the named gains, each ``(..., *shape)``."""
        if theta.shape[-1] != self.num_gains:
            raise ValueError(f"θ has {theta.shape[-1]} entries, the controller has {self.num_gains} gains")
        specs = self.gain_specs
        return dict(zip(self._gain_specs, unflatten_parameters(theta, [s.shape for s in specs])))

    @torch.no_grad()
    def set_gains_vector(self, theta: Tensor) -> None:
        """Copy θ (``(p,)`` or ``(B, p)``, matching :attr:`num_trials`) into the parameters."""
        expected = (*self._batch_shape(), self.num_gains)
        if tuple(theta.shape) != expected:
            raise ValueError(f"θ has shape {tuple(theta.shape)}, expected {expected}")
        for name, value in self.unflatten_gains(theta).items():
            getattr(self, name).copy_(value)

    @torch.no_grad()
    def project_(self) -> None:
        """Clamp every gain onto its feasible box, in place."""
        for spec in self._gain_specs.values():
            getattr(self, spec.name).clamp_(spec.lower, spec.upper)

    def gains_dict(self) -> dict[str, float | list]:
        """Gains by name: a float (scalar gain) or a nested list (vector gain and/or trials)."""
        out: dict[str, float | list] = {}
        for name in self._gain_specs:
            value = getattr(self, name).detach().cpu()
            out[name] = value.item() if value.ndim == 0 else value.tolist()
        return out

    @torch.no_grad()
    def batch_gains(self, num_trials: int) -> Controller:
        """Give every one of ``num_trials`` trials gains of its own (leading dimension ``B``).

        Replaces the parameters, so build optimizers after calling this.
        """
        if self.num_trials is not None:
            raise ValueError("the gains are already batched")
        if num_trials < 1:
            raise ValueError(f"num_trials must be >= 1, got {num_trials}")
        for name in self._gain_specs:
            value = getattr(self, name).detach()
            setattr(self, name, nn.Parameter(value.expand(num_trials, *value.shape).clone()))
        self.num_trials = num_trials
        return self

    def control_with_gains(self, x: Tensor, ref: Mapping[str, Tensor], theta: Tensor) -> Tensor:
        """``h(x, ref, θ)`` with θ given as a flat vector: the form ``torch.func`` differentiates."""
        return functional_call(self, self.unflatten_gains(theta), (x, ref))

    def control_jacobians(self, x: Tensor, ref: Mapping[str, Tensor], theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(u (m,), ∂u/∂x (m, n), ∂u/∂θ (m, p))`` of :meth:`control_with_gains` at one sample.

        ``x (n,)``, ``ref`` entries for that sample, ``θ (p,)`` flat (the sensitivities
        call it under ``vmap``). The default differentiates :meth:`forward` with
        ``torch.func.jacrev`` (``h`` has few outputs, ``m``, and many inputs, ``n + p``);
        a controller with hand-derived Jacobians may override it to go faster, and
        :func:`~difftune_torch.checks.check_model` compares an override with ``jacrev``
        before the first rollout.
        """

        def control(x: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
            u = self.control_with_gains(x, ref, theta)
            return u, u

        (du_dx, du_dtheta), u = jacrev(control, argnums=(0, 1), has_aux=True)(x, theta)
        return u, du_dx, du_dtheta
