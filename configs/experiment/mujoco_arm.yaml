# A two-link arm in MuJoCo (difftune_torch/mujoco/models/arm.xml): vertical plane, torque motors,
# joint PD gains tuned to track one sine per joint. Needs the mujoco extra: pip install -e ".[mujoco]".
# A model of one's own: experiment.mujoco.xml=path/to/robot.xml (the PD, its initial gains, the
# reference and the loss are all built from the model).
defaults:
  - experiment_schema
  - _self_

name: mujoco_arm
mujoco:
  xml: arm.xml
  # null: experiment.dt / the model's timestep (0.01 / 0.002 = 5 mj_steps per sample)
  substeps: null
  # {}: weight 1 on the position of every actuated joint (else by name: {shoulder: 1.0, elbow_vel: 0.1})
  weights: {}
system:
  _target_: difftune_torch.mujoco.MuJoCoSystem
  # the differences of mjd_transitionFD: step, and central (false: forward, half the cost)
  fd_eps: 1.0e-6
  fd_centered: true
  # threads stepping the trials and the sensitivities' samples (null: every core)
  workers: null
controller:
  _target_: difftune_torch.mujoco.JointPD
  # initial gains k_p = w^2, k_d = 2 zeta w per unit of inertia (tau = M(qpos0) a): the same rule for every model
  bandwidth: 12.566370614359172
  damping: 1.0
  lower: 0.0
reference:
  _target_: difftune_torch.mujoco.JointSines
  amplitude: 0.5
  frequency: 0.25
dt: 0.01
duration: 4.0
# []: the model's qpos0, at rest
x0: []
loss:
  # []: from experiment.mujoco.weights
  state_weights: []
  control_weight: 0.0
iterations: 30
rtol: 0.0
# The paper's hyperparameters do not exist for this problem: what the gd, gdm and lm presets read, set
# to the quadrotor circle's (untuned here; the hyperparameter-free ls, gn and alm need none).
hparams:
  gd_lr: 1.0e-3
  gdm_lr: 1.0e-3
  gdm_momentum: 0.5
  lm_damping: 20.0
