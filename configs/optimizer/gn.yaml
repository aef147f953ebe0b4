# @package _global_
# Gauss-Newton, eps = -1/2 G^-1 g (paper eq. 13), solved robustly when G is singular.
# The Gram metric G comes from the experiment's hparams.gn_gram_state_weights (absent or null, as on the
# Dubins car: the loss's own weights, the exact Gauss-Newton matrix). The quadrotor presets give the whole
# state: their position loss leaves the attitude-rate gains nearly undetermined, and G from the position
# alone sends the step along them into instability (docs/optimizers.md, "GN").
# A global preset: besides the optimizer it sets experiment.loss.gram_state_weights (so an experiment file
# sets hparams.gn_gram_state_weights, not loss.gram_state_weights, for GN); the command line overrides it.
defaults:
  - schema/gn@optimizer
  - _self_

optimizer:
  name: gn
  _target_: difftune_torch.optim.GaussNewton
  rcond: null
  # the paper's step: t = 1, no line search (the library's GaussNewton() default is the safeguarded one)
  safeguard: false
  # the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
  delay_margin: 1
experiment:
  loss:
    gram_state_weights: ${oc.select:experiment.hparams.gn_gram_state_weights,null}
