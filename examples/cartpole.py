"""Cart-pole tracking a cart trajectory with the pole upright: the third worked example.

Not in the paper. An under-actuated system (one force, four states) under a
full-state feedback with the structure of an LQR law, ``F = K (x − x_d)``, tuned
for tracking by DiffTune+. Run it::

    python -m examples.cartpole            # LS and adaptive LM from Python
    python -m difftune_torch hydra.searchpath=[file://examples/configs] experiment=cartpole

See docs/tutorials/your-own-system.md for the walk-through.
"""

from __future__ import annotations

import torch
from torch import Tensor

from difftune_torch.controllers import Controller
from difftune_torch.systems import System
from difftune_torch.trajectories import Reference


class CartPole(System):
    """Cart of mass ``M`` on a rail with a uniform pole (mass ``m``, half-length ``l``) hinged on it.

    State ``(p, θ, v, ω)``: cart position and velocity, pole angle from upright
    (positive leaning towards +p) and its rate; control the force ``F`` on the cart.
    Frictionless (Barto, Sutton, Anderson 1983)::

        θ̈ = (g sin θ − cos θ (F + m l ω² sin θ)/(M + m)) / (l (4/3 − m cos² θ/(M + m)))
        p̈ = (F + m l (ω² sin θ − θ̈ cos θ)) / (M + m)
    """

    state_dim = 4
    control_dim = 1
    state_names = ("p", "theta", "v", "omega")
    state_units = ("m", "rad", "m/s", "rad/s")

    def __init__(self, cart_mass: float = 1.0, pole_mass: float = 0.1, half_length: float = 0.5, gravity: float = 9.81):
        super().__init__()
        if min(cart_mass, pole_mass, half_length) <= 0:
            raise ValueError("CartPole: masses and half_length must be positive")
        self.cart_mass, self.pole_mass = float(cart_mass), float(pole_mass)
        self.half_length, self.gravity = float(half_length), float(gravity)

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        theta, v, omega = x[..., 1], x[..., 2], x[..., 3]
        force = u[..., 0]
        total, m, l = self.cart_mass + self.pole_mass, self.pole_mass, self.half_length
        sin, cos = torch.sin(theta), torch.cos(theta)
        push = (force + m * l * omega**2 * sin) / total
        alpha = (self.gravity * sin - cos * push) / (l * (4.0 / 3.0 - m * cos**2 / total))
        accel = push - m * l * alpha * cos / total
        return torch.stack([v, omega, accel, alpha], dim=-1)


class CartPoleFeedback(Controller):
    """``F = k_p (p − p_d) + k_θ (θ − θ_d) + k_v (v − v_d) + k_ω (ω − ω_d) + (M + m) a_d``.

    The structure of the LQR law ``F = −K(x − x_d)`` for this model, with the
    signs written out so that every stabilising gain is positive (a cart-pole is
    balanced by pushing towards the lean, and by positive position feedback on
    the cart); ``a_d`` (reference entry ``"accel"``) is the cart's desired
    acceleration as feed-forward. The lower bounds keep the gains on the
    stabilising side of zero (the linearised loop needs ``k_θ`` above roughly
    ``(M + m) g`` plus the position terms); the upper bounds model a force budget.
    """

    def __init__(
        self,
        k_p: float = 1.0,
        k_theta: float = 25.0,
        k_v: float = 2.0,
        k_omega: float = 4.0,
        lower: float = 0.05,
        upper: float = 500.0,
        total_mass: float = 1.1,
    ) -> None:
        super().__init__()
        for name, value in (("k_p", k_p), ("k_theta", k_theta), ("k_v", k_v), ("k_omega", k_omega)):
            self.add_gain(name, value, lower=lower, upper=upper)
        self.total_mass = float(total_mass)

    def forward(self, x: Tensor, ref: dict[str, Tensor]) -> Tensor:
        e = x - ref["state"]  # (..., 4); gains are scalars or (B,) per trial: all elementwise
        force = (
            self.k_p * e[..., 0]
            + self.k_theta * e[..., 1]
            + self.k_v * e[..., 2]
            + self.k_omega * e[..., 3]
            + self.total_mass * ref["accel"]
        )
        return force.unsqueeze(-1)


class CartSinusoid(Reference):
    """Cart: ``p_d = a sin(w t)`` (with ``v_d`` and feed-forward ``a_d``); pole: upright, ``θ_d = ω_d = 0``."""

    def __init__(self, amplitude: float = 0.5, rate: float = 1.0) -> None:
        self.amplitude, self.rate = float(amplitude), float(rate)

    def sample(self, t: Tensor) -> dict[str, Tensor]:
        a, w = self.amplitude, self.rate
        zero = torch.zeros_like(t)
        state = torch.stack([a * torch.sin(w * t), zero, a * w * torch.cos(w * t), zero], dim=-1)
        return {"state": state, "accel": -a * w * w * torch.sin(w * t)}


# -- tuning it from Python -------------------------------------------------------------------


def make_problem(duration: float = 8.0, dt: float = 0.02, control_weight: float = 1e-3, **controller_options):
    """Model, controller, sampled reference, times, x0 and loss: the Tuner's arguments, as a dict."""
    from difftune_torch.loss import TrackingLoss
    from difftune_torch.trajectories import sample_times

    times = sample_times(duration, dt)
    return dict(
        model=CartPole(),
        controller=CartPoleFeedback(**controller_options),
        reference=CartSinusoid()(times),
        times=times,
        x0=torch.tensor([0.0, 0.1, 0.0, 0.0]),  # at rest, pole leaning 0.1 rad
        loss=TrackingLoss([1.0, 1.0, 0.0, 0.0], control_weight),  # cart position and pole angle
    )


def tune(method: str = "ls", iterations: int = 30, rtol: float = 1e-6, **problem_options):
    """Tune with ``"ls"`` (LineSearch), ``"alm"`` (AdaptiveLevenbergMarquardt) or ``"dbfgs"`` (DampedBFGS).

    Returns ``(TuningResult, problem dict)``; the controller in the dict holds the tuned gains.
    """
    from difftune_torch import optim
    from difftune_torch.checks import check_model
    from difftune_torch.tuner import Tuner

    methods = {"ls": optim.LineSearch, "alm": optim.AdaptiveLevenbergMarquardt, "dbfgs": optim.DampedBFGS}
    problem = make_problem(**problem_options)
    controller = problem["controller"]
    check_model(problem["model"], controller, problem["reference"], problem["x0"], problem["times"][1])
    optimizer = methods[method](controller.gain_param_groups())  # one group per gain, with its bounds
    tuner = Tuner(optimizer=optimizer, **problem)
    return tuner.run(iterations, rtol=rtol), problem


if __name__ == "__main__":
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    for method in ("ls", "alm"):
        result, problem = tune(method)
        loss = result.total_loss_history
        print(
            f"{method:>4}: loss {loss[0]:.4g} -> {loss[-1]:.4g}, RMSE {result.initial_rmse:.4g} -> "
            f"{result.final_rmse:.4g} in {result.iterations} iterations ({result.status}, "
            f"{result.wall_time_s:.1f} s); gains {problem['controller'].gains_dict()}"
        )
