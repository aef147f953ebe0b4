# Gauss-Newton, eps = -1/2 G^-1 g (paper eq. 13), solved robustly when G is singular.
defaults:
  - schema/gn@_here_
  - _self_

name: gn
_target_: difftune_torch.optim.GaussNewton
rcond: null
