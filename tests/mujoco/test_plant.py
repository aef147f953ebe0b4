"""MuJoCoPlant: one MjData per trial, the model's own step, divergence as NaN, trials in a thread pool."""

import mujoco
import pytest
import torch

from difftune_torch import DiscretePlant, rollout, sample_times
from difftune_torch.mujoco import JointPD, JointSines, MuJoCoPlant, MuJoCoSystem
from difftune_torch.mujoco.system import model_path


def arm_loop(workers=None, trial_models=None):
    system = MuJoCoSystem("arm.xml", substeps=5, workers=workers, trial_models=trial_models)
    times = sample_times(1.0, 0.01)
    return system, JointPD(system), JointSines(system)(times), times


def test_the_plant_steps_exactly_the_systems_step():
    system, controller, reference, times = arm_loop()
    x0 = system.initial_state()
    plant_run = rollout(MuJoCoPlant(system), controller, reference, x0, times)
    model_run = rollout(DiscretePlant(system), controller, reference, x0, times)
    torch.testing.assert_close(plant_run.states, model_run.states, rtol=0, atol=0)
    assert not plant_run.diverged.any()


def test_one_data_per_trial_stepped_in_threads_gives_the_trials_one_by_one():
    system, controller, reference, times = arm_loop(workers=2)
    x0 = system.initial_state() + torch.tensor([[0.0, 0, 0, 0], [0.1, 0, 0, 0], [0, 0.2, 0, 0]])
    plant = MuJoCoPlant(system)
    batch = rollout(plant, controller, reference, x0, times)
    assert len(plant.datas(3)) == 3
    for b in range(3):
        single = rollout(MuJoCoPlant(arm_loop(workers=1)[0]), controller, reference, x0[b], times)
        torch.testing.assert_close(batch.states[b], single.states[0], rtol=0, atol=0)


def test_trials_with_models_of_their_own():
    heavy = mujoco.MjModel.from_xml_path(str(model_path("arm.xml")))
    heavy.body_mass[1:] *= 1.5
    nominal = mujoco.MjModel.from_xml_path(str(model_path("arm.xml")))
    system, controller, reference, times = arm_loop(trial_models=[nominal, heavy])
    run = rollout(MuJoCoPlant(system), controller, reference, system.initial_state().expand(2, -1), times)
    assert (run.states[1, -1] - run.states[0, -1]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="models for 2 trials, the run has 3"):
        rollout(MuJoCoPlant(system), controller, reference, system.initial_state().expand(3, -1), times)


def test_a_blow_up_mujoco_resets_silently_becomes_divergence():
    system, controller, reference, times = arm_loop()
    controller.set_gains_vector(torch.tensor([3e4, 3e4, 3e3, 3e3]))  # far beyond the 10 ms hold's stability
    run = rollout(MuJoCoPlant(system), controller, reference, system.initial_state(), times)
    assert run.diverged.all()
    first_nan = torch.isnan(run.states[0, :, 0]).nonzero()[0].item()
    assert torch.isnan(run.states[0, first_nan:]).all()  # NaN from the blow-up on, not MuJoCo's reset state


def test_the_sample_interval_must_be_substeps_times_timestep():
    system, controller, reference, _ = arm_loop()
    times = sample_times(1.0, 0.008)
    with pytest.raises(ValueError, match=r"interval of 0.008 s, but substeps × timestep = 5 × 0.002 s"):
        rollout(MuJoCoPlant(system), controller, JointSines(system)(times), system.initial_state(), times)
