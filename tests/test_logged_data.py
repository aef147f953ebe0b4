import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from difftune_torch.logged_data import (
    Recording,
    RecordingError,
    read_recordings,
    tune_from_recordings,
    write_gains,
    write_recordings,
)
from difftune_torch.rollout import ODEPlant, rollout
from difftune_torch.sensitivity import propagate_sensitivities
from tests.dubins_setup import dubins_problem

ROOT = Path(__file__).resolve().parents[1]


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
    tuned = tune_from_recordings(back, model, controller, loss, "lm", damping=0.01).gains
    controller.set_gains_vector(recs[0].gains)
    assert torch.equal(tuned, tune_from_recordings(recs, model, controller, loss, "lm", damping=0.01).gains)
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
    result = tune_from_recordings(recs, model, controller, loss, "gd", lr=lr)
    theta0 = recs[0].gains
    # both experiments were run at theta0: the steps add up, each with the gradient at theta0
    torch.testing.assert_close(result.gains, (theta0 - 2 * lr * sens.grad[0]).clamp_min(0.1))
    assert len(result.steps) == 2 and result.steps[0]["max_control_mismatch"] < 1e-9
    assert result.steps[0]["loss"] == pytest.approx(float(sens.loss[0]))
    controller.set_gains_vector(theta0)


def test_lm_step_lowers_the_true_loss(logged):
    model, controller, loss, traj, recs = logged
    theta0 = controller.gains_vector()
    result = tune_from_recordings(recs[:1], model, controller, loss, "lm", damping=0.01)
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
    _rewrite(path, [r[:col] + r[col + 1:] for r in rows])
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
