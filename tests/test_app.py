"""The real entry points as subprocesses: outputs of a run, error messages, sweeps with launchers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHORT = ["experiment.duration=1.0", "logging.progress=false"]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"}


def _run(args: list[str], tmp_path: Path, console_script: bool = False) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("difftune")
    command = [str(script)] if console_script else [sys.executable, "-m", "difftune_torch"]
    return subprocess.run(command + args, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)


def _scalars(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir))
    events.Reload()
    return events


@pytest.mark.skipif(
    shutil.which("difftune", path=str(Path(sys.executable).parent)) is None,
    reason="the difftune console script is not installed",
)
def test_a_run_through_the_console_script_writes_results_events_and_figures(tmp_path):
    run_dir = tmp_path / "run"
    done = _run(["optimizer=lm", "iterations=3", *SHORT, f"hydra.run.dir={run_dir}"], tmp_path, console_script=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "dubins_circle / lm: 3 iterations" in done.stdout
    results = json.loads((run_dir / "results.json").read_text())
    for key in (
        "experiment",
        "optimizer",
        "iterations",
        "initial_rmse",
        "final_rmse",
        "rmse_history",
        "loss_history",
        "initial_gains",
        "gains",
        "wall_time_s",
        "status",
    ):
        assert key in results
    assert results["optimizer"] == "lm" and results["iterations"] == 3
    assert set(results["gains"]) == {"k_p", "k_v", "k_psi", "k_omega"}
    assert (run_dir / "loss.png").stat().st_size > 1000 and (run_dir / "tracking.png").stat().st_size > 1000
    assert (run_dir / "checkpoint.pt").exists() and (run_dir / ".hydra" / "config.yaml").exists()
    assert not list(tmp_path.glob("outputs"))  # nothing in the working directory
    events = _scalars(run_dir)
    tags = set(events.Tags()["scalars"])
    expected = {
        "tracking/loss",
        "tracking/rmse",
        "gains/k_p",
        "gains/k_v",
        "gains/k_psi",
        "gains/k_omega",
        "optimizer/damping",
        "reduction/predicted",
        "reduction/actual",
        "steps/accepted",
        "steps/accepted_total",
        "steps/rejected_total",
    }
    assert expected <= tags, expected - tags
    rmse = events.Scalars("tracking/rmse")
    assert [e.step for e in rmse] == [0, 1, 2, 3]
    assert rmse[-1].value == pytest.approx(results["final_rmse"], rel=1e-6)
    assert events.Scalars("optimizer/damping")[0].value == pytest.approx(0.01)


def test_monte_carlo_run_logs_spread_and_draws_the_band(tmp_path):
    from difftune_torch import compose as make_cfg
    from difftune_torch.runner import run_experiment

    cfg = make_cfg(
        "optimizer=gd",
        "iterations=2",
        "trials=3",
        *SHORT,
        "+experiment.estimator.sigma=1e-3",
        "+experiment.estimator._target_=tests.test_resume.noisy_states",
    )
    results = run_experiment(cfg, tmp_path)
    for key in ("loss_history_mean", "loss_history_std", "gains_mean", "gains_std"):
        assert key in results
    assert len(results["gains"]["k_p"]) == 3 and results["loss_history_std"][-1] > 0
    assert json.loads((tmp_path / "results.json").read_text())["trials"] == 3
    tags = set(_scalars(tmp_path).Tags()["scalars"])
    assert {"tracking/loss_std", "tracking/rmse_std", "optimizer/lr"} <= tags
    assert (tmp_path / "loss.png").exists() and (tmp_path / "tracking.png").exists()


def _one_config_error(done: subprocess.CompletedProcess) -> str:
    """The error of a rejected command line: exit 2, at most three lines, none of Hydra's own report."""
    assert done.returncode == 2, done.stderr[-3000:]
    lines = done.stderr.strip().splitlines()
    assert 1 <= len(lines) <= 3, done.stderr
    assert lines[0].startswith("difftune: ")
    for hydra_report in ("Config search path", "HYDRA_FULL_ERROR", "Traceback"):
        assert hydra_report not in done.stderr
    return done.stderr


@pytest.mark.parametrize(
    "args, expected",
    [
        (
            ["experiment=dubins_circl"],
            ["config error at 'experiment'", "did you mean 'dubins_circle'?", "quad_figure8"],
        ),
        (["experiment.controller.k_foo=1.0"], ["'experiment.controller.k_foo'", "gains: k_p, k_v, k_psi, k_omega"]),
        (["experiment.dt=-1"], ["config error at 'experiment.dt'"]),
    ],
    ids=["preset", "gain", "value"],  # the other messages, without a process each: tests/test_config_errors.py
)
def test_every_config_error_is_one_short_report_and_leaves_no_run_folder(tmp_path, args, expected):
    done = _run([*args, "logging.progress=false"], tmp_path)
    report = _one_config_error(done)
    for text in expected:
        assert text in report
    assert not (tmp_path / "outputs").exists(), sorted(p.name for p in (tmp_path / "outputs").rglob("*"))


def test_a_run_directory_that_cannot_be_made_is_one_line_not_a_traceback(tmp_path):
    (tmp_path / "a_file").write_text("x")
    report = _one_config_error(_run([f"hydra.run.dir={tmp_path / 'a_file' / 'run'}"], tmp_path))
    assert "cannot make the run directory" in report and "a_file" in report


def test_resume_without_a_run_dir_continues_the_latest_run_and_an_ended_run_stays_as_it_is(tmp_path):
    args = ["iterations=1", *SHORT]
    assert _run(args, tmp_path).returncode == 0
    (run_dir,) = (tmp_path / "outputs" / "dubins_circle" / "ls").iterdir()
    before = {str(p): p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.suffix != ".log"}
    done = _run([*args, "resume=true"], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    output = done.stdout + done.stderr
    assert f"continuing the latest run of dubins_circle / ls, {run_dir}" in output
    assert "had ended at iteration 1 (status max_iterations)" in output
    assert [p.name for p in run_dir.parent.iterdir()] == [run_dir.name]  # no new run folder
    after = {str(p): p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.suffix != ".log"}
    assert after == before  # .hydra/ included: the resumed run keeps the config it was started with


def _sweep(tmp_path: Path, launcher: list[str]) -> list[dict]:
    sweep_dir = tmp_path / "sweep"
    done = _run(
        ["-m", "optimizer=gd,ls", "iterations=1", *SHORT, "logging=minimal", *launcher, f"hydra.sweep.dir={sweep_dir}"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    found = sorted(sweep_dir.glob("*/results.json"))
    assert [p.parent.name for p in found] == ["0_dubins_circle_gd", "1_dubins_circle_ls"]
    return [json.loads(p.read_text()) for p in found]


def test_a_sweep_with_the_basic_launcher(tmp_path):
    gd, ls = _sweep(tmp_path, [])
    assert (gd["optimizer"], ls["optimizer"]) == ("gd", "ls")


@pytest.mark.slow  # two worker processes that each import torch and compose: the basic launcher's test covers sweeps
def test_a_two_job_sweep_with_the_joblib_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    gd, ls = _sweep(tmp_path, ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])
    assert gd["iterations"] == ls["iterations"] == 1


@pytest.mark.slow
def test_a_sweep_with_the_submitit_local_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    gd, ls = _sweep(tmp_path, ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5"])
    assert gd["final_rmse"] < gd["initial_rmse"]


# -- help, a run without a terminal, outputs that cannot be written ----------------------------------------


def test_help_explains_the_keys_lists_every_preset_and_optimizer_and_no_schema(tmp_path):
    done = _run(["--help"], tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    text = done.stdout
    sections = (
        "== Main keys ==",
        "== Presets (experiment=) and their gains (experiment.controller.NAME=V) ==",
        "== Optimizers (optimizer=) ==",
        "== Examples ==",
    )
    for section in sections:
        assert section in text
    configs = REPO / "configs"
    for group in ("experiment", "optimizer"):
        for preset in sorted(p.stem for p in (configs / group).glob("*.yaml")):
            assert f"\n  {preset} " in text, f"{group}={preset} is missing from --help"
    assert "schema" not in text
    from difftune_torch.gains import gain_table

    for preset in sorted(p.stem for p in (configs / "experiment").glob("*.yaml")):
        gains = [line.split()[0] for line in gain_table(f"experiment={preset}")[1:]]
        entry = text.split(f"\n  {preset} ", 1)[1].split("\n", 2)[1]
        assert entry.strip().startswith(f"gains: {', '.join(gains)}"), (preset, entry)
    assert "python -m difftune_torch.gains" in text


def test_a_run_without_a_terminal_logs_every_iteration_and_the_unit(tmp_path):
    """stdout and stderr are pipes here: one log line per iteration, the RMSE in the system's unit,
    and a gain given on the command line kept in the run's dtype."""
    run_dir = tmp_path / "run"
    done = _run(
        [
            "optimizer=lm",
            "iterations=2",
            "experiment.duration=1.0",
            "logging=minimal",
            "experiment.controller.k_p=0.3",
            f"hydra.run.dir={run_dir}",
        ],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    output = done.stdout + done.stderr
    for iteration in range(3):
        assert f"iteration {iteration}/2: loss " in output, output[-2000:]
    assert ", RMSE " in output and " m, step " in output and ", elapsed " in output
    assert " m in " in done.stdout.splitlines()[-3]  # the summary: "RMSE a -> b m in t s"
    results = json.loads((run_dir / "results.json").read_text())
    assert results["initial_gains"]["k_p"] == 0.3 and results["rmse_unit"] == "m"


def test_an_unwritable_run_directory_is_refused_before_computing(tmp_path):
    from difftune_torch import compose
    from difftune_torch.runner import RunOutputError, run_experiment

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cfg = compose("experiment.duration=1.0", "iterations=0", "logging=minimal")
    with pytest.raises(RunOutputError, match=r"cannot write to the run directory .*a_file/run: .*nothing was computed"):
        run_experiment(cfg, blocker / "run")


def test_a_failed_figure_says_results_json_is_complete(tmp_path, monkeypatch):
    from difftune_torch import compose, runner

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runner, "write_figures", full_disk)
    cfg = compose("experiment.duration=1.0", "iterations=0", "logging.tensorboard=false", "logging.checkpoint=false")
    with pytest.raises(
        runner.RunOutputError,
        match=r"could not write .*loss.png, tracking.png: No space left on "
        r"device; .*results.json is complete",
    ):
        runner.run_experiment(cfg, tmp_path)
    assert json.loads((tmp_path / "results.json").read_text())["iterations"] == 0
    monkeypatch.setattr(runner, "write_results", full_disk)
    with pytest.raises(
        runner.RunOutputError,
        match=r"results.json: No space left on device; results.json was not "
        r"written",
    ):
        runner.run_experiment(cfg, tmp_path / "second")
    assert not (tmp_path / "second" / "results.json").exists()


def test_the_tracking_plot_labels_its_axes_with_units(tmp_path, monkeypatch):
    from difftune_torch import compose, figures, runner

    seen = {}

    def capture(times, reference, runs, indices, names, path, title="", **kwargs):
        seen["names"] = [names[i] for i in indices]
        return path

    monkeypatch.setattr(figures, "tracking_plot", capture)
    runner.run_experiment(
        compose("experiment.duration=1.0", "iterations=0", "logging.tensorboard=false", "logging.checkpoint=false"),
        tmp_path,
    )
    assert seen["names"] == ["x [m]", "y [m]"]
