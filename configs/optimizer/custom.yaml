# Any torch.optim.Optimizer (or LeastSquaresOptimizer) of your own, from the command line:
#   optimizer=custom optimizer._target_=torch.optim.Adam +optimizer.lr=0.05
# It is built as Opt(controller.gain_param_groups(), **options).
name: custom
_target_: ???
