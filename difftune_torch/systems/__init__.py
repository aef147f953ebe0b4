"""Plant models."""

from .base import System
from .dubins import DubinsCar

__all__ = ["System", "DubinsCar"]
from .quadrotor import Quadrotor; __all__ += ["Quadrotor"]  # noqa: E402,E702
