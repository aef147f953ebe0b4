# @package experiment.estimator
# Dubins car: every state measured with Gaussian noise, an EKF (vector space) in the loop.
_target_: difftune_torch.estimation.ekf_in_the_loop
sensor:
  _target_: difftune_torch.estimation.DubinsSensor
  position_std: 0.01     # m
  heading_std: 0.01      # rad
  speed_std: 0.01        # m/s
  angular_rate_std: 0.01 # rad/s
process_std: [1.0e-4, 1.0e-4, 1.0e-4, 1.0e-3, 1.0e-3]
initial_std: 1.0e-3
manifold: null
seed: ${seed}
jacobian_every: 1
