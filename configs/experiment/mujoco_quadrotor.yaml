# A quadrotor in MuJoCo (difftune_torch/mujoco/models/quadrotor.xml): a free body with four rotor
# thrusts, flown by the geometric controller (through the rotor mixer) on the paper's 3D circle.
# Needs the mujoco extra: pip install -e ".[mujoco]".
defaults:
  - experiment_schema
  - _self_

name: mujoco_quadrotor
mujoco:
  xml: quadrotor.xml
  # null: experiment.dt / the model's timestep (0.01 / 0.0025 = 4 mj_steps per sample)
  substeps: null
  # the squared position error (the free joint's x, y, z)
  weights: {root.x: 1.0, root.y: 1.0, root.z: 1.0}
system:
  _target_: difftune_torch.mujoco.MuJoCoSystem
  fd_eps: 1.0e-6
  fd_centered: true
  workers: null
controller:
  _target_: difftune_torch.mujoco.MuJoCoGeometricController
  k_x: 16.0
  k_v: 5.6
  k_R: 8.81
  k_Omega: 2.54
  lower: 0.5
reference:
  _target_: difftune_torch.mujoco.QuadrotorReferenceInMuJoCo
  reference:
    _target_: difftune_torch.trajectories.Circle3D
    radius: 2.0
    rate: 1.0
    height: 0.1
    heading: [1.0, 0.0, 0.0]
dt: 0.01
duration: 10.0
x0: []
loss:
  state_weights: []
  control_weight: 0.0
iterations: 20
rtol: 0.0
# The paper's hyperparameters do not exist for this problem: what the gd, gdm and lm presets read, set
# to the quadrotor circle's (untuned here; the hyperparameter-free ls, gn and alm need none).
hparams:
  gd_lr: 1.0e-3
  gdm_lr: 1.0e-3
  gdm_momentum: 0.5
  lm_damping: 20.0
