"""Hyperparameter-free least-squares optimizers of DiffTune+ as ``torch.optim.Optimizer`` subclasses.

Every optimizer minimises ``L(θ) = ‖r(θ)‖²`` through the local model
``L̃(θ+ε) = L + gᵀε + εᵀGε`` (:class:`QuadraticModel`), solved on the square-root
factor (``J`` or ``R``) where there is one.  ``step(closure)`` accepts a closure returning a
1-D residual tensor, a tuple of residual blocks or a :class:`QuadraticModel`, or a
:class:`ModelClosure` (the full evaluation and the loss alone as two methods).  θ is laid out
by :func:`flatten_parameters`.  See ``docs/reference/optimizers.md``.
"""

from ._base import LeastSquaresOptimizer, StepInfo
from ._closure import ModelClosure
from ._evaluation import NonFiniteLossError
from ._flat import flatten_parameters, unflatten_parameters
from ._linalg import (
    cgls,
    gauss_newton_spectrum,
    solve_damped,
    solve_least_squares,
    trf_trust_region_step,
    trust_region_lm_step,
)
from ._methods import (
    BFGS,
    AdaptiveLevenbergMarquardt,
    DampedBFGS,
    GaussNewton,
    LevenbergMarquardt,
    LineSearch,
    dogleg_step,
)
from ._stopping import ACCEPTED, CONVERGED, DECISIONS, REJECTED, STOP_TESTS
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
    "ALM",
    "BFGS",
    "CONVERGED",
    "DECISIONS",
    "GN",
    "LM",
    "LS",
    "REJECTED",
    "STOP_TESTS",
    "AdaptiveLevenbergMarquardt",
    "CauchyLoss",
    "DampedBFGS",
    "GaussNewton",
    "HuberLoss",
    "LeastSquaresOptimizer",
    "LevenbergMarquardt",
    "LineSearch",
    "ModelClosure",
    "NonFiniteLossError",
    "QuadraticModel",
    "RobustLoss",
    "SoftL1Loss",
    "StepInfo",
    "TrivialLoss",
    "cgls",
    "dogleg_step",
    "flatten_parameters",
    "gauss_newton_spectrum",
    "irls_weights",
    "robust_loss",
    "solve_damped",
    "solve_least_squares",
    "trf_trust_region_step",
    "trust_region_lm_step",
    "unflatten_parameters",
]
