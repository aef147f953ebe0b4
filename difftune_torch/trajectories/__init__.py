"""Reference trajectories."""

from .base import Reference, ReferenceSamples, sample_times, stack_references
from .circle import PlanarCircle
from .quadrotor import Circle3D, Figure8, FunctionReference, QuadrotorReference, SinusoidReference

__all__ = [
    "Reference",
    "ReferenceSamples",
    "sample_times",
    "stack_references",
    "PlanarCircle",
    "QuadrotorReference",
    "SinusoidReference",
    "Circle3D",
    "Figure8",
    "FunctionReference",
]
