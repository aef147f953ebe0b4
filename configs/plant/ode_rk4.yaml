# @package experiment.plant
# The continuous model integrated by classical RK4, one step per sample interval,
# with the control held (zero-order hold). The presets' default.
kind: ode
method: rk4
substeps: 1
