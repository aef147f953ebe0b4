# @package _global_
# DiffTune+ line search as the paper states it (eq. 15): alpha* = 1/2 g'g / (g'Gg) from the full
# gradient, no trial evaluation, the step clipped onto the bounds (plain P_Theta), the literal stop
# rule (relative loss reduction below rtol, a rise included) and the paper's sensitivities: the
# system's own discrete step (Euler + exponential map) beside the RK4 plant.
# A global preset: besides the optimizer it sets experiment and run keys (overridable as usual).
defaults:
  - schema/ls@optimizer
  - _self_

optimizer:
  name: ls_paper
  _target_: difftune_torch.optim.LineSearch
  safeguard: false
  projection: clip
experiment:
  model_step: system
stop_on_rise: true
