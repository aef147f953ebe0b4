# BFGS with Powell damping and a safeguarded LS step: never stops early.
defaults:
  - schema/dbfgs@_here_
  - _self_

name: dbfgs
_target_: difftune_torch.optim.DampedBFGS
max_backtracks: 10
warm_start: true
