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
  - _self_

iterations: ${experiment.iterations}
rtol: ${experiment.rtol}
trials: 1
seed: 0
# Intra-op threads: 1 is fastest for the many small per-step kernels (see benchmarks/).
threads: 1
device: cpu
dtype: float64
chunk_size: null
# Continue from checkpoint.pt in the run directory: resume=true hydra.run.dir=<the run's dir>
resume: false

hydra:
  run:
    dir: outputs/${experiment.name}/${optimizer.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${experiment.name}_${optimizer.name}
  job:
    chdir: false
