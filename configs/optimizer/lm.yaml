# Levenberg-Marquardt step with a fixed damping (DiffTune+ LM, the paper's variant).
# The damping mu*I is the experiment's hparams.lm_damping (the paper's: Dubins 0.01, quadrotor 20).
defaults:
  - schema/lm@_here_
  - _self_

name: lm
_target_: difftune_torch.optim.LevenbergMarquardt
damping: ${experiment.hparams.lm_damping}
# the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
delay_margin: 1
