# Projected gradient descent (the original DiffTune), lr from the experiment's paper settings.
defaults:
  - schema/sgd@_here_
  - _self_

name: gd
_target_: torch.optim.SGD
lr: ${experiment.hparams.gd_lr}
