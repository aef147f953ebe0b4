"""MuJoCo as the plant and the source of the step Jacobians (the ``mujoco`` extra).

``MuJoCoSystem`` is a :class:`~difftune_torch.systems.System` whose step is ``mj_step`` and
whose Jacobians are ``mjd_transitionFD``'s; ``MuJoCoPlant`` steps one ``MjData`` per trial;
``JointPD`` and ``MuJoCoGeometricController`` are the controllers built from a model;
``JointSines`` and ``QuadrotorReferenceInMuJoCo`` the references. ``experiment=mujoco_arm``
and ``experiment=mujoco_quadrotor`` build them from the configuration
(``experiment.mujoco.xml=path/to/robot.xml`` for a model of one's own).
"""

try:
    import mujoco  # noqa: F401
except ImportError as error:  # pragma: no cover - exercised by a test that hides mujoco
    raise ImportError(
        'difftune_torch.mujoco needs MuJoCo: install the extra with pip install -e ".[mujoco]" '
        f"(or pip install difftune-torch[mujoco]); importing mujoco failed: {error}"
    ) from error

from .controllers import JointPD, MuJoCoGeometricController, initial_joint_gains, joint_inertias
from .plant import MuJoCoPlant
from .references import JointSines, QuadrotorReferenceInMuJoCo
from .system import MuJoCoSystem, load_model

__all__ = [
    "JointPD",
    "JointSines",
    "MuJoCoGeometricController",
    "MuJoCoPlant",
    "MuJoCoSystem",
    "QuadrotorReferenceInMuJoCo",
    "initial_joint_gains",
    "joint_inertias",
    "load_model",
]
