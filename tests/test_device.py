"""Device handling without a GPU: every entry point runs with its tensors on a simulated device.

``tests/simulated_device.py`` makes tensors report another device while computing on the CPU,
and raises where a CPU tensor meets them, as a CUDA run would. A run there must also give the
CPU's results exactly, since the arithmetic is the same. (The numbers of a real GPU, and the
compiled paths, are for ``python -m benchmarks.run --device cuda`` on a machine that has one; the
benchmark's own methods are checked on the simulated device by ``tests/test_benchmark_methods.py``.)
"""

from __future__ import annotations

import pytest
import torch

from difftune_torch import compose
from difftune_torch.checks import check_sensitivities
from difftune_torch.logged_data import Recording, read_recordings, tune_from_recordings, write_recordings
from difftune_torch.optim import LevenbergMarquardt
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.runner import run_experiment
from tests.dubins_setup import dubins_problem
from tests.simulated_device import SIMULATED, DeviceMismatch, OnSimulatedDevice, SimulatedDevice


def test_the_simulated_device_refuses_what_cuda_refuses():
    with SimulatedDevice():
        x = torch.ones(3, device=SIMULATED)
        assert isinstance(x, OnSimulatedDevice) and x.device == SIMULATED
        assert torch.zeros(2, device=x.device).device == SIMULATED
        assert torch.tensor([1.0, 2.0], device=x.device).device == SIMULATED
        assert (x * 2).sum().item() == 6.0 and (x + torch.tensor(1.0)).device == SIMULATED  # CPU scalars mix
        assert (x[torch.tensor([0, 2])]).device == SIMULATED  # so do CPU indices
        with pytest.raises(DeviceMismatch, match="aten.add.Tensor"):
            x + torch.ones(3)
        with pytest.raises(DeviceMismatch, match="CPU generator"):
            torch.randn(3, generator=torch.Generator(), device=SIMULATED)
        assert x.cpu().device.type == "cpu" and (x.cpu() + torch.ones(3)).tolist() == [2.0, 2.0, 2.0]
        w = torch.nn.Parameter(torch.ones(3, device=SIMULATED))
        (w * x).sum().backward()
        assert w.grad.device == SIMULATED and w.grad.tolist() == [1.0, 1.0, 1.0]
        w.data.clamp_(max=0.5)
        assert w.tolist() == [0.5, 0.5, 0.5]
        jac = torch.func.vmap(torch.func.jacfwd(lambda v: v / 2.0))(x[None])
        assert jac.device == SIMULATED and torch.equal(jac.cpu(), 0.5 * torch.eye(3)[None])


@pytest.mark.parametrize(
    "overrides",
    [
        pytest.param(["experiment=dubins_circle", "optimizer=lm", "experiment.duration=0.3"], id="dubins-lm"),
        pytest.param(
            ["experiment=quad_circle", "optimizer=ls", "experiment.duration=0.3"], id="quad-ls", marks=pytest.mark.slow
        ),  # the quadrotor's thousands of small ops, each dispatched in Python
        pytest.param(
            ["experiment=dubins_circle_noisy", "optimizer=gd", "trials=3", "experiment.duration=0.3"],
            id="dubins-ekf-3-trials",
        ),
        pytest.param(
            ["experiment=quad_circle_noisy", "optimizer=lm", "trials=2", "experiment.duration=0.1"],
            id="quad-ekf-2-trials",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_the_runner_gives_the_cpu_results_on_another_device(overrides):
    """The whole runner (model check, rollout, EKF, sensitivities, optimizer step) with device=<simulated>."""
    common = [*overrides, "iterations=2", "logging.progress=false"]
    on_cpu = run_experiment(compose(*common), None)
    with SimulatedDevice():
        on_device = run_experiment(compose(*common, f"device={SIMULATED.type}"), None)
    assert on_device["gains"] == on_cpu["gains"]
    assert on_device["final_rmse"] == on_cpu["final_rmse"] and on_device["loss_history"] == on_cpu["loss_history"]


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_logged_data_and_the_gradient_check_run_on_the_gains_device(tmp_path, suffix):
    """A run on the device is logged (to the CPU), written and read back; tuning from the log and
    check_sensitivities follow the controller's device and give the CPU's gains."""
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.5)
    theta0 = controller.gains_vector()
    logs = [Recording.from_trajectory(rollout(ODEPlant(model), controller, reference, x0, times), theta0)]
    on_cpu = tune_from_recordings(
        logs, model, controller, loss, LevenbergMarquardt(controller.gain_param_groups(), damping=0.01)
    )
    controller.set_gains_vector(theta0)
    path = tmp_path / f"log{suffix}"
    with SimulatedDevice():
        model.to(SIMULATED), controller.to(SIMULATED)
        reference_d = {k: v.to(SIMULATED) for k, v in reference.items()}
        times_d, x0_d = times.to(SIMULATED), x0.to(SIMULATED)
        trajectory = rollout(ODEPlant(model), controller, reference_d, x0_d, times_d)
        write_recordings(
            path, [Recording.from_trajectory(trajectory, controller.gains_vector())], controller.gain_names()
        )
        from_log = tune_from_recordings(
            read_recordings(path, 5, 2, controller.gain_names()),
            model,
            controller,
            loss,
            LevenbergMarquardt(controller.gain_param_groups(), damping=0.01),
        )
        assert from_log.gains.device == SIMULATED
        gains = from_log.gains.cpu()
        controller.set_gains_vector(theta0.to(SIMULATED))
        report = check_sensitivities(model, controller, reference_d, times_d, x0_d, loss)
    torch.testing.assert_close(gains, on_cpu.gains, rtol=0, atol=1e-12)  # the CSV holds repr() floats: exact
    assert report.passed


@pytest.mark.parametrize(
    "overrides",
    [["experiment=dubins_circle", "optimizer=lm"], ["experiment=dubins_circle_noisy", "optimizer=gd", "trials=2"]],
    ids=["lm", "ekf-2-trials"],
)
def test_outputs_and_resume_work_on_another_device(tmp_path, overrides):
    """Checkpoint, TensorBoard events and figures are written from the device, and a run resumed there (its
    checkpoint read onto the CPU, as ``map_location="cpu"`` does) ends where an uninterrupted CPU run ends."""
    common = [*overrides, "experiment.duration=0.3", "logging.progress=false"]
    uninterrupted = run_experiment(compose(*common, "iterations=3"), None)
    with SimulatedDevice():
        run_experiment(compose(*common, "iterations=2", f"device={SIMULATED.type}"), tmp_path)
        resumed = run_experiment(compose(*common, "iterations=3", "resume=true", f"device={SIMULATED.type}"), tmp_path)
    assert {"checkpoint.pt", "results.json", "loss.png", "tracking.png"} <= {p.name for p in tmp_path.iterdir()}
    assert list(tmp_path.glob("events.out.tfevents.*"))
    assert resumed["gains"] == uninterrupted["gains"] and resumed["iterations"] == 3
    assert resumed.get("true_rmse_history") == uninterrupted.get("true_rmse_history")
