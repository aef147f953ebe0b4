# @package _global_
# Gauss-Newton step (DiffTune+ GN, paper eq. 13), with a line search and a subspace fallback.
# The Gram metric G comes from the experiment's hparams.gn_gram_state_weights (absent or null, as on the
# Dubins car: the loss's own weights, the exact Gauss-Newton matrix). The quadrotor presets give the whole
# state: their position loss leaves the attitude-rate gains nearly undetermined, and G from the position
# alone sends the step along them into instability (docs/reference/optimizers.md, "GN").
# A global preset: besides the optimizer it sets experiment.loss.gram_state_weights (so an experiment file
# sets hparams.gn_gram_state_weights, not loss.gram_state_weights, for GN); the command line overrides it.
defaults:
  - schema/gn@optimizer
  - _self_

optimizer:
  name: gn
  _target_: difftune_torch.optim.GaussNewton
  # the run keeps a delay margin of one sample (delay_margin; 0 turns it off)
  delay_margin: 1
experiment:
  loss:
    gram_state_weights: ${oc.select:experiment.hparams.gn_gram_state_weights,null}
