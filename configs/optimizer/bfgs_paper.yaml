# @package _global_
# DiffTune+ BFGS as the paper states it: direction -H g, step length from the LS formula along it,
# no acceptance test, termination when the curvature s'y turns non-positive, plain clipping onto
# the bounds, the literal stop rule and the paper's sensitivities (the system's own discrete step).
# A global preset: besides the optimizer it sets experiment and run keys (overridable as usual).
defaults:
  - schema/bfgs@optimizer
  - _self_

optimizer:
  name: bfgs_paper
  _target_: difftune_torch.optim.BFGS
  safeguard: false
  projection: clip
experiment:
  model_step: system
stop_on_rise: true
