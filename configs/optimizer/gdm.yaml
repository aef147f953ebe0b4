# Gradient descent with Polyak (heavy-ball) momentum, the paper's GDM.
name: gdm
_target_: torch.optim.SGD
lr: ${experiment.hparams.gdm_lr}
momentum: ${experiment.hparams.gdm_momentum}
