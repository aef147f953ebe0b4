# Levenberg-Marquardt that adapts its own damping: hyperparameter-free and monotone.
# AdaptiveLevenbergMarquardt() with the library's defaults (trust_region: auto, scipy trf's radius rules).
defaults:
  - schema/alm@_here_
  - _self_

name: alm
_target_: difftune_torch.optim.AdaptiveLevenbergMarquardt
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
