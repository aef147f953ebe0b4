# @package _global_
# DiffTune+ Levenberg-Marquardt as the paper states it: eps = -1/2 (G + mu I)^-1 g with the paper's
# fixed mu (Dubins 0.01, quadrotor 20), no acceptance test, plain clipping onto the bounds, the
# literal stop rule and the paper's sensitivities (the system's own discrete step).
# A global preset: besides the optimizer it sets experiment and run keys (overridable as usual).
defaults:
  - schema/lm@optimizer
  - _self_

optimizer:
  name: lm_paper
  _target_: difftune_torch.optim.LevenbergMarquardt
  damping: ${experiment.hparams.lm_damping}
  projection: clip
experiment:
  model_step: system
stop_on_rise: true
