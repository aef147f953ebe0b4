# Inverted pendulum with a PD controller (examples/pendulum.py).
#   python -m difftune_torch hydra.searchpath=[file://examples/configs] experiment=pendulum
defaults:
  - experiment_schema
  - _self_

name: pendulum
system:
  _target_: examples.pendulum.Pendulum
controller:
  _target_: examples.pendulum.PendulumPD
  k_p: 12.0
  k_d: 1.0
reference:
  _target_: examples.pendulum.Swing
  amplitude: 0.5
  rate: 2.0
dt: 0.01
duration: 5.0
x0: [0.3, 0.0]
loss:
  state_weights: [1.0, 0.0]
  control_weight: 1.0e-4
iterations: 30
rtol: 1.0e-6
hparams:
  gd_lr: 0.1
  gdm_lr: 0.1
  gdm_momentum: 0.5
  lm_damping: 0.01
