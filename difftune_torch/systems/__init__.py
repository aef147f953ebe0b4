"""Plant models."""

from .base import System
from .dubins import DubinsCar
from .quadrotor import Quadrotor

__all__ = ["System", "DubinsCar", "Quadrotor"]
