# results.json only: no TensorBoard, figures, checkpoints or progress bar (fast sweeps).
defaults:
  - logging_schema
  - _self_

tensorboard: false
figures: false
checkpoint: false
progress: false
