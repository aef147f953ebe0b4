# @package experiment.plant
# The plant is the system's own discrete model x_{k+1} = f(x_k, u_k): the loop the
# sensitivities describe exactly.
kind: discrete
