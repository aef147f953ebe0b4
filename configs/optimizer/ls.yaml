# DiffTune+ line search (paper eq. 15) with the safeguard: the trial point is evaluated and
# alpha shrunk (quadratic interpolation, factor 0.1-0.5) while the loss rises, so a rising step
# is never taken; warm_start begins each step at twice the fraction of alpha* the last one
# accepted. ls_paper drops the check.
defaults:
  - schema/ls@_here_
  - _self_

name: ls
_target_: difftune_torch.optim.LineSearch
safeguard: true
max_backtracks: 10
warm_start: true
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
