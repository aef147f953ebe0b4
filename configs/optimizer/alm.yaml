# Adaptive Levenberg-Marquardt (new): gain-ratio damping (Nielsen), monotone, no hyperparameter to tune.
defaults:
  - schema/alm@_here_
  - _self_

name: alm
_target_: difftune_torch.optim.AdaptiveLevenbergMarquardt
tau: 1.0e-3
eta: 1.0e-3
max_trials: 10
# damping mu*I, not Moré's scaling (mu*diag(G)): on the quadrotor circle the unscaled damping tunes faster
# (docs/optimizers.md, "AdaptiveLevenbergMarquardt"), and the results/ files use it
scaling: false
# the gain-ratio damping, not the library's default trust region (scipy trf's rules): the results/ files
# were tuned with it, and this keeps them identical
trust_region: false
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
