# The application's --help (Hydra's hydra.help template). Hydra's own flags: --hydra-help.
app_name: difftune
header: |-
  difftune: tune a feedback controller's gains by differentiating the closed loop (DiffTune+).

  Usage: python -m difftune_torch [KEY=VALUE ...]      (or the console script: difftune ...)
  Every run writes results.json, TensorBoard events, loss.png, tracking.png and checkpoint.pt
  into outputs/<experiment>/<optimizer>/<date_time>/ (change it with hydra.run.dir=<folder>).
footer: |-
  Print the whole composed configuration:   python -m difftune_torch --cfg job
  Hydra's own options (multirun, sweeps):   python -m difftune_torch --hydra-help
  More: README.md and the docs (docs/reference/runner.md: the command line).
template: |-
  ${hydra.help.header}

  == Main keys ==
    experiment=NAME      the tuning problem (default dubins_circle); see the presets below
    optimizer=NAME       how the gains are updated (default ls); see the optimizers below
    iterations=N         updates in all (default: the preset's); resumed runs count earlier ones
    trials=N             N closed loops at once, each with gains of its own (Monte Carlo)
    seed=N               seeds torch, numpy and python (default 0)
    rtol=X               stop when every trial's relative loss reduction is in [0, X) (default: the preset's)
    dtype=float64        float64 (default) or float32; the gains are built in it
    device=cpu           cpu, cuda, cuda:1, ...
    compile=false        torch.compile the loop and the sensitivities: a one-time compilation, then faster
    resume=true          continue a run: the latest of this experiment and optimizer, or the one in
                         hydra.run.dir=<the run's folder>; an ended run is left as it is unless
                         iterations= exceeds its budget
    threads=N            intra-op threads (default: 1 for one trial, every core for a batch)
    logging=minimal      results.json only (no TensorBoard, figures, checkpoints, progress bar)
    plant=NAME           how the loop is simulated: ode_rk4 (default), ode_rk4_fine, ode_rk4_so3,
                         ode_dopri5, discrete
    +estimator=NAME      noisy sensors and an EKF in the loop: dubins_ekf, quadrotor_ekf
    experiment.KEY=V     any preset value: experiment.dt=0.01, experiment.duration=3.0,
                         experiment.controller.k_p=0.3, experiment.x0=[0,0,0,0,0],
                         experiment.model_step=plant (exact gradients of the RK4 plant)

  == Presets (experiment=) and their gains (experiment.controller.NAME=V) ==
    dubins_circle        Dubins car on the unit circle (paper 5.1)
                         gains: k_p, k_v, k_psi, k_omega
    dubins_circle_noisy  the same, every state measured with Gaussian noise, an EKF in the loop
                         gains: k_p, k_v, k_psi, k_omega
    quad_circle          quadrotor on a 3D circle (paper 5.2)
                         gains: k_x, k_v, k_R, k_Omega (3 each: k_x=[16,16,16])
    quad_circle_noisy    the same with noisy sensors and an EKF
                         gains: k_x, k_v, k_R, k_Omega (3 each)
    quad_figure8         quadrotor on a 3D figure 8 (paper 5.2)
                         gains: k_x, k_v, k_R, k_Omega (3 each)
    quad_figure8_noisy   the same with noisy sensors and an EKF
                         gains: k_x, k_v, k_R, k_Omega (3 each)
    mujoco_arm           a two-link arm in MuJoCo, joint PD (the mujoco extra; experiment.mujoco.xml=your.xml)
                         gains: k_p, k_d (one per actuated joint)
    mujoco_quadrotor     a quadrotor in MuJoCo, geometric controller through a rotor mixer (the mujoco extra)
                         gains: k_x, k_v, k_R, k_Omega (3 each)
    The gains of any configuration, e.g. a controller or model of your own given by its path:
      python -m difftune_torch.gains experiment=quad_circle
      python -m difftune_torch.gains experiment.controller._target_=mypkg.MyController
      python -m difftune_torch.gains experiment=mujoco_arm experiment.mujoco.xml=path/to/robot.xml

  == Optimizers (optimizer=) ==
    ls          Line search along the gradient (DiffTune+ LS, paper eq. 15), safeguarded: a rising step is never taken.
    ls_paper    the line search as the paper states it (no trial evaluation; sets the paper's run keys)
    gd          projected gradient descent (the original DiffTune), lr from the preset
    gdm         gradient descent with heavy-ball momentum
    gn          Gauss-Newton step (DiffTune+ GN, paper eq. 13), with a line search and a subspace fallback.
    gn_paper    Gauss-Newton as the paper states it
    lm          Levenberg-Marquardt step with a fixed damping (DiffTune+ LM, the paper's variant).
    lm_paper    Levenberg-Marquardt as the paper states it
    alm         Levenberg-Marquardt that adapts its own damping: hyperparameter-free and monotone.
    bfgs        BFGS with the DiffTune+ line-search step length (the paper's variant).
    bfgs_paper  BFGS as the paper states it
    dbfgs       BFGS with Powell damping and a safeguarded LS step: never stops early.
    custom      any torch.optim optimizer: optimizer=custom optimizer._target_=torch.optim.Adam +optimizer.lr=0.05

  == Examples ==
    python -m difftune_torch                                        # Dubins car, LS, the preset's iterations
    python -m difftune_torch experiment=quad_circle optimizer=lm iterations=5
    python -m difftune_torch experiment=dubins_circle_noisy trials=10 iterations=5 logging=minimal
    python -m difftune_torch experiment.controller.k_p=0.3 optimizer=gd iterations=20
    python -m difftune_torch -m optimizer=ls,lm,gn iterations=10    # a sweep, one run each
    python -m difftune_torch resume=true iterations=200              # continue the latest dubins_circle/ls run
    tensorboard --logdir outputs                                    # every run above; sweeps: --logdir multirun

  ${hydra.help.footer}
