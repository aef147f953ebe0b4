"""The ways to get the gradient (and Gram matrix) of the tracking loss, each as a setup returning a callable.

Every ``make_*(problem, batch, device)`` builds its own controller and returns a
zero-argument function that does one full measured unit of work.
"""

from __future__ import annotations

import time

import torch
from torch.func import jacfwd, jacrev, vmap
from torchdiffeq import odeint_adjoint

from difftune_torch.rollout import expand_reference, per_sample_reference, rollout
from difftune_torch.sensitivity import LocalJacobians, propagate_sensitivities

#: The step optimizer of the tuning rows (``optimizer=ls``, the runner's default).
STEP_NAME = "LineSearch"


def _setup(problem, batch, device, per_trial=True):
    """The preset's parts on ``device``: (experiment, controller, times, reference samples, x0)."""
    experiment = problem.build(batch, device, per_trial)
    return experiment, experiment.controller, experiment.times, experiment.reference, experiment.x0


def _per_step(reference, batch):
    ref = expand_reference(reference, batch)
    return ref, per_sample_reference(ref)


def _loss_weights(experiment, like):
    """The loss's weighted state indices and their root weights, on ``like``'s device and dtype."""
    index, root_w = experiment.loss.weighted_indices(experiment.model.state_dim)
    return index.to(like.device), root_w.to(like)


def _weighted_loss(experiment, states, reference):
    e = experiment.loss.state_errors(states, reference["state"])
    return (e * e).sum()


# (1) the floor ---------------------------------------------------------------------------


def make_rollout(problem, batch, device, plant="ode", compile=False):
    """``rollout()`` with the preset's plant (``plant="discrete"``: the model's own step), optionally compiled."""
    overrides = [f"compile={str(compile).lower()}"] + (["plant=discrete"] if plant == "discrete" else [])
    experiment = problem.build(batch, device, True, *overrides)
    return lambda: rollout(
        experiment.plant, experiment.controller, experiment.reference, experiment.x0, experiment.times
    )


# (2) our tuning iteration ----------------------------------------------------------------


def make_tuning_iteration(problem, batch, device, compile=False):
    """One iteration of ``Tuner.run``: the step (with the optimizer's trial evaluations) and the evaluation
    (rollout + sensitivities, g, G) of the new gains, memoised when the accepted trial was already evaluated.

    ``iteration.tuner`` is the tuner (its ``num_rollouts`` and ``num_propagations`` count the work done).
    ``compile=True``: the runner's ``compile=true`` (compiled closed loop and compiled Jacobians).
    """
    _, tuner = problem.tuner(batch, device, f"compile={str(compile).lower()}")
    tuner.run(0)

    def iteration():
        tuner.status = "running"
        tuner.run(len(tuner.history))  # exactly one more iteration
        del tuner.history[:-1]  # keep memory flat over the repeats
        return tuner

    iteration.tuner = tuner
    return iteration


def make_sensitivities_only(problem, batch, device, compile=False):
    """``propagate_sensitivities`` (g and G) along one fixed rollout."""
    experiment, controller, times, reference, x0 = _setup(problem, batch, device)
    run = rollout(experiment.plant, controller, reference, x0, times)
    jacobians = LocalJacobians(experiment.model, controller, compile=compile)
    return lambda: propagate_sensitivities(
        experiment.model, controller, run.states, run.reference, times, experiment.loss, jacobians=jacobians
    )


def ls_tuning_run(problem, iterations, device, compile, max_seconds=None, plant="ode", model_step="system"):
    """Wall time of ``iterations`` LS iterations from the initial gains (one trial), as the runner does them;
    the first evaluation (and with ``compile`` the one-time compilation) is timed apart. Stops early, with
    status ``"time_limit"``, once the tuning has run ``max_seconds``; counts the rollouts, the propagations
    and the accepted steps. ``plant``: ``"ode"`` (the preset's) or ``"discrete"`` (the model's own step);
    ``model_step="plant"`` gives the sensitivities the ODE plant's integrator (``IntegratedSystem``)."""
    overrides = [f"compile={str(compile).lower()}", f"experiment.model_step={model_step}"]
    _, tuner = problem.tuner(1, device, *overrides, *(["plant=discrete"] if plant == "discrete" else []))
    start = time.perf_counter()
    tuner.evaluate()
    first = time.perf_counter() - start
    start = time.perf_counter()

    def stop_at_limit(t, iteration):
        if max_seconds is not None and t.status == "running" and time.perf_counter() - start > max_seconds:
            t.status, t.message = "time_limit", f"stopped after {max_seconds:g} s"

    result = tuner.run(iterations, callback=stop_at_limit)
    tuning = time.perf_counter() - start
    accepted = sum(1 for info in result.step_info if info.get("accepted"))
    return {
        "compile": compile,
        "plant": plant,
        "model_step": model_step,
        "accepted_steps": accepted,
        "iterations": result.iterations,
        "requested_iterations": iterations,
        "status": result.status,
        "rollouts": tuner.num_rollouts,
        "propagations": tuner.num_propagations,
        "first_evaluation_s": first,
        "tuning_s": tuning,
        "total_s": first + tuning,
        "final_rmse": float(result.rmse_history[-1].mean()),
        "initial_rmse": float(result.rmse_history[0].mean()),
    }


# (3) per-step Jacobians inside the time loop --------------------------------------------


def make_per_step_jacobians(problem, batch, device):
    """The MATLAB reference's structure: at every step, simulate, call jacobian() on h and f, update S, g, G."""
    experiment, controller, times, reference, x0 = _setup(problem, batch, device)
    system, plant = experiment.model, experiment.plant
    ref, per_step = _per_step(reference, batch)
    index, root_w = _loss_weights(experiment, x0)
    theta = controller.gains_vector()
    theta = theta.expand(batch, -1) if theta.ndim == 1 else theta
    p = theta.shape[-1]

    def control(x, r, th):
        return controller.control_with_gains(x, r, th)

    dh = vmap(jacrev(control, argnums=(0, 2)))
    df = vmap(jacrev(system.step, argnums=(0, 1)), in_dims=(0, 0, None))

    def run():
        x = x0.clone()
        S = x.new_zeros(batch, system.state_dim, p)
        grad = x.new_zeros(batch, p)
        gram = x.new_zeros(batch, p, p)
        with torch.no_grad():
            for k in range(times.shape[0] - 1):
                r = per_step[k]
                u = controller(x, r)
                dt = times[k + 1] - times[k]
                dh_dx, dh_dth = dh(x, r, theta)
                df_dx, df_du = df(x, u, dt)
                S = (df_dx + df_du @ dh_dx) @ S + df_du @ dh_dth
                x = plant.advance(x, u, times[k], times[k + 1])
                J = root_w[:, None] * S[:, index]
                err = experiment.loss.state_errors(x, ref["state"][:, k + 1])
                grad += 2 * (err[:, :, None] * J).sum(1)
                gram += J.transpose(1, 2) @ J
        return grad, gram

    return run


# (4) backprop through the unrolled rollout ------------------------------------------------


def make_backprop(problem, batch, device):
    """Autograd through the plant and controller: the gradient only (no Gram matrix for GN/LM)."""
    experiment, controller, times, reference, x0 = _setup(problem, batch, device)
    plant = experiment.plant
    ref = expand_reference(reference, batch)

    def run():
        controller.zero_grad(set_to_none=True)
        with torch.enable_grad():
            states, _ = plant.run_closed_loop(controller, ref, x0.clone(), times)
            loss = _weighted_loss(experiment, states, ref)
            loss.backward()
        return [g.grad for g in controller.gain_parameters()]

    return run


# (5) jacfwd of the whole rollout ----------------------------------------------------------


def make_jacfwd(problem, batch, device):
    """Forward-mode Jacobian of all states w.r.t. the shared gains θ (p tangents through the whole loop)."""
    experiment, controller, times, reference, x0 = _setup(problem, batch, device, per_trial=False)
    plant = experiment.plant
    ref = expand_reference(reference, batch)
    index, root_w = _loss_weights(experiment, x0)

    def states_of(theta):
        def law(x, r):
            return controller.control_with_gains(x, r, theta)

        states, _ = plant.run_closed_loop(law, ref, x0.clone(), times)
        return states

    def run():
        theta = controller.gains_vector()
        with torch.no_grad():
            J = jacfwd(states_of)(theta)  # (B, N, n, p)
            states = states_of(theta)
        e = experiment.loss.state_errors(states, ref["state"])
        J = (root_w[:, None] * J[..., index, :]).reshape(batch, -1, theta.shape[0])
        return 2 * torch.einsum("bq,bqp->p", e.reshape(batch, -1), J), (J.transpose(1, 2) @ J).sum(0)

    return run


# (6) torchdiffeq's adjoint on the continuous-time closed loop ----------------------------


class _ContinuousClosedLoop(torch.nn.Module):
    """``ẋ = rhs(x, h(x, ref(t), θ))``: the control not held, the reference sampled at ``t``."""

    def __init__(self, system, controller, reference_fn, batch):
        super().__init__()
        self.system, self.controller, self.reference_fn, self.batch = system, controller, reference_fn, batch

    def forward(self, t, x):
        r = {k: v[0].expand(self.batch, *v.shape[1:]) for k, v in self.reference_fn(t.reshape(1)).items()}
        return self.system.rhs(x, self.controller(x, r))


def make_adjoint(problem, batch, device):
    experiment, controller, times, reference, x0 = _setup(problem, batch, device)
    ref = expand_reference(reference, batch)
    func = _ContinuousClosedLoop(experiment.model, controller, problem.reference_fn(), batch)
    params = tuple(controller.gain_parameters())

    def run():
        controller.zero_grad(set_to_none=True)
        with torch.enable_grad():
            solution = odeint_adjoint(
                func,
                x0.clone(),
                times,
                method="rk4",
                adjoint_params=params,
                options={"grid_constructor": lambda f, y0, t: t},
            )
            loss = _weighted_loss(experiment, solution.transpose(0, 1), ref)
            loss.backward()
        return [g.grad for g in params]

    return run


#: Each method's setup, by the key the benchmark's rows name.
METHOD_SETUPS = {
    "rollout": make_rollout,
    "tuning_iteration": make_tuning_iteration,
    "per_step_jacobians": make_per_step_jacobians,
    "backprop": make_backprop,
    "jacfwd": make_jacfwd,
    "adjoint": make_adjoint,
    "sensitivities_only": make_sensitivities_only,
}
