# Gradient descent with Polyak (heavy-ball) momentum, the paper's GDM.
defaults:
  - schema/sgd@_here_
  - _self_

name: gdm
_target_: torch.optim.SGD
lr: ${experiment.hparams.gdm_lr}
momentum: ${experiment.hparams.gdm_momentum}
