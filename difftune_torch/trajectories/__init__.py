"""Reference trajectories."""

from .base import Reference, ReferenceSamples, sample_times, stack_references
from .circle import PlanarCircle

__all__ = ["Reference", "ReferenceSamples", "sample_times", "stack_references", "PlanarCircle"]
