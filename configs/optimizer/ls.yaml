# DiffTune+ line search (paper eq. 15) with the safeguard: the trial point is evaluated and
# alpha halved while the loss rises, so a rising step is never taken. ls_paper drops the check.
defaults:
  - schema/ls@_here_
  - _self_

name: ls
_target_: difftune_torch.optim.LineSearch
safeguard: true
max_backtracks: 10
