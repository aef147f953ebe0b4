"""Hyperparameter-free least-squares optimizers of DiffTune+ as ``torch.optim.Optimizer`` subclasses.

Every optimizer minimises ``L(θ) = ‖r(θ)‖²`` through the local model
``L̃(θ+ε) = L + gᵀε + εᵀGε`` (:class:`QuadraticModel`).  ``step(closure)``
accepts a closure returning either a 1-D residual tensor or a
:class:`QuadraticModel`.  See ``docs/optimizers.md``.
"""

from ._base import ACCEPTED, CONVERGED, DECISIONS, REJECTED, STOP_TESTS, LeastSquaresOptimizer, NonFiniteLossError, StepInfo
from ._linalg import cgls, solve_damped, solve_least_squares
from ._methods import (
    BFGS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    GaussNewton,
    LevenbergMarquardt,
    LineSearch,
)
from .quadratic_model import QuadraticModel
from .robust import (
    CauchyLoss,
    HuberLoss,
    RobustLoss,
    SoftL1Loss,
    TrivialLoss,
    irls_weights,
    robust_loss,
)

LS = LineSearch
GN = GaussNewton
LM = LevenbergMarquardt
ALM = AdaptiveLevenbergMarquardt

__all__ = [
    "ACCEPTED",
    "REJECTED",
    "CONVERGED",
    "DECISIONS",
    "STOP_TESTS",
    "solve_least_squares",
    "solve_damped",
    "cgls",
    "QuadraticModel",
    "LeastSquaresOptimizer",
    "StepInfo",
    "NonFiniteLossError",
    "LineSearch",
    "GaussNewton",
    "LevenbergMarquardt",
    "AdaptiveLevenbergMarquardt",
    "BFGS",
    "DampedBFGS",
    "LS",
    "GN",
    "LM",
    "ALM",
    "RobustLoss",
    "TrivialLoss",
    "HuberLoss",
    "SoftL1Loss",
    "CauchyLoss",
    "robust_loss",
    "irls_weights",
]
