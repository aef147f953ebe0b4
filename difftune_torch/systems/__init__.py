"""Plant models."""

from .base import System
from .dubins import DubinsCar

__all__ = ["System", "DubinsCar"]
