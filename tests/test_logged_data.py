import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from difftune_torch.logged_data import (
    LogTuningError,
    Recording,
    RecordingError,
    RecordingWarning,
    check_output_path,
    read_recordings,
    tune_from_recordings,
    write_gains,
    write_recordings,
)
from difftune_torch.optim import AdaptiveLevenbergMarquardt, GaussNewton, LevenbergMarquardt, LineSearch
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from tests.dubins_setup import dubins_problem

ROOT = Path(__file__).resolve().parents[1]


def _lm(controller, damping=0.01):
    return LevenbergMarquardt(controller.gain_param_groups(), damping=damping)


def _sgd(controller, lr, momentum=0.0):
    return torch.optim.SGD(controller.gain_param_groups(), lr=lr, momentum=momentum)


@pytest.fixture
def logged():
    model, controller, times, reference, x0, loss = dubins_problem(duration=1.0)
    traj = rollout(ODEPlant(model), controller, reference, x0, times)
    rec = Recording.from_trajectory(traj, controller.gains_vector())
    return model, controller, loss, traj, [rec, Recording.from_trajectory(traj, controller.gains_vector(), name="1")]


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_roundtrip(tmp_path, logged, suffix):
    model, controller, loss, traj, recs = logged
    path = tmp_path / f"log{suffix}"
    write_recordings(path, recs, controller.gain_names())
    back = read_recordings(path, 5, 2, controller.gain_names())
    assert len(back) == 2
    for a, b in zip(recs, back):
        torch.testing.assert_close(a.states, b.states, check_dtype=False)
        torch.testing.assert_close(a.time, b.time, check_dtype=False)
        torch.testing.assert_close(a.gains, b.gains, check_dtype=False)
        assert set(a.reference) == set(b.reference)
        for key in a.reference:  # shapes too: the Dubins car's dv and domega are one number a sample, (N,)
            torch.testing.assert_close(a.reference[key], b.reference[key], check_dtype=False)
    tuned = tune_from_recordings(back, model, controller, loss, _lm(controller)).gains
    controller.set_gains_vector(recs[0].gains)
    assert torch.equal(tuned, tune_from_recordings(recs, model, controller, loss, _lm(controller)).gains)
    controller.set_gains_vector(recs[0].gains)


def test_a_reference_entry_in_both_column_forms_is_refused(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    assert "ref.dv" in rows[0] and "ref.dv[0]" not in rows[0]
    col = rows[0].index("ref.dv")
    _rewrite(path, [rows[0] + ["ref.dv[0]"]] + [r + [r[col]] for r in rows[1:]])
    with pytest.raises(RecordingError, match=r"column 'ref.dv' and columns 'ref.dv\[j\]'"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_one_step_per_experiment_matches_sensitivities(logged):
    model, controller, loss, traj, recs = logged
    sens = propagate_sensitivities(model, controller, traj.states, traj.reference, traj.times, loss)
    lr = 0.5
    result = tune_from_recordings(recs, model, controller, loss, _sgd(controller, lr))
    theta0 = recs[0].gains
    # both experiments were run at theta0: the steps add up, each with the gradient at theta0
    torch.testing.assert_close(result.gains, (theta0 - 2 * lr * sens.grad[0]).clamp_min(0.1))
    assert len(result.steps) == 2 and result.steps[0]["max_control_mismatch"] < 1e-9
    assert result.steps[0]["loss"] == pytest.approx(float(sens.loss[0]))
    controller.set_gains_vector(theta0)


def test_lm_step_lowers_the_true_loss(logged):
    model, controller, loss, traj, recs = logged
    theta0 = controller.gains_vector()
    result = tune_from_recordings(recs[:1], model, controller, loss, _lm(controller))
    after = rollout(ODEPlant(model), controller, traj.reference, traj.states[0, 0], traj.times)
    sens = propagate_sensitivities(model, controller, after.states, after.reference, after.times, loss)
    assert float(sens.loss[0]) < result.steps[0]["loss"]
    controller.set_gains_vector(theta0)


def _csv(tmp_path, logged):
    model, controller, loss, traj, recs = logged
    path = tmp_path / "log.csv"
    write_recordings(path, recs, controller.gain_names())
    with open(path) as handle:
        rows = list(csv.reader(handle))
    return path, rows


def _rewrite(path, rows):
    with open(path, "w", newline="") as handle:
        csv.writer(handle).writerows(rows)


def test_missing_column_is_named(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    col = rows[0].index("x[3]")
    _rewrite(path, [r[:col] + r[col + 1 :] for r in rows])
    with pytest.raises(RecordingError, match=r"missing column 'x\[3\]'"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_nan_names_column_and_row(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    rows[7][rows[0].index("u[1]")] = "nan"
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=r"column 'u\[1\]', row 7 "):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_time_not_increasing_names_row(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    rows[12][1] = rows[11][1]
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=r"column 't', row 12: .* does not increase"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_wrong_shape_and_ragged_rows(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    with pytest.raises(RecordingError, match=r"column 'x\[4\]': wrong shape"):
        read_recordings(path, 4, 2, logged[1].gain_names())
    rows[3] = rows[3][:-1]
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=r"row 3 \(line 4\): .* fields"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_gains_must_be_constant_and_known(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    rows[5][rows[0].index("gain.k_v")] = "7.0"
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=r"column 'gain.k_v', row 5"):
        read_recordings(path, 5, 2, logged[1].gain_names())
    with pytest.raises(RecordingError, match=r"missing column 'gain.k_z'"):
        read_recordings(path, 5, 2, ["k_p", "k_z"])


def test_npz_errors(tmp_path, logged):
    model, controller, loss, traj, recs = logged
    path = tmp_path / "log.npz"
    write_recordings(path, recs, controller.gain_names())
    data = dict(np.load(path))
    data["states"] = data["states"].copy()
    data["states"][1, 9, 2] = np.nan
    np.savez(path, **data)
    with pytest.raises(RecordingError, match=r"array 'states', experiment 1, row 9, column \(2,\): NaN"):
        read_recordings(path, 5, 2, controller.gain_names())
    data.pop("controls")
    np.savez(path, **data)
    with pytest.raises(RecordingError, match="missing array 'controls'"):
        read_recordings(path, 5, 2, controller.gain_names())


def _cli():
    import importlib.util

    spec = importlib.util.spec_from_file_location("tune_from_log", ROOT / "scripts" / "tune_from_log.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def test_cli_writes_gains_and_nothing_on_bad_input(tmp_path, logged, capsys):
    model, controller, loss, traj, recs = logged
    main = _cli()
    log = tmp_path / "log.npz"
    write_recordings(log, recs, controller.gain_names())
    out = tmp_path / "gains.json"
    args = ["--experiment", "dubins_circle", "--method", "gd", "--lr", "0.5", "experiment.duration=1.0"]
    assert main([str(log), "--out", str(out), *args]) == 0
    payload = json.loads(out.read_text())
    assert set(payload["gains"]) == {"k_p", "k_v", "k_psi", "k_omega"} and len(payload["steps"]) == 2
    bad_csv = tmp_path / "bad.csv"
    write_recordings(bad_csv, recs, controller.gain_names())
    text = bad_csv.read_text().splitlines()
    fields = text[4].split(",")
    fields[2] = "nan"
    text[4] = ",".join(fields)
    bad_csv.write_text("\n".join(text) + "\n")
    never = tmp_path / "never.json"
    assert main([str(bad_csv), "--out", str(never), *args]) == 2
    assert "column 'x[0]', row 4" in capsys.readouterr().err
    assert not never.exists()


# -- the real optimizers --------------------------------------------------------------------------------


def test_gn_and_lm_steps_are_the_optimizers_formulas(logged):
    """GN: Δ = −½ G⁺ g; LM: Δ = −½ (G + μI)⁻¹ g, from the first experiment's gains (both at θ0)."""
    model, controller, loss, traj, recs = logged
    theta0 = recs[0].gains.double()
    sens = propagate_sensitivities(model, controller, traj.states, traj.reference, traj.times, loss)
    g, G = sens.grad[0], sens.gram[0]
    lower, upper = controller.bounds()
    paper_gn = GaussNewton(controller.gain_param_groups(), safeguard=False)  # the full step, as the formula says
    gn = tune_from_recordings(recs[:1], model, controller, loss, paper_gn)
    expected = torch.minimum(torch.maximum(theta0 - 0.5 * torch.linalg.pinv(G) @ g, lower), upper)
    torch.testing.assert_close(gn.gains, expected, rtol=1e-9, atol=1e-12)
    controller.set_gains_vector(theta0)
    lm = tune_from_recordings(recs[:1], model, controller, loss, _lm(controller, damping=5.0))
    step = -0.5 * torch.linalg.solve(G + 5.0 * torch.eye(G.shape[0], dtype=G.dtype), g)
    torch.testing.assert_close(
        lm.gains, torch.minimum(torch.maximum(theta0 + step, lower), upper), rtol=1e-9, atol=1e-12
    )
    assert lm.steps[0]["step_norm"] == pytest.approx(float((lm.gains - theta0).norm()))
    controller.set_gains_vector(theta0)


def test_momentum_carries_over_between_experiments(logged):
    """SGD with momentum μ: v₁ = g, v₂ = μ v₁ + g (both experiments ran at θ0)."""
    model, controller, loss, traj, recs = logged
    theta0 = recs[0].gains.double()
    g = propagate_sensitivities(model, controller, traj.states, traj.reference, traj.times, loss).grad[0]
    lr, mu = 0.05, 0.5
    result = tune_from_recordings(recs, model, controller, loss, _sgd(controller, lr, momentum=mu))
    lower, _ = controller.bounds()
    first = torch.maximum(theta0 - lr * g, lower)
    torch.testing.assert_close(result.gains, torch.maximum(first - lr * (mu * g + g), lower))
    controller.set_gains_vector(theta0)


def test_an_optimizer_that_simulates_its_trials_is_refused(logged):
    model, controller, loss, traj, recs = logged
    for optimizer in (
        LineSearch(controller.gain_param_groups(), safeguard=True),
        AdaptiveLevenbergMarquardt(controller.gain_param_groups()),
    ):
        with pytest.raises(ValueError, match=f"{type(optimizer).__name__} tests each step by simulating"):
            tune_from_recordings(recs, model, controller, loss, optimizer)
    other = torch.nn.Parameter(torch.zeros(2))
    with pytest.raises(ValueError, match="not one of the controller's gains"):
        tune_from_recordings(recs, model, controller, loss, torch.optim.SGD([other], lr=0.1))


@pytest.mark.parametrize("lr", [float("nan"), float("inf"), 1e308])
def test_a_non_finite_step_stops_tuning_and_restores_the_gains(logged, lr):
    model, controller, loss, traj, recs = logged
    before = controller.gains_vector()
    with pytest.raises(LogTuningError, match=r"experiment 0: SGD's step gave non-finite gains \['k_p'"):
        tune_from_recordings(recs, model, controller, loss, _sgd(controller, lr))
    assert torch.equal(controller.gains_vector(), before)


def test_write_gains_never_writes_non_finite_gains(tmp_path, logged):
    model, controller, loss, traj, recs = logged
    result = tune_from_recordings(recs[:1], model, controller, loss, _lm(controller))
    result.gains = result.gains.clone()
    result.gains[1] = float("nan")
    out = tmp_path / "gains.json"
    with pytest.raises(LogTuningError, match=r"are not finite \(or beyond 1.34e\+154\); nothing was written"):
        write_gains(out, result, controller)
    assert list(tmp_path.iterdir()) == []
    controller.set_gains_vector(recs[0].gains)


def test_the_gains_file_is_strict_json_with_the_usual_mode(tmp_path, logged):
    """Non-finite extras become strings (never bare NaN tokens); mode 0666 & ~umask like any output."""
    import os

    model, controller, loss, traj, recs = logged
    result = tune_from_recordings(recs[:1], model, controller, loss, _lm(controller))
    out = tmp_path / "gains.json"
    write_gains(out, result, controller, extra={"note": float("inf")})
    text = out.read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))["note"] == "inf"
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask
    reference = tmp_path / "plain.txt"
    reference.write_text("x")
    assert out.stat().st_mode & 0o777 == reference.stat().st_mode & 0o777
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gains.json", "plain.txt"]  # no temporary left
    controller.set_gains_vector(recs[0].gains)


def test_out_that_is_a_directory_or_unwritable_is_refused_and_leaves_nothing(tmp_path, logged):
    model, controller, loss, traj, recs = logged
    result = tune_from_recordings(recs[:1], model, controller, loss, _lm(controller))
    folder = tmp_path / "a_folder"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match="is a directory"):
        write_gains(folder, result, controller)
    assert list(folder.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["a_folder"]
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(OSError, match="cannot write there"):
        check_output_path(blocker / "gains.json")
    controller.set_gains_vector(recs[0].gains)


# -- more validation ------------------------------------------------------------------------------------


def test_a_huge_control_is_refused_naming_column_and_row(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    rows[6][rows[0].index("u[0]")] = "1e308"
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=r"column 'u\[0\]', row 6 \(line 7\): 1e\+308 is too large"):
        read_recordings(path, 5, 2, logged[1].gain_names())


@pytest.mark.parametrize("column", ["x[1]", "ref.state[0]", "gain.k_p"])
def test_a_huge_state_reference_or_gain_is_refused_naming_column_and_row(tmp_path, logged, column):
    path, rows = _csv(tmp_path, logged)
    col = rows[0].index(column)
    for r in range(1, len(rows)) if column.startswith("gain") else [3]:
        rows[r][col] = "1e300"
    _rewrite(path, rows)
    with pytest.raises(RecordingError, match=rf"column '{re.escape(column)}', row [13] \(line [24]\): .*too large"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_a_state_where_the_run_blew_up_is_named_when_tuning(tmp_path, logged):
    model, controller, loss, traj, recs = logged
    path, rows = _csv(tmp_path, logged)
    rows[105][rows[0].index("x[0]")] = "3e9"  # experiment 1, its sample 3
    _rewrite(path, rows)
    back = read_recordings(path, 5, 2, controller.gain_names())
    with pytest.raises(RecordingError, match=r"experiment 1, sample 3 \(row 105, line 106\): column 'x\[0\]'"):
        tune_from_recordings(back, model, controller, loss, _lm(controller))


def test_an_overflowing_loss_is_named_when_tuning(tmp_path, logged):
    """Each squared error is finite, their sum is not: the sample where the sum overflows is named."""
    model, controller, loss, traj, recs = logged
    rec = recs[0]
    states = rec.states.clone()
    states[:, 0] = 1e7
    reference = dict(rec.reference)
    reference["state"] = reference["state"].clone()
    reference["state"][:, 0] = 1e7 - 1e154
    big = Recording(rec.time, states, rec.controls, reference, rec.gains, name="0")
    with pytest.raises(RecordingError, match=r"experiment 0, sample 1: the loss summed up to this sample"):
        tune_from_recordings([big], model, controller, loss, _lm(controller))


def test_header_only_and_binary_csv(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    _rewrite(path, rows[:1])
    with pytest.raises(RecordingError, match="only a header row, no data rows"):
        read_recordings(path, 5, 2, logged[1].gain_names())
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(RecordingError, match=r"not a text CSV file \(byte 0 is a NUL byte\)"):
        read_recordings(path, 5, 2, logged[1].gain_names())
    path.write_bytes(b"experiment,t\n\xff\xfe,1\n")
    with pytest.raises(RecordingError, match=r"not a text CSV file \(byte 13 is not UTF-8 text\)"):
        read_recordings(path, 5, 2, logged[1].gain_names())


def test_binary_npz_says_it_is_not_an_npz(tmp_path, logged):
    path = tmp_path / "log.npz"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(RecordingError, match="not a valid NPZ file") as error:
        read_recordings(path, 5, 2, logged[1].gain_names())
    assert "pickle" not in str(error.value)
    path.write_bytes(b"PK\x03\x04" + bytes(200))  # a zip signature, then garbage
    with pytest.raises(RecordingError, match="not a valid NPZ file") as error:
        read_recordings(path, 5, 2, logged[1].gain_names())
    assert "pickle" not in str(error.value)
    np.savez(path, states=np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(RecordingError, match="array 'states' holds Python objects") as error:
        read_recordings(path, 5, 2, logged[1].gain_names())
    assert "allow_pickle" not in str(error.value)


def test_unknown_columns_and_arrays_are_named_in_a_warning(tmp_path, logged):
    path, rows = _csv(tmp_path, logged)
    _rewrite(path, [rows[0] + ["battery", "gain.k_z"]] + [r + ["1", "2"] for r in rows[1:]])
    with pytest.warns(RecordingWarning, match="ignoring 2 column.*: battery, gain.k_z"):
        assert len(read_recordings(path, 5, 2, logged[1].gain_names())) == 2
    npz = tmp_path / "log.npz"
    write_recordings(npz, logged[4], logged[1].gain_names())
    np.savez(npz, **dict(np.load(npz)), voltage=np.ones(3))
    with pytest.warns(RecordingWarning, match="ignoring 1 array.*: voltage"):
        read_recordings(npz, 5, 2, logged[1].gain_names())


# -- the script, as a user runs it ------------------------------------------------------------------------


def _script(*args, cwd):
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}  # this checkout's package
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "tune_from_log.py"), *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def _one_line_error(returncode, stderr, *fragments):
    assert returncode == 2, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


BASE = ["--experiment", "dubins_circle", "--optimizer", "gd", "--", "experiment.duration=1.0"]


def test_script_exit_codes_as_a_subprocess(tmp_path, logged):
    """The script as a user runs it: 0 and strict JSON on good input; 2, one line, nothing written otherwise."""
    model, controller, loss, traj, recs = logged
    log = tmp_path / "log.npz"
    write_recordings(log, recs, controller.gain_names())
    out = tmp_path / "gains.json"
    good = _script(log, "--out", out, "--lr", "0.5", *BASE, cwd=tmp_path)
    assert good.returncode == 0, good.stderr
    assert json.loads(out.read_text())["optimizer"]["lr"] == 0.5
    out.unlink()
    header_only = tmp_path / "header.csv"
    header_only.write_text("experiment,t,x[0]\n")
    folder = tmp_path / "folder"
    folder.mkdir()
    for args, fragment in [
        (["--lr", "nan"], "--lr: nan is not a finite number"),
        (["--out", folder], "is a directory"),
    ]:
        run = _script(log, "--out", out, *args, *BASE, cwd=tmp_path)
        _one_line_error(run.returncode, run.stderr, fragment)
    run = _script(header_only, "--out", out, *BASE, cwd=tmp_path)
    _one_line_error(run.returncode, run.stderr, "only a header row")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "header.csv", "log.npz"]
    assert list(folder.iterdir()) == []


def test_script_one_line_errors(tmp_path, logged, capsys):
    """Every refused input: exit status 2, one line on stderr, no gains file, no temporary file."""
    model, controller, loss, traj, recs = logged
    main = _cli()
    log = tmp_path / "log.npz"
    write_recordings(log, recs, controller.gain_names())
    binary = tmp_path / "binary.csv"
    binary.write_bytes(bytes(range(256)))
    garbage_npz = tmp_path / "garbage.npz"
    garbage_npz.write_bytes(bytes(range(256)))
    folder = tmp_path / "folder"
    folder.mkdir()
    never = tmp_path / "never.json"
    ls = ["--experiment", "dubins_circle", "--optimizer", "ls", "--", "experiment.duration=1.0"]
    cases = [
        ([log, "--out", never, "--lr", "inf", *BASE], ["--lr: inf is not a finite number"]),
        ([log, "--out", never, "--lr", "1e308", *BASE], ["non-finite gains"]),
        ([binary, "--out", never, *BASE], ["not a text CSV file"]),
        ([garbage_npz, "--out", never, *BASE], ["not a valid NPZ file"]),
        ([log, "--out", never, "--experiment", "nope"], ["config error", "nope"]),
        ([log, "--out", never, *BASE, "experiment.nosuchkey=1"], ["config error", "nosuchkey"]),
        ([log, "--out", never, *BASE, "experiment.dt=="], ["config error"]),
        ([log, "--out", never, *ls], ["LineSearch tests each step by simulating"]),
        ([log, "--out", never, "--damping", "3", *BASE], ["--damping: optimizer 'gd' has no option 'damping'"]),
        ([log, "--out", folder, *BASE], ["is a directory"]),
        ([log, "--out", binary / "gains.json", *BASE], ["cannot write there"]),
    ]
    if _unwritable("/sys"):  # a read-only location (root may write anywhere else)
        cases.append(([log, "--out", "/sys/gains.json", *BASE], ["cannot write there"]))
    for args, fragments in cases:
        code = main([str(a) for a in args])
        _one_line_error(code, capsys.readouterr().err, *fragments)
        assert not never.exists() and list(folder.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["binary.csv", "folder", "garbage.npz", "log.npz"]
    controller.set_gains_vector(recs[0].gains)


def test_script_warns_about_unknown_columns_on_one_line(tmp_path, logged, capsys):
    model, controller, loss, traj, recs = logged
    path, rows = _csv(tmp_path, logged)
    _rewrite(path, [rows[0] + ["battery"]] + [r + ["1"] for r in rows[1:]])
    assert _cli()([str(path), "--out", str(tmp_path / "g.json"), *BASE]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warning: log.csv: ignoring 1 column(s) the log format does not know: battery"]


def _unwritable(folder: str) -> bool:
    import os

    if not os.path.isdir(folder):
        return False
    try:
        probe = os.path.join(folder, f".difftune_probe_{os.getpid()}")
        open(probe, "x").close()
        os.unlink(probe)
    except OSError:
        return True
    return False
