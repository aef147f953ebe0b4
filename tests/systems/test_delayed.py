"""DelayedSystem: the pending controls as state, the first control held, exact sensitivities."""

import pytest
import torch

from difftune_torch.checks import check_model, check_sensitivities
from difftune_torch.controllers.state_slice import StateSliceController
from difftune_torch.delayed_plant import padded_reference
from difftune_torch.rollout import DiscretePlant, rollout
from difftune_torch.systems import DubinsCar
from difftune_torch.systems.delayed import DelayedSystem
from tests.dubins_setup import dubins_problem

torch.set_default_dtype(torch.float64)


def _delayed_problem(delays, max_delay=2, duration=1.0):
    model, controller, times, reference, x0, loss = dubins_problem(duration=duration)
    delayed = DelayedSystem(model, max_delay)
    z0 = delayed.initial_state(x0, delays)
    extra = delayed.state_dim - model.state_dim
    weights = [1.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * extra
    from difftune_torch.loss import TrackingLoss

    return (
        model,
        delayed,
        StateSliceController(controller, model.state_dim),
        controller,
        times,
        padded_reference(reference, delayed.state_dim),
        reference,
        z0,
        x0,
        TrackingLoss(weights),
    )


def test_the_control_acts_delay_samples_late_and_the_first_is_held_until_then():
    car = DubinsCar()
    delayed = DelayedSystem(car, 3)
    z = delayed.initial_state(torch.zeros(5), [2])[0]
    controls = [torch.tensor([float(k + 1), 0.0]) for k in range(5)]
    applied = []
    for u in controls:
        v_before = z[3].clone()
        z = delayed.step(z, u, 0.1)
        applied.append(float((z[3] - v_before) / 0.1))  # v' = v + dt F / m: the applied force
    assert applied == pytest.approx([1.0, 1.0, 1.0, 2.0, 3.0])  # u_0 held for k < 2, then u_{k-2}


def test_zero_delay_member_steps_like_the_system():
    car = DubinsCar()
    delayed = DelayedSystem(car, 2)
    x = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    z = delayed.initial_state(x, [0])[0]
    u = torch.tensor([0.7, -0.2])
    for _ in range(3):
        x, z = car.step(x, u, 0.01), delayed.step(z, u, 0.01)
        assert torch.equal(z[:5], x)


def test_bad_delays_are_refused_by_name():
    with pytest.raises(ValueError, match="max_delay"):
        DelayedSystem(DubinsCar(), 0)
    with pytest.raises(ValueError, match="delays must be whole numbers"):
        DelayedSystem(DubinsCar(), 2).initial_state(torch.zeros(5), [3])
    with pytest.raises(TypeError, match="discrete-time"):
        DelayedSystem(DubinsCar(), 1).rhs(torch.zeros(8), torch.zeros(2))


def test_the_delayed_model_passes_check_model():
    _, delayed, sliced, _, times, reference, _, z0, _, _ = _delayed_problem([2])
    check_model(delayed, sliced, reference, z0, times[1] - times[0], strict=False)


def test_delayed_sensitivities_agree_with_central_differences():
    # three trials with delays 0, 1 and 2 (one model for all), against central differences of the
    # delayed loop's loss: the sensitivities through the pending controls are exact
    _, delayed, sliced, _, times, reference, _, z0, _, loss = _delayed_problem([0, 1, 2])
    report = check_sensitivities(delayed, sliced, reference, times, z0, loss, directions=3)
    assert report.passed, str(report)
    assert report.relative_error.max() < 1e-6


def test_delayed_model_rollout_is_the_delayed_loop():
    model, delayed, sliced, controller, times, reference, physical_ref, z0, x0, _ = _delayed_problem([1], 1)
    trajectory = rollout(DiscretePlant(delayed), sliced, reference, z0, times)
    # by hand: a_k = u_{max(k-1, 0)}
    x, held, states = x0.clone(), None, [x0.clone()]
    for k in range(times.shape[0] - 1):
        ref = {key: value[k] for key, value in physical_ref.items()}
        u = controller(x, ref).detach()
        applied = u if held is None else held
        x = model.step(x, applied, times[k + 1] - times[k])
        held = u
        states.append(x)
    assert torch.allclose(trajectory.states[0, :, :5], torch.stack(states), rtol=0, atol=1e-12)
