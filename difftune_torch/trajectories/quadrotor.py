"""Position references for the quadrotor, with the derivatives the geometric controller needs.

Every reference here samples, at times ``t (N,)``:

- ``"p_d"``, ``"v_d"``, ``"a_d"``, ``"j_d"``, ``"s_d"``: the desired position and its
  first four derivatives, each ``(N, 3)``;
- ``"b1d"``, ``"b1d_dot"``, ``"b1d_ddot"``: the desired heading direction and its first
  two derivatives, each ``(N, 3)``;
- ``"state"``: the desired 18-number quadrotor state ``(p_d, v_d, 0, I)`` ``(N, 18)``,
  which the tracking loss compares with (weight the position only).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.func import jacfwd, vmap

from .base import Reference, ReferenceSamples

#: The keys of the position derivatives, lowest order first.
POSITION_KEYS = ("p_d", "v_d", "a_d", "j_d", "s_d")
#: The keys of the heading and its derivatives.
HEADING_KEYS = ("b1d", "b1d_dot", "b1d_ddot")


class QuadrotorReference(Reference):
    """A desired position ``p_d(t)`` with four derivatives, and a desired heading ``b1d(t)`` with two.

    Subclasses implement :meth:`position_derivatives`; the heading is the
    constant ``heading`` (default ``(1, 0, 0)``) unless :meth:`heading_derivatives`
    is overridden.
    """

    def __init__(self, heading: Sequence[float] = (1.0, 0.0, 0.0)) -> None:
        self.heading = tuple(float(h) for h in heading)
        if len(self.heading) != 3:
            raise ValueError(f"heading must have 3 entries, got {heading}")

    @abc.abstractmethod
    def position_derivatives(self, t: Tensor) -> Tensor:
        """``(N, 5, 3)``: ``p_d`` and its derivatives of order 1 to 4 at times ``t (N,)``."""

    def heading_derivatives(self, t: Tensor) -> Tensor:
        """``(N, 3, 3)``: ``b1d`` and its first two derivatives (constant heading by default)."""
        out = torch.zeros(t.shape[0], 3, 3, dtype=t.dtype, device=t.device)
        out[:, 0] = torch.tensor(self.heading, dtype=t.dtype, device=t.device)
        return out

    def sample(self, t: Tensor) -> ReferenceSamples:
        pos = self.position_derivatives(t)
        head = self.heading_derivatives(t)
        samples = {key: pos[:, i] for i, key in enumerate(POSITION_KEYS)}
        samples.update({key: head[:, i] for i, key in enumerate(HEADING_KEYS)})
        n = t.shape[0]
        eye = torch.eye(3, dtype=t.dtype, device=t.device).flatten().expand(n, 9)
        samples["state"] = torch.cat([pos[:, 0], pos[:, 1], torch.zeros_like(pos[:, 0]), eye], dim=-1)
        return samples


class SinusoidReference(QuadrotorReference):
    """``p_d,i(t) = c_i + a_i sin(ω_i t) + b_i cos(ω_i t)`` per axis, with exact derivatives."""

    def __init__(
        self,
        sin_amplitude: Sequence[float],
        cos_amplitude: Sequence[float] = (0.0, 0.0, 0.0),
        frequency: Sequence[float] = (1.0, 1.0, 1.0),
        offset: Sequence[float] = (0.0, 0.0, 0.0),
        heading: Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        super().__init__(heading)
        self.sin_amplitude = _three("sin_amplitude", sin_amplitude)
        self.cos_amplitude = _three("cos_amplitude", cos_amplitude)
        self.frequency = _three("frequency", frequency)
        self.offset = _three("offset", offset)

    def position_derivatives(self, t: Tensor) -> Tensor:
        like = dict(dtype=t.dtype, device=t.device)
        a = torch.tensor(self.sin_amplitude, **like)
        b = torch.tensor(self.cos_amplitude, **like)
        w = torch.tensor(self.frequency, **like)
        c = torch.tensor(self.offset, **like)
        phase = t[:, None] * w
        s, co = torch.sin(phase), torch.cos(phase)
        # d^n/dθ^n sin = sin, cos, −sin, −cos, ...; cos = cos, −sin, −cos, sin, ...
        sin_cycle = (s, co, -s, -co)
        cos_cycle = (co, -s, -co, s)
        out = [c + a * s + b * co]
        for n in range(1, 5):
            out.append(w**n * (a * sin_cycle[n % 4] + b * cos_cycle[n % 4]))
        return torch.stack(out, dim=1)


class Circle3D(SinusoidReference):
    """The paper's 3D circle ``p_d = (r(1 − cos ωt), r sin ωt, h sin ωt)``, default ``r = 2, ω = 1, h = 0.1``."""

    def __init__(
        self,
        radius: float = 2.0,
        rate: float = 1.0,
        height: float = 0.1,
        heading: Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        if radius <= 0:
            raise ValueError(f"radius must be positive, got {radius}")
        super().__init__(
            sin_amplitude=(0.0, radius, height),
            cos_amplitude=(-radius, 0.0, 0.0),
            frequency=(rate, rate, rate),
            offset=(radius, 0.0, 0.0),
            heading=heading,
        )
        self.radius, self.rate, self.height = float(radius), float(rate), float(height)


class Figure8(SinusoidReference):
    """The paper's 3D figure 8 ``p_d = (a_x sin ω_x t, a_y sin ω_y t, a_z sin ω_z t)``, default
    ``a = (1, 1, 1)``, ``ω = (2, 4, 1)``: ``(sin 2t, sin 4t, sin t)``."""

    def __init__(
        self,
        amplitude: Sequence[float] = (1.0, 1.0, 1.0),
        frequency: Sequence[float] = (2.0, 4.0, 1.0),
        heading: Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        super().__init__(sin_amplitude=amplitude, frequency=frequency, heading=heading)


class FunctionReference(QuadrotorReference):
    """A reference from a user function ``position(t) -> (3,)`` of a scalar time tensor.

    The derivatives come from automatic differentiation (nested
    :func:`torch.func.jacfwd`, vectorised over the times with ``vmap``), so the
    function must be written in differentiable torch operations on a 0-d ``t``.
    ``heading(t) -> (3,)`` optionally gives a time-varying ``b1d`` (derivatives
    likewise); by default the heading is the constant ``(1, 0, 0)``.
    """

    def __init__(
        self,
        position: Callable[[Tensor], Tensor],
        heading: Callable[[Tensor], Tensor] | Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        if callable(heading):
            super().__init__()
            self._heading_fn = heading
        else:
            super().__init__(heading)
            self._heading_fn = None
        self._position_fn = position

    @staticmethod
    def _derivatives(fn: Callable[[Tensor], Tensor], t: Tensor, order: int) -> Tensor:
        fns = [fn]
        for _ in range(order):
            fns.append(jacfwd(fns[-1]))
        values = [vmap(f)(t) for f in fns]
        return torch.stack([v.reshape(t.shape[0], 3) for v in values], dim=1)

    def position_derivatives(self, t: Tensor) -> Tensor:
        return self._derivatives(self._position_fn, t, 4)

    def heading_derivatives(self, t: Tensor) -> Tensor:
        if self._heading_fn is None:
            return super().heading_derivatives(t)
        return self._derivatives(self._heading_fn, t, 2)


def _three(name: str, values: Sequence[float]) -> tuple[float, float, float]:
    out = tuple(float(v) for v in values)
    if len(out) != 3:
        raise ValueError(f"{name} must have 3 entries, got {values}")
    return out  # type: ignore[return-value]
