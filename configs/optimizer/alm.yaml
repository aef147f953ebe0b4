# Levenberg-Marquardt that adapts its own damping: hyperparameter-free and monotone.
# AdaptiveLevenbergMarquardt() with the library's defaults (trust_region: auto, scipy trf's radius rules).
defaults:
  - schema/alm@_here_
  - _self_

name: alm
_target_: difftune_torch.optim.AdaptiveLevenbergMarquardt
