# @package _global_
# Projected gradient descent (the original DiffTune), lr from the experiment's paper settings.
# A paper preset: it also selects the paper's sensitivities (experiment.model_step: system, the
# system's own discrete step beside the RK4 plant); experiment.model_step=plant overrides it.
defaults:
  - schema/sgd@optimizer
  - _self_

optimizer:
  name: gd
  _target_: torch.optim.SGD
  lr: ${experiment.hparams.gd_lr}
experiment:
  model_step: system
