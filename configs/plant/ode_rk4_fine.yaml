# @package experiment.plant
# RK4 with 4 steps per sample interval: a more accurate plant than the model.
kind: ode
method: rk4
substeps: 4
