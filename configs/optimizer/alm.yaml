# Adaptive Levenberg-Marquardt: AdaptiveLevenbergMarquardt() with the library's defaults (scipy trf's trust region).
defaults:
  - schema/alm@_here_
  - _self_

name: alm
_target_: difftune_torch.optim.AdaptiveLevenbergMarquardt
