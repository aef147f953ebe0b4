# @package experiment.estimator
# Noisy sensors of the paper's appendix B and an error-state EKF on SO(3) in the loop
# (difftune_torch/estimation, docs/how-to/noise-and-estimation.md). The controller sees the
# estimate, the plant evolves the truth, the sensitivities and the loss use the estimate.
_target_: difftune_torch.estimation.ekf_in_the_loop
sensor:
  _target_: difftune_torch.estimation.QuadrotorSensor
  position_std: 0.014        # m
  acceleration_std: 0.02     # m/s^2 (world frame, from the held thrust)
  angular_velocity_std: 1.4e-3  # rad/s
  yaw_std: 1.7e-3            # rad
  mass: ${experiment.system.mass}
  gravity: ${experiment.system.gravity}
# per-step standard deviations of the error-state (dp, dv, dOmega, dtheta)
process_std: [1.0e-4, 1.0e-4, 1.0e-4,  1.0e-3, 1.0e-3, 1.0e-3,  1.0e-3, 1.0e-3, 1.0e-3,  1.0e-4, 1.0e-4, 1.0e-4]
initial_std: 1.0e-3
manifold: quadrotor
# each trial draws its own noise stream from (seed, trial, rollout number)
seed: ${seed}
# reuse F and H for this many steps (1: exact EKF; 10: ~2x cheaper, same accuracy here)
jacobian_every: 1
