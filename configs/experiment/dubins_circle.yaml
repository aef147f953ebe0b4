# Dubins car on the unit circle: paper section 5.1 and appendix A.
defaults:
  - experiment_schema
  - _self_

name: dubins_circle
system:
  _target_: difftune_torch.systems.DubinsCar
  mass: 1.0
  inertia: 1.0
controller:
  _target_: difftune_torch.controllers.DubinsTrackingController
  k_p: 5.0
  k_v: 5.0
  k_psi: 5.0
  k_omega: 5.0
  lower: 0.1
  mass: 1.0
  inertia: 1.0
reference:
  _target_: difftune_torch.trajectories.PlanarCircle
  radius: 1.0
  rate: 1.0
# The sensitivities differentiate the plant's own RK4 step (exact gradients of the simulated loss);
# experiment.model_step=system gives the paper's mixed setup (the system's discrete step beside the
# RK4 plant), which the paper presets (optimizer=*_paper, gd, gdm) select.
model_step: plant
dt: 0.01
duration: 6.28
x0: [0.0, 0.0, 0.0, 0.0, 0.0]
loss:
  state_weights: [1.0, 1.0, 0.0, 0.0, 0.0]
  control_weight: 0.0
iterations: 100
rtol: 1.0e-4
hparams:
  gd_lr: 2.0
  gdm_lr: 2.0
  gdm_momentum: 0.99
  lm_damping: 0.01
