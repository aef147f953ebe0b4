# @package _global_
# Gradient descent with Polyak (heavy-ball) momentum, the paper's GDM.
# A paper preset: it also selects the paper's sensitivities (experiment.model_step: system, the
# system's own discrete step beside the RK4 plant); experiment.model_step=plant overrides it.
defaults:
  - schema/sgd@optimizer
  - _self_

optimizer:
  name: gdm
  _target_: torch.optim.SGD
  lr: ${experiment.hparams.gdm_lr}
  momentum: ${experiment.hparams.gdm_momentum}
experiment:
  model_step: system
