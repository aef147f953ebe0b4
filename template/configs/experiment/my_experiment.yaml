# Template preset: copy to <your configs>/experiment/<name>.yaml and edit. Run from the
# folder that holds my_system.py:
#   python -m difftune_torch hydra.searchpath=[file://configs] experiment=my_experiment optimizer=alm
# Every key is checked against difftune_torch/config.py:ExperimentConfig.
defaults:
  - experiment_schema
  - _self_

name: my_experiment              # names the output folder and the logs
system:
  _target_: my_system.MySystem   # module.Class, importable from the current folder
  mass: 1.0                      # ...followed by the constructor's arguments
  drag: 0.5
controller:
  _target_: my_system.MyController
  k_p: 2.0                       # initial gains (a number is broadcast to the gain's shape)
  k_d: 1.0
  k_p_bounds: [0.1, 100.0]       # [lower, upper] per gain: the projection keeps each inside its own box
  k_d_bounds: [0.05, 20.0]
  mass: 1.0
  drag: 0.5
reference:
  _target_: my_system.MyReference
  amplitude: 1.0
  rate: 1.0
dt: 0.01                         # control sample interval
duration: 6.0                    # samples at 0, dt, ..., duration
x0: [0.5, 0.0, 0.0, 0.0]
loss:
  state_weights: [1.0, 1.0, 0.0, 0.0]   # one weight per state; 0 leaves a state out of the loss
  control_weight: 1.0e-4                # lambda in L = sum ||x - x_d||_w^2 + lambda sum ||u||^2
iterations: 20
rtol: 1.0e-6                     # stop when the relative loss reduction is below this
hparams:                         # learning rates read by the gd / gdm / lm presets
  gd_lr: 0.1
  gdm_lr: 0.1
  gdm_momentum: 0.5
  lm_damping: 0.01
