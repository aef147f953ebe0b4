# @package experiment.plant
# Adaptive Dormand-Prince 5(4) between samples (slow; a reference plant).
kind: ode
method: dopri5
rtol: 1.0e-9
atol: 1.0e-11
