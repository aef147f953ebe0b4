"""Feedback controllers with named, bounded gains."""

from .base import Controller, GainSpec
from .dubins import DubinsTrackingController
from .geometric import GeometricController

__all__ = ["Controller", "GainSpec", "DubinsTrackingController", "GeometricController"]
