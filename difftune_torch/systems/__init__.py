"""Plant models."""

from .base import IntegratedSystem, System
from .dubins import DubinsCar
from .quadrotor import Quadrotor

__all__ = ["System", "IntegratedSystem", "DubinsCar", "Quadrotor"]
