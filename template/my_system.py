"""Template: your own system, controller and reference in one file. Copy this folder and edit.

The example filled in is a point mass on a plane with linear drag, tracking a
Lissajous curve under a PD law with per-axis (vector) gains. Replace the three
classes with yours, keep the rules below, and run

    python my_system.py                                   # check, self-check and tune from Python
    python -m difftune_torch hydra.searchpath=[file://configs] experiment=my_experiment optimizer=alm

from this folder (``python -m`` puts the current folder on the import path, so
the YAML's ``_target_: my_system.MySystem`` resolves).

Rules (checked by difftune_torch.checks.check_model before tuning starts):

1. Work on the last dimension only: read components as ``x[..., i]`` and build
   outputs with ``torch.stack([...], dim=-1)``. The functions get one sample
   ``(n,)`` from torch.func and a batch ``(B, n)`` from the rollout.
2. Only torch operations on tensors: no ``.item()``, ``float(x)``, ``math.sin(x)``,
   NumPy, or ``if`` on a tensor value (use ``torch.where``/``torch.clamp``).
3. No in-place writes (``x[0] = ...``, ``x += ...``, filling ``torch.zeros(...)``).
4. Declare gains with ``self.add_gain(name, value, lower=..., upper=...)`` and read
   them as ``self.name``. With ``trials > 1`` each gain gets a leading trial
   dimension ``B``, so combine gains with states elementwise (``self.k_p * e``).
   Give each gain at least one finite bound: the projection keeps it there.
"""

from __future__ import annotations

import torch
from torch import Tensor

from difftune_torch.controllers import Controller
from difftune_torch.systems import System
from difftune_torch.trajectories import Reference


class MySystem(System):
    """Point mass ``m`` with drag ``c``: state ``(p_x, p_y, v_x, v_y)``, control the force ``(f_x, f_y)``."""

    state_dim = 4
    control_dim = 2
    state_names = ("px", "py", "vx", "vy")  # optional, for logs and plots
    state_units = ("m", "m", "m/s", "m/s")  # optional: plot axes, and the RMSE's unit in the summary

    def __init__(self, mass: float = 1.0, drag: float = 0.5) -> None:
        super().__init__()  # nn.Module: always call it first
        self.mass, self.drag = float(mass), float(drag)

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        """Continuous dynamics ``ẋ = rhs(x, u)``; the plant integrates it (plant=ode_rk4)."""
        velocity = x[..., 2:4]
        accel = (u - self.drag * velocity) / self.mass
        return torch.cat([velocity, accel], dim=-1)

    # step(x, u, dt) is the discrete model the sensitivities differentiate. The default
    # is forward Euler, x + dt * rhs(x, u); override it for manifolds or a better scheme.


class MyController(Controller):
    """``u = m (a_d + k_p ∘ (p_d − p) + k_d ∘ (v_d − v)) + c v`` with per-axis gains ``k_p, k_d`` of shape (2,)."""

    def __init__(
        self,
        k_p: float = 2.0,
        k_d: float = 1.0,
        k_p_bounds: tuple[float, float] = (0.1, 100.0),
        k_d_bounds: tuple[float, float] = (0.05, 20.0),
        mass: float = 1.0,
        drag: float = 0.5,
    ) -> None:
        super().__init__()
        # Bounds per gain, each from what that gain does: k_p > 0 keeps the error dynamics
        # stable, k_p < 100 keeps their frequency well below 1/dt; k_d > 0 keeps them damped,
        # and k_d dt < 1 (dt = 0.01 here) keeps the discrete velocity loop stable with margin.
        # One shared lower= for gains of different roles is a common mistake: set them apart.
        self.add_gain("k_p", k_p, lower=k_p_bounds[0], upper=k_p_bounds[1], shape=(2,))  # names k_p[0], k_p[1]
        self.add_gain("k_d", k_d, lower=k_d_bounds[0], upper=k_d_bounds[1], shape=(2,))
        self.mass, self.drag = float(mass), float(drag)  # model constants: plain floats, not gains

    def forward(self, x: Tensor, ref: dict[str, Tensor]) -> Tensor:
        """``x (..., 4)``; ``ref`` holds this sample's entries of :meth:`MyReference.sample`."""
        desired = ref["state"]
        position_error = desired[..., 0:2] - x[..., 0:2]
        velocity_error = desired[..., 2:4] - x[..., 2:4]
        # k_p is (2,) or (B, 2) with per-trial gains: elementwise products broadcast either way
        accel = ref["accel"] + self.k_p * position_error + self.k_d * velocity_error
        return self.mass * accel + self.drag * x[..., 2:4]


class MyReference(Reference):
    """Lissajous curve ``p_d = (a sin w t, a sin 2 w t)`` with its velocity and acceleration."""

    def __init__(self, amplitude: float = 1.0, rate: float = 1.0) -> None:
        self.amplitude, self.rate = float(amplitude), float(rate)

    def sample(self, t: Tensor) -> dict[str, Tensor]:
        """Times ``t (N,)`` → ``"state" (N, 4)`` (what the loss compares with) and extra entries."""
        a, w = self.amplitude, self.rate
        position = torch.stack([a * torch.sin(w * t), a * torch.sin(2 * w * t)], dim=-1)
        velocity = torch.stack([a * w * torch.cos(w * t), 2 * a * w * torch.cos(2 * w * t)], dim=-1)
        accel = torch.stack([-a * w**2 * torch.sin(w * t), -4 * a * w**2 * torch.sin(2 * w * t)], dim=-1)
        return {"state": torch.cat([position, velocity], dim=-1), "accel": accel}


def main(iterations: int = 20, duration: float = 6.0, dt: float = 0.01) -> None:
    """Check the model, self-check its sensitivities, and tune it with adaptive Levenberg–Marquardt."""
    from difftune_torch.checks import check_model, check_sensitivities
    from difftune_torch.loss import TrackingLoss
    from difftune_torch.optim import AdaptiveLevenbergMarquardt
    from difftune_torch.rollout import ODEPlant
    from difftune_torch.trajectories import sample_times
    from difftune_torch.tuner import Tuner

    torch.set_default_dtype(torch.float64)  # tune in float64
    model, controller = MySystem(), MyController()
    times = sample_times(duration, dt)
    reference = MyReference()(times)  # a dict of (N, ...) tensors
    x0 = torch.tensor([0.5, 0.0, 0.0, 0.0])  # starts off the curve
    loss = TrackingLoss(state_weights=[1.0, 1.0, 0.0, 0.0], control_weight=1e-4)

    check_model(model, controller, reference, x0, dt)  # raises a ModelCheckError naming the problem
    print(check_sensitivities(model, controller, reference, times, x0, loss))

    optimizer = AdaptiveLevenbergMarquardt(controller.gain_param_groups())  # one group per gain, with bounds
    tuner = Tuner(model, controller, reference, times, x0, loss, optimizer, plant=ODEPlant(model, method="rk4"))
    result = tuner.run(iterations, rtol=1e-6)
    print(
        f"{result.status}: RMSE {result.initial_rmse:.4g} -> {result.final_rmse:.4g} "
        f"after {result.iterations} iterations; gains {controller.gains_dict()}"
    )


if __name__ == "__main__":
    main()
