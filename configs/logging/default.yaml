# TensorBoard events, figures, a checkpoint per iteration, and a progress bar on a TTY.
defaults:
  - logging_schema
  - _self_

tensorboard: true
figures: true
checkpoint: true
progress: true
flush_secs: 10
