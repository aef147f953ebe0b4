"""Feedback controllers with named, bounded gains."""

from .base import Controller, GainSpec
from .dubins import DubinsTrackingController

__all__ = ["Controller", "GainSpec", "DubinsTrackingController"]
from .geometric import GeometricController; __all__ += ["GeometricController"]  # noqa: E402,E702
