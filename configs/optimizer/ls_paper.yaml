# DiffTune+ hyperparameter-free line search (paper eq. 15), exactly the paper's variant:
# one evaluation per step, no backtracking.
defaults:
  - schema/ls@_here_
  - _self_

name: ls_paper
_target_: difftune_torch.optim.LineSearch
safeguard: false
