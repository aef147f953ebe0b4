# results.json only: no TensorBoard, figures, checkpoints, progress bar or margins (fast sweeps).
defaults:
  - logging_schema
  - _self_

tensorboard: false
figures: false
checkpoint: false
progress: false
margins: false
