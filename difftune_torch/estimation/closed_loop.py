"""The closed loop on estimates: the controller sees the EKF's estimate, the plant evolves the truth.

Per sample ``k`` (``u`` held over ``[t_k, t_{k+1}]``)::

    u_k      = h(x̂_k, ref_k, θ)                 the controller sees the estimate
    x_{k+1}  = plant.advance(x_k, u_k)           the truth (any Plant: model, other simulator, hardware)
    x̂⁻       = f(x̂_k, u_k)                       EKF predict with the nominal model
    y_{k+1}  = h_s(x_{k+1}, u_k) + ν_{k+1}       the sensors, noise from the trial's own stream
    x̂_{k+1}  = update(x̂⁻, y_{k+1})

The trajectory's ``states`` are the estimates ``x̂`` (what the sensitivities run
on and what the tuning loss is computed from: the estimated position against
the reference, which is all a real system knows); ``true_states`` are the
truth, from which :func:`true_rmse` gives the tracking error the simulation
knows but the tuner never uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ..controllers.base import Controller
from ..loss import TrackingLoss
from ..rollout import ClosedLoopTrajectory, Plant, expand_reference, per_sample_reference
from ..run_options import RunOptions, batch_size_of
from ..trajectories.base import ReferenceSamples
from .ekf import ExtendedKalmanFilter, Manifold, QuadrotorManifold
from .sensors import NoiseStream, Sensor


class EstimatedClosedLoop:
    """``simulate(controller) -> ClosedLoopTrajectory`` with sensors and an EKF in the loop.

    ``x0`` ``(n,)`` or ``(B, n)`` is the true initial state; the filter starts at
    ``x0`` (or ``initial_estimate``) with its initial covariance. Each call is one
    new experiment: it draws fresh noise ``(B, N, q)`` from ``noise`` (one stream
    per trial; checkpoint ``noise.state_dict()`` to resume reproducibly).
    ``jacobian_every`` > 1 reuses the filter's ``F`` and ``H`` for that many steps
    (a cheaper, approximate EKF; 1, the default, is the exact EKF).

    The number of trials ``B`` and ``compile`` are ``options``'s (a :class:`RunOptions`; the
    controller and ``x0`` are checked against it at every call); without ``options``, ``B`` is
    the noise stream's ``num_trials`` and ``compile`` the argument.

    ``compile=True`` runs each sample through one :func:`torch.compile`-d function
    (controller, the plant's :meth:`~difftune_torch.rollout.Plant.step_function`,
    EKF predict with its ``jacfwd`` Jacobian, sensors, update). The per-sample
    work is hundreds of tiny operations, so fusing them pays (``python -m
    scripts.estimation_batch_cost --compile`` measures it; figures in
    docs/how-to/noise-and-estimation.md); states equal the eager loop's to round-off.
    It costs a one-time compilation per batch shape (a second graph when
    ``jacobian_every`` > 1). The plant must have a step function (``ODEPlant``
    with ``euler``/``rk4``, ``DiscretePlant``).
    """

    def __init__(
        self,
        plant: Plant,
        filter: ExtendedKalmanFilter,
        reference: ReferenceSamples,
        times: Tensor,
        x0: Tensor,
        noise: NoiseStream,
        initial_estimate: Tensor | None = None,
        jacobian_every: int = 1,
        compile: bool | None = None,
        options: RunOptions | None = None,
    ) -> None:
        if jacobian_every < 1:
            raise ValueError(f"EstimatedClosedLoop: jacobian_every must be >= 1, got {jacobian_every}")
        if options is not None:
            if compile is not None and bool(compile) != options.compile:
                raise ValueError(
                    f"EstimatedClosedLoop: compile={compile} disagrees with {options}; set it in the options only"
                )
            if noise.num_trials != options.trials:
                raise ValueError(f"EstimatedClosedLoop: a noise stream for {noise.num_trials} trial(s), but {options}")
        self.options = options
        self.compile = options.compile if options is not None else bool(compile)
        self._plant_step = plant.step_function() if self.compile else None
        if self.compile and self._plant_step is None:
            raise ValueError(
                f"EstimatedClosedLoop(compile=True): the plant {type(plant).__name__} has no step_function() "
                "to compile (use an ODEPlant with method euler or rk4 and no options, or a DiscretePlant)"
            )
        self._compiled: dict[int, Callable] = {}
        self.jacobian_every = int(jacobian_every)
        self.plant = plant
        self.filter = filter
        self.sensor = filter.sensor
        self.reference = reference
        self.times = times
        self.x0 = x0
        self.noise = noise
        self.initial_estimate = initial_estimate
        self.last_covariances: Tensor | None = None

    def __call__(self, controller: Controller) -> ClosedLoopTrajectory:
        times = self.times
        num_samples = times.shape[0]
        state_dim = self.x0.shape[-1]
        batch = self._trials(controller)
        reference = expand_reference(self.reference, batch)
        per_step = per_sample_reference(reference)
        x = self.x0.expand(batch, state_dim).clone()
        start = self.initial_estimate if self.initial_estimate is not None else self.x0
        x_hat = start.expand(batch, state_dim).clone()
        P = self.filter.initial_covariance(batch, x)
        eps = self.noise.draw((num_samples, self.sensor.dim), dtype=x.dtype, device=x.device)
        std = self.sensor.std.to(x)
        dts = times.diff()
        F = H = None
        truth, estimates, controls = [x], [x_hat], []
        compiled_step = self._compiled_step(controller) if self.compile else None
        with torch.no_grad():
            for k in range(num_samples - 1):
                fresh = k % self.jacobian_every == 0
                if compiled_step is not None:
                    x, x_hat, P, u, F, H = compiled_step(
                        x, x_hat, P, per_step[k], eps[:, k + 1], dts[k], None if fresh else F, None if fresh else H
                    )
                else:
                    u = controller(x_hat, per_step[k])
                    x = self.plant.advance(x, u, times[k], times[k + 1])
                    x_pred, P, F = self.filter.predict(x_hat, P, u, dts[k], None if fresh else F)
                    y = self.sensor.measure(x, u) + std * eps[:, k + 1]
                    x_hat, P, H = self.filter.update(x_pred, P, y, u, None if fresh else H)
                truth.append(x)
                estimates.append(x_hat)
                controls.append(u)
        self.last_covariances = P
        return ClosedLoopTrajectory(
            times=times,
            states=torch.stack(estimates, dim=1),
            controls=torch.stack(controls, dim=1),
            reference=reference,
            true_states=torch.stack(truth, dim=1),
        )

    def _trials(self, controller: Controller) -> int:
        """``B``: the options' trials (the controller and the tensors checked against them), else the
        noise stream's (where the tensors imply a count, it must be the same)."""
        if self.options is not None:
            return self.options.checked(controller, self.x0, self.reference).trials
        batch = batch_size_of(self.x0, self.reference, controller, self.x0.shape[-1])
        if batch not in (1, self.noise.num_trials):  # 1: shared gains, one x0: the noise stream sets the count
            raise ValueError(f"EstimatedClosedLoop: {batch} trials but a noise stream for {self.noise.num_trials}")
        return self.noise.num_trials

    def _compiled_step(self, controller: Controller) -> Callable:
        """One sample of the loop as a compiled function (gains read from the controller at call time)."""
        key = id(controller)
        if key not in self._compiled:
            plant_step, ekf, sensor = self._plant_step, self.filter, self.sensor

            def closed_loop_step(x, x_hat, P, ref, eps, dt, F, H):
                u = controller(x_hat, ref)
                x = plant_step(x, u, dt)
                x_pred, P, F = ekf.predict(x_hat, P, u, dt, F)
                y = sensor.measure(x, u) + sensor.std.to(x) * eps
                x_hat, P, H = ekf.update(x_pred, P, y, u, H)
                return x, x_hat, P, u, F, H

            self._compiled = {key: torch.compile(closed_loop_step, dynamic=False)}
        return self._compiled[key]


def true_rmse(trajectory: ClosedLoopTrajectory, loss: TrackingLoss) -> Tensor:
    """``(B,)``: RMSE of the *true* states against the reference, weighted as in ``loss``.

    With position weights this is the true position RMSE; falls back to the seen
    states when the trajectory has no separate truth.
    """
    states = trajectory.true_states if trajectory.true_states is not None else trajectory.states
    errors = loss.state_errors(states, trajectory.reference["state"].to(states))
    return torch.sqrt((errors * errors).sum(dim=(1, 2)) / states.shape[1])


class TrueRMSERecorder:
    """A ``Tuner.run`` callback recording the *true* RMSE of every accepted iterate.

    ``Tuner.history`` keeps only gains, loss and (seen-state) RMSE, so the truth
    has to be read while the evaluation is current: pass the recorder as
    ``callback`` (or call it from yours). ``history`` is ``(I+1, B)``;
    :meth:`summary` gives results.json entries.
    """

    def __init__(self, loss: TrackingLoss) -> None:
        self.loss = loss
        self.rows: list[Tensor] = []

    def __call__(self, tuner, iteration: int) -> None:
        trajectory = tuner.evaluate().trajectory  # memoised: the current iterate, no new rollout
        row = true_rmse(trajectory, self.loss)
        del self.rows[iteration:]  # a resumed run overwrites what it repeats
        self.rows.append(row.detach().cpu())  # for reports only: on the CPU, as a checkpoint brings them back

    @property
    def history(self) -> Tensor:
        return torch.stack(self.rows)

    def summary(self) -> dict:
        """``true_rmse_history`` (mean over trials per iteration), ``initial_true_rmse``,
        ``final_true_rmse``, and with several trials ``true_rmse_history_std``, ``final_true_rmse_std``."""
        if not self.rows:
            return {}
        history = self.history.double()
        out = {
            "true_rmse_history": [float(r.mean()) for r in history],
            "initial_true_rmse": float(history[0].mean()),
            "final_true_rmse": float(history[-1].mean()),
        }
        if history.shape[-1] > 1:
            out["true_rmse_history_std"] = [float(r.std()) for r in history]
            out["final_true_rmse_std"] = float(history[-1].std())
        return out

    def state_dict(self) -> dict:
        return {"rows": [r.clone() for r in self.rows]}

    def load_state_dict(self, state: dict) -> None:
        self.rows = [torch.as_tensor(r) for r in state["rows"]]


def estimation_rmse(trajectory: ClosedLoopTrajectory, manifold: Manifold) -> Tensor:
    """``(B, d)``: RMSE over time of each error coordinate of the estimate against the truth."""
    if trajectory.true_states is None:
        raise ValueError("estimation_rmse: the trajectory has no true states")
    err = manifold.error(trajectory.states, trajectory.true_states)
    return torch.sqrt((err * err).mean(dim=1))


# -- Hydra hook: experiment.estimator --------------------------------------------------------------


def ekf_in_the_loop(
    sensor: Sensor,
    process_std: Sequence[float] | float,
    initial_std: Sequence[float] | float = 1e-3,
    manifold: Manifold | str | None = None,
    seed: int = 0,
    jacobian_every: int = 1,
) -> Callable:
    """The factory ``experiment.estimator`` builds: ``(Experiment) -> EstimatedClosedLoop``.

    The filter uses the experiment's *model* (nominal) and the loop its *plant*
    (which may be a different system: ``experiment.plant.system``). ``manifold``
    is a :class:`Manifold`, ``"quadrotor"``, or ``None`` (vector space). The
    noise stream has one stream per trial, seeded from ``seed``; the built loop
    is reachable as ``experiment.simulate`` and its stream as
    ``experiment.simulate.noise`` (to checkpoint). The number of trials and
    whether to compile the loop are the experiment's run options
    (:class:`~difftune_torch.run_options.RunOptions`).
    """
    if isinstance(manifold, str):
        if manifold != "quadrotor":
            raise ValueError(f"ekf_in_the_loop: unknown manifold {manifold!r} (use 'quadrotor' or null)")
        manifold = QuadrotorManifold()

    def factory(experiment) -> EstimatedClosedLoop:
        options = experiment.options
        ekf = ExtendedKalmanFilter(experiment.model, sensor, process_std, initial_std, manifold)
        return EstimatedClosedLoop(
            experiment.plant,
            ekf,
            experiment.reference,
            experiment.times,
            experiment.x0,
            NoiseStream(seed, options.trials),
            jacobian_every=jacobian_every,
            options=options,
        )

    return factory
