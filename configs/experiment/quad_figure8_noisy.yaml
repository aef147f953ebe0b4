# The quad_figure8 preset with noisy sensors and an EKF in the loop (paper section 5.2, appendix B):
#   python -m difftune_torch experiment=quad_figure8_noisy optimizer=lm trials=100 compile=true
# (compile=true: about a minute of one-time compilation, then an EKF sample ~10x cheaper)
# The tuning loss is the squared *estimated* position error against the reference;
# results.json reports the true tracking error beside it.
defaults:
  - quad_figure8
  - /estimator@estimator: quadrotor_ekf
  - _self_

name: quad_figure8_noisy
