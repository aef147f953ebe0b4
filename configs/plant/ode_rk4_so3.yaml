# @package experiment.plant
# RK4 as ode_rk4, with R re-orthonormalised after every sample (quadrotor): keeps
# ‖RᵀR − I‖ at round-off even at large tuned gains, where plain RK4 drifts to ~5e-7.
# It steps sample by sample, so it costs more than ode_rk4's single odeint call.
kind: ode
method: rk4
substeps: 1
wrapper:
  _target_: difftune_torch.systems.quadrotor.SO3ProjectedPlant
  _partial_: true
