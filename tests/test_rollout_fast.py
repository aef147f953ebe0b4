"""The optional compiled rollout gives the eager path's numbers (within 1e-10)."""

import warnings

import pytest
import torch

from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout

from .dubins_setup import dubins_problem


@pytest.mark.parametrize("kind", ["ode_rk4", "ode_rk4_substeps", "discrete"])
def test_compiled_rollout_matches_eager_and_follows_gain_changes(kind):
    model, controller, times, reference, _, _ = dubins_problem(duration=0.5)
    make = {
        "ode_rk4": lambda compile: ODEPlant(model, "rk4", compile=compile),
        "ode_rk4_substeps": lambda compile: ODEPlant(model, "rk4", substeps=2, compile=compile),
        "discrete": lambda compile: DiscretePlant(model, compile=compile),
    }[kind]
    eager, compiled = make(False), make(True)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.3, 0.5, 0.0]])
    for gains in ([5.0, 5.0, 5.0, 5.0], [8.0, 2.0, 4.0, 6.0]):  # new gains must not reuse stale constants
        controller.set_gains_vector(torch.tensor(gains))
        want = rollout(eager, controller, reference, x0, times)
        got = rollout(compiled, controller, reference, x0, times)
        torch.testing.assert_close(got.states, want.states, rtol=0, atol=1e-10)
        torch.testing.assert_close(got.controls, want.controls, rtol=0, atol=1e-10)


def test_compiled_step_loop_without_scan_matches_eager(monkeypatch):
    """Where torch has no ``scan`` the compiled step is called once per sample: the same numbers."""
    from difftune_torch import _scan_loops

    monkeypatch.setattr(_scan_loops, "scan", None)
    model, controller, times, reference, _, _ = dubins_problem(duration=0.2)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.3, 0.5, 0.0]])
    want = rollout(ODEPlant(model, "rk4"), controller, reference, x0, times)
    got = rollout(ODEPlant(model, "rk4", compile=True), controller, reference, x0, times)
    torch.testing.assert_close(got.states, want.states, rtol=0, atol=1e-10)
    torch.testing.assert_close(got.controls, want.controls, rtol=0, atol=1e-10)


def test_compiled_quadrotor_loop_matches_eager_per_trial_gains():
    """The geometric controller and the SE(3) model through the compiled loop, per-trial gains."""
    from difftune_torch.controllers.geometric import GeometricController
    from difftune_torch.systems.quadrotor import Quadrotor
    from difftune_torch.trajectories import sample_times
    from difftune_torch.trajectories.quadrotor import Circle3D

    system = Quadrotor()
    controller = GeometricController.for_system(system)
    controller.batch_gains(2)
    with torch.no_grad():
        controller.gain_parameters()[0][1].mul_(1.5)
    times = sample_times(0.1, 0.0025)
    reference = Circle3D()(times)
    x0 = Quadrotor.hover_state()
    want = rollout(ODEPlant(system, "rk4"), controller, reference, x0, times)
    got = rollout(ODEPlant(system, "rk4", compile=True), controller, reference, x0, times)
    assert not torch.equal(want.states[0], want.states[1])
    torch.testing.assert_close(got.states, want.states, rtol=0, atol=1e-10)
    torch.testing.assert_close(got.controls, want.controls, rtol=0, atol=1e-10)


def test_compile_rejects_methods_it_does_not_replicate():
    model, *_ = dubins_problem(duration=0.1)
    with pytest.raises(ValueError, match="compile=True"):
        ODEPlant(model, "dopri5", compile=True)


def test_step_function_gives_advance_for_fixed_grid_plants_only():
    model, controller, times, reference, _, _ = dubins_problem(duration=0.1)
    x = torch.tensor([[0.1, -0.2, 0.3, 0.5, 0.1]])
    u = torch.tensor([[0.7, -0.4]])
    t0, t1 = times[0], times[1]
    for plant in (ODEPlant(model, "rk4"), ODEPlant(model, "euler", substeps=3), DiscretePlant(model)):
        step = plant.step_function()
        torch.testing.assert_close(step(x, u, t1 - t0), plant.advance(x, u, t0, t1), rtol=0, atol=1e-13)
    assert ODEPlant(model, "dopri5").step_function() is None
    assert ODEPlant(model, "rk4", options={"perturb": False}).step_function() is None


def test_compilable_methods_are_the_replicated_steps():
    from difftune_torch.integrators import INCREMENTS

    assert set(ODEPlant.COMPILABLE_METHODS) == set(INCREMENTS)


def test_a_loop_torch_cannot_compile_runs_uncompiled_with_a_warning(monkeypatch):

    real_compile = torch.compile

    def failing_compile(function, **kwargs):
        if "cpp_wrapper" not in kwargs.get("options", {}):  # torch's own uses (eager scan traces with it)
            return real_compile(function, **kwargs)

        def compiled(*args):
            raise RuntimeError("inductor cannot lower this")

        return compiled

    monkeypatch.setattr(torch, "compile", failing_compile)
    model, controller, times, reference, _, _ = dubins_problem(duration=0.2)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.3, 0.5, 0.0]])
    want = rollout(ODEPlant(model, "rk4"), controller, reference, x0, times)
    plant = ODEPlant(model, "rk4", compile=True)
    with pytest.warns(RuntimeWarning, match="could not compile the closed_loop loop"):
        got = rollout(plant, controller, reference, x0, times)
    torch.testing.assert_close(got.states, want.states, rtol=0, atol=1e-10)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = rollout(plant, controller, reference, x0, times)
    assert not [w for w in caught if "could not compile" in str(w.message)]  # warned once
    torch.testing.assert_close(again.states, want.states, rtol=0, atol=1e-10)
