# BFGS with Powell damping and a safeguarded LS step: never stops early.
defaults:
  - schema/dbfgs@_here_
  - _self_

name: dbfgs
_target_: difftune_torch.optim.DampedBFGS
max_backtracks: 10
warm_start: true
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
