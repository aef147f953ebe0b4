# Line search with the trial point evaluated and alpha halved while the loss rises (robust).
defaults:
  - schema/ls@_here_
  - _self_

name: ls_safe
_target_: difftune_torch.optim.LineSearch
safeguard: true
max_backtracks: 10
