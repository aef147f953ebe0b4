"""Reference trajectories: desired values, and the derivatives a controller needs, at sample times."""

from __future__ import annotations

import abc

import torch
from torch import Tensor

ReferenceSamples = dict[str, Tensor]


class Reference(abc.ABC):
    """A reference trajectory sampled at given times.

    :meth:`sample` maps times ``t (N,)`` to a dict of tensors with leading dim
    ``N``. The key ``"state"`` holds the desired state ``(N, n)`` that the
    tracking loss compares the state with; other keys hold whatever the
    controller reads (feed-forward terms, derivatives).
    """

    @abc.abstractmethod
    def sample(self, t: Tensor) -> ReferenceSamples:
        """Desired values at times ``t``."""

    def __call__(self, t: Tensor) -> ReferenceSamples:
        samples = self.sample(t)
        if "state" not in samples:
            raise ValueError(f"{type(self).__name__}.sample() must return a 'state' entry")
        for key, value in samples.items():
            if value.shape[:1] != t.shape[:1]:
                raise ValueError(
                    f"{type(self).__name__}.sample(): entry {key!r} has shape {tuple(value.shape)}, "
                    f"expected a leading dimension of {t.shape[0]} samples"
                )
        return samples


def stack_references(samples: list[ReferenceSamples]) -> ReferenceSamples:
    """Stack per-trial samples ``(N, ...)`` into one batch ``(B, N, ...)``."""
    keys = samples[0].keys()
    if any(s.keys() != keys for s in samples):
        raise ValueError("every reference in a batch must provide the same entries")
    return {key: torch.stack([s[key] for s in samples]) for key in keys}


def sample_times(duration: float, dt: float, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """Times ``0, dt, ..., duration`` (inclusive, to within dt/2)."""
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    steps = int(round(duration / dt))
    return torch.arange(steps + 1, dtype=dtype or torch.get_default_dtype(), device=device) * dt
