"""DelayedPlant and delayed_rollout: the plant's own loop with the control applied late."""

import pytest
import torch

from difftune_torch import compose
from difftune_torch.builder import build_experiment
from difftune_torch.delayed_plant import DelayedPlant, delayed_rollout
from difftune_torch.rollout import per_sample_reference, rollout

torch.set_default_dtype(torch.float64)


@pytest.fixture(scope="module")
def experiment():
    return build_experiment(compose("experiment=dubins_circle", "experiment.duration=1.0", "logging=minimal"))


def test_zero_delay_is_the_plain_rollout(experiment):
    e = experiment
    plain = rollout(e.plant, e.controller, e.reference, e.x0, e.times)
    through = delayed_rollout(e.plant, e.controller, e.reference, e.x0, e.times, [0, 0], max_delay=2)
    assert torch.allclose(through.states[0], plain.states[0], rtol=0, atol=1e-13)
    assert delayed_rollout(e.plant, e.controller, e.reference, e.x0, e.times, 0).states.shape == plain.states.shape


def test_each_trial_gets_its_own_delay_with_the_first_control_held(experiment):
    e = experiment
    delayed = delayed_rollout(e.plant, e.controller, e.reference, e.x0, e.times, [0, 1, 3])
    per_step = per_sample_reference({k: v.unsqueeze(0) for k, v in e.reference.items()})
    for trial, delay in enumerate((0, 1, 3)):
        x, computed, states = e.x0.unsqueeze(0), [], [e.x0.unsqueeze(0)]
        with torch.no_grad():
            for k in range(e.times.shape[0] - 1):
                computed.append(e.controller(x, per_step[k]))
                x = e.plant.advance(x, computed[max(k - delay, 0)], e.times[k], e.times[k + 1])
                states.append(x)
        assert torch.allclose(delayed.states[trial], torch.cat(states), rtol=0, atol=1e-12), delay


def test_bad_delays_are_refused(experiment):
    e = experiment
    with pytest.raises(ValueError, match="whole numbers"):
        delayed_rollout(e.plant, e.controller, e.reference, e.x0, e.times, [-1])
    with pytest.raises(ValueError, match="exceed the plant's max_delay"):
        delayed_rollout(DelayedPlant(e.plant, 1), e.controller, e.reference, e.x0, e.times, [2])
    with pytest.raises(TypeError, match="must be a Plant"):
        DelayedPlant(object(), 1)
