# Cart-pole tracking a cart sinusoid with the pole upright (examples/cartpole.py).
# A preset of your own: put it in <dir>/experiment/<name>.yaml and run, from the
# directory that holds the `examples` package,
#   python -m difftune_torch hydra.searchpath=[file://examples/configs] experiment=cartpole optimizer=alm
defaults:
  - experiment_schema   # the typed schema every preset merges into (difftune_torch/config.py)
  - _self_

name: cartpole
system:
  _target_: examples.cartpole.CartPole     # any importable class: module path + class name
  cart_mass: 1.0
  pole_mass: 0.1
  half_length: 0.5
controller:
  _target_: examples.cartpole.CartPoleFeedback
  k_p: 1.0
  k_theta: 25.0
  k_v: 2.0
  k_omega: 4.0
  lower: 0.05
  upper: 500.0
  total_mass: 1.1
reference:
  _target_: examples.cartpole.CartSinusoid
  amplitude: 0.5
  rate: 1.0
dt: 0.02
duration: 8.0
x0: [0.0, 0.1, 0.0, 0.0]
# The plant is chosen on the command line: plant=ode_rk4 (default: the continuous rhs,
# integrated with RK4 between samples) or plant=discrete (the model's own step).
loss:
  state_weights: [1.0, 1.0, 0.0, 0.0]   # cart position and pole angle
  control_weight: 1.0e-3
iterations: 30
rtol: 1.0e-6
hparams:            # read by the gd / gdm / lm optimizer presets
  gd_lr: 0.5
  gdm_lr: 0.5
  gdm_momentum: 0.5
  lm_damping: 0.01
