# BFGS with the DiffTune+ line-search step length (the paper's variant).
# It stops when the curvature s'y turns negative.
defaults:
  - schema/bfgs@_here_
  - _self_

name: bfgs
_target_: difftune_torch.optim.BFGS
safeguard: false
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
