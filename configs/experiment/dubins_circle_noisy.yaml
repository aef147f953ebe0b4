# The dubins_circle preset with every state measured through Gaussian noise and an EKF in the loop.
defaults:
  - dubins_circle
  - /estimator@estimator: dubins_ekf
  - _self_

name: dubins_circle_noisy
