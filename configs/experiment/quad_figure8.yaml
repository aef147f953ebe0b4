# Quadrotor on the 3D figure 8 p_d = (sin 2t, sin 4t, sin t): paper section 5.2, appendix B.
# State (p, v, Omega, R) with R row-major (18 numbers), NED frame; control (f, M).
defaults:
  - experiment_schema
  - _self_

name: quad_figure8
system:
  _target_: difftune_torch.systems.Quadrotor
  mass: 4.34
  inertia: [0.0820, 0.0845, 0.1377]
  gravity: 9.81
controller:
  _target_: difftune_torch.controllers.GeometricController
  k_x: 16.0
  k_v: 5.6
  k_R: 8.81
  k_Omega: 2.54
  lower: 0.5
  mass: 4.34
  inertia: [0.0820, 0.0845, 0.1377]
  gravity: 9.81
reference:
  _target_: difftune_torch.trajectories.Figure8
  amplitude: [1.0, 1.0, 1.0]
  frequency: [2.0, 4.0, 1.0]
  heading: [1.0, 0.0, 0.0]
# The sensitivities differentiate the plant's own RK4 step (exact gradients of the simulated loss);
# experiment.model_step=system gives the paper's mixed setup (the system's discrete step beside the
# RK4 plant), which the paper presets (optimizer=*_paper, gd, gdm) select.
model_step: plant
dt: 0.0025
duration: 10.0
# p = v = 0, Omega = (0, 0, 0.001), R = I
x0: [0.0, 0.0, 0.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.001,  1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
loss:
  # the squared position error, summed over the 4001 samples
  state_weights: [1.0, 1.0, 1.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  control_weight: 0.0
iterations: 100
rtol: 0.0
hparams:
  gd_lr: 1.0e-3
  gdm_lr: 1.0e-3
  gdm_momentum: 0.5
  lm_damping: 20.0
  # The Gram metric of gn_paper here (docs/explanation/paper-reproduction.md, scripts/sweep_gram_metric.py): G from the
  # whole state, as eq. 13 is typeset. The other paper presets use the loss's own (the position error).
  gn_paper_gram_state_weights: [1.0, 1.0, 1.0,  1.0, 1.0, 1.0,  1.0, 1.0, 1.0,  1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
  # The Gram metric of optimizer=gn (configs/optimizer/gn.yaml, docs/reference/optimizers.md "GN"): the whole state.
  # The position loss leaves the attitude-rate gains (k_Omega, yaw most) nearly undetermined; G from the
  # position alone makes GN's step huge along them and every shortening of it diverges. The whole-state G
  # also charges a gain change for what it does to v, Omega and R, which keeps those gains where they are.
  gn_gram_state_weights: [1.0, 1.0, 1.0,  1.0, 1.0, 1.0,  1.0, 1.0, 1.0,  1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
