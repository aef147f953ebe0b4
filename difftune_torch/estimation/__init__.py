"""Noisy sensors, an extended Kalman filter, and the closed loop on estimates.

See ``docs/how-to/noise-and-estimation.md``.
"""

from .closed_loop import (
    EstimatedClosedLoop,
    TrueRMSERecorder,
    ekf_in_the_loop,
    estimation_rmse,
    true_rmse,
)
from .ekf import ExtendedKalmanFilter, Manifold, QuadrotorManifold, VectorSpace
from .sensors import DubinsSensor, NoiseStream, QuadrotorSensor, Sensor, StateSensor, wrap_angle

__all__ = [
    "EstimatedClosedLoop",
    "ekf_in_the_loop",
    "estimation_rmse",
    "TrueRMSERecorder",
    "true_rmse",
    "ExtendedKalmanFilter",
    "Manifold",
    "QuadrotorManifold",
    "VectorSpace",
    "DubinsSensor",
    "NoiseStream",
    "QuadrotorSensor",
    "Sensor",
    "StateSensor",
    "wrap_angle",
]
