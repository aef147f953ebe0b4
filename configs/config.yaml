# Top-level run configuration. Command line:
#   python -m difftune_torch experiment=<preset> optimizer=<name> iterations=<n> trials=<n> seed=<n>
# Groups: experiment/, optimizer/, plant/ (at experiment.plant, chosen by the preset),
# estimator/ (at experiment.estimator: +estimator=<name>; the noisy presets choose one), logging/.
defaults:
  - run_schema
  - experiment: dubins_circle
  - plant: ode_rk4
  - optimizer: ls
  - logging: default
  - override hydra/help: difftune
  - _self_

iterations: ${experiment.iterations}
rtol: ${experiment.rtol}
trials: 1
# Every trial its own gains (true) or one set shared by all trials, their losses added (false);
# null: per trial whenever trials > 1.
per_trial: null
seed: 0
# Intra-op threads; null picks 1 for a single trial (thousands of tiny kernels) and every
# core for a batch of trials (see the thread study in benchmarks/RESULTS.md).
threads: null
device: cpu
dtype: float64
chunk_size: null
# torch.compile the closed loop (the whole time loop, in C++), the EKF step and the
# sensitivities (Jacobians and recursion): a one-time compilation (seconds to a minute on
# 2 CPU cores), then several times faster per iteration (benchmarks/RESULTS.md).
# Needs plant method euler or rk4.
compile: false
# Continue from checkpoint.pt in the run directory: resume=true hydra.run.dir=<the run's dir>
resume: false
# The delay margin (whole samples of actuation delay) the tuned gains keep; 0 turns it off. The
# optimizer preset chooses it: 1 for ls, gn, lm, bfgs, alm, dbfgs; 0 for gd, gdm and the *_paper presets.
delay_margin: ${oc.select:optimizer.delay_margin,0}

hydra:
  run:
    dir: outputs/${oc.select:experiment.name,unnamed}/${optimizer.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${oc.select:experiment.name,unnamed}_${optimizer.name}
  job:
    chdir: false
