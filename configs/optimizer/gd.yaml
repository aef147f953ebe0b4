# Projected gradient descent (the original DiffTune), lr from the experiment's paper settings.
name: gd
_target_: torch.optim.SGD
lr: ${experiment.hparams.gd_lr}
