# @package _global_
# DiffTune+ Gauss-Newton as the paper states it (eq. 13): eps* = -1/2 G^-1 g from the whole model,
# no acceptance test, the step clipped onto the bounds (plain P_Theta), the literal stop rule and
# the paper's sensitivities (the system's own discrete step beside the RK4 plant).
# A global preset: besides the optimizer it sets experiment and run keys (overridable as usual).
defaults:
  - schema/gn@optimizer
  - _self_

optimizer:
  name: gn_paper
  _target_: difftune_torch.optim.GaussNewton
  rcond: null
  projection: clip
experiment:
  model_step: system
stop_on_rise: true
