# @package _global_
# DiffTune+ Gauss-Newton as the paper states it (eq. 13): eps* = -1/2 G^-1 g from the whole model,
# no acceptance test; the step clipped onto the bounds
# (projection: clip, the plain P_Theta), the literal stop rule (stop_on_rise: relative loss reduction
# below rtol, a rise included) and the paper's sensitivities (experiment.model_step: system, the system's
# own discrete step beside the RK4 plant). The Gram metric G comes from the experiment's
# hparams.gn_paper_gram_state_weights (the setting that reproduces the paper on that case, found by
# scripts/sweep_gram_metric.py; absent or null: the loss's own weights, the exact Gauss-Newton matrix).
# A global preset: besides the optimizer it sets experiment and run keys; the command line overrides them.
defaults:
  - schema/gn@optimizer
  - _self_

optimizer:
  name: gn_paper
  _target_: difftune_torch.optim.GaussNewton
  rcond: null
  safeguard: false
  projection: clip
experiment:
  model_step: system
  loss:
    gram_state_weights: ${oc.select:experiment.hparams.gn_paper_gram_state_weights,null}
stop_on_rise: true
# the paper runs its iterations: no stall tests, and a step into instability ends the run
stall_iterations: null
max_backtracks: 0
