# Line search along the gradient (DiffTune+ LS, paper eq. 15), safeguarded: a rising step is never taken.
# warm_start begins each step at twice the fraction of alpha* the last one accepted; ls_paper drops the check.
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
