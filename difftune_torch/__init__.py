"""difftune-torch: auto-tune feedback-controller gains by differentiating the closed loop (DiffTune+).

The public surface; the subpackages hold the rest (``optim``, ``estimation``,
``systems``, ``controllers``, ``trajectories``)::

    rollout(plant, controller, reference, x0, times) -> ClosedLoopTrajectory
    propagate_sensitivities(model, controller, states, reference, times, loss) -> Sensitivities
    Tuner(model, controller, reference, times, x0, loss, optimizer).run(iterations) -> TuningResult
    build_tuner(compose("experiment=quad_circle", "optimizer=lm")) -> (Experiment, Tuner)

``IntegratedSystem(system, "rk4")`` as the Tuner's model next to ``ODEPlant(system, "rk4")``
makes the sensitivities the exact derivatives of the simulated loss.
"""

from .builder import Experiment, RunOptions, build_tuner, compose
from .checks import check_model, check_sensitivities
from .controllers import Controller
from .diagnostics import ModelTrustWarning, check_model_trust
from .loss import TrackingLoss
from .rollout import ClosedLoopTrajectory, DiscretePlant, ODEPlant, Plant, rollout
from .sensitivity import LocalJacobians, Sensitivities, propagate_sensitivities
from .systems import IntegratedSystem, System
from .trajectories import Reference, sample_times
from .tuner import Tuner, TuningResult

__all__ = [
    "ClosedLoopTrajectory",
    "Controller",
    "DiscretePlant",
    "Experiment",
    "IntegratedSystem",
    "LocalJacobians",
    "ModelTrustWarning",
    "ODEPlant",
    "Plant",
    "Reference",
    "RunOptions",
    "Sensitivities",
    "System",
    "TrackingLoss",
    "Tuner",
    "TuningResult",
    "build_tuner",
    "check_model",
    "check_model_trust",
    "check_sensitivities",
    "compose",
    "propagate_sensitivities",
    "rollout",
    "sample_times",
]
