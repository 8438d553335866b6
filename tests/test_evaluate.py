"""Evaluation: the report's shape, and the whole main job end to end on tiny data."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxfuse import evaluate, metrics

REPO = Path(__file__).resolve().parents[1]


def _metrics(position, heading):
    return metrics.Metrics(position, 0.1, heading, 0.5, 2.0, 3.0, 0.4, 0.3, 100, {})


def test_metrics_json_has_units_and_null_heading():
    row = evaluate.metrics_dict(_metrics(1.0, None))
    assert row["position_rmse_m"] == 1.0
    assert row["heading_rmse_rad"] is None
    assert {"speed_rmse_mps", "position_p95_m", "lateral_rmse_m"} <= row.keys()


def test_table_places_each_method_in_paper_order_with_a_dash_for_no_heading():
    env = {"open_sky": _metrics(0.2, 0.01)}
    per_set = {
        key: _metrics(float(i), None if key == "agrobot" else 0.01)._replace(per_environment=env)
        for i, key in enumerate(evaluate.METHOD_LABELS)
    }
    table = evaluate.format_report({"test": per_set, "trip": per_set})
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    labels = list(evaluate.METHOD_LABELS.values())
    assert [r.split(" | ")[0][2:] for r in rows[1 : 1 + len(labels)]] == labels
    agrobot = next(r for r in rows if r.startswith("| Agrobot"))
    assert agrobot.count("—") == 2  # heading on both sets


def test_per_receiver_table_marks_the_held_out_profile():
    per = {"rtk": {"gnss": _metrics(1.0, 0.1)}, "new": {"gnss": _metrics(2.0, None)}}
    table = evaluate.format_groups(per, "test: per receiver", held_out="new")
    assert "new (zero-shot)" in table and "rtk |" in table
    assert "| GNSS | 1.000 / 0.100 / 0.100 | 2.000 / 0.100 / — |" in table


@pytest.mark.parametrize("r, factor", [(10, 2), (100, 5)])
def test_a_drive_is_read_at_the_models_rate(tmp_path, r, factor):
    """A 10 Hz log comes out with every other fix, a 1 Hz log with four empty cycles
    between its fixes: R = 20 either way, the frames as written."""
    from configs import tiny
    from conftest import synthetic_drive
    from jaxfuse import io, schema

    drive = synthetic_drive(num_cycles=10 if r == 10 else 4, r=r, seed=3)
    folder = io.write_drive(drive, tmp_path / "log")
    read = evaluate.read_drive_at_model_rate(tiny.get_config(), folder)
    assert schema.predictions_per_update(read) == 20
    np.testing.assert_allclose(read.frames.imu, drive.frames.imu, rtol=1e-6)
    gnss_z = np.asarray(read.gnss.z)
    if r < 20:
        np.testing.assert_allclose(gnss_z, np.asarray(drive.gnss.z)[factor - 1::factor],
                                   rtol=1e-6)
    else:
        np.testing.assert_allclose(gnss_z[factor - 1::factor], drive.gnss.z, rtol=1e-6)
        assert not np.asarray(read.gnss.available).reshape(-1, factor)[:, :-1].any()


@pytest.mark.parametrize("r, dt_scale, keep_every, cycles_per_fix", [
    (25, 1.0, 1, 1),  # 4 Hz: each fix ends a 0.25 s cycle
    (50, 1.0, 1, 2),  # 2 Hz: two 0.25 s cycles per fix
    (25, 0.5, 2, 1),  # 8 Hz at 200 Hz: every other fix ends a 0.25 s cycle
])
def test_a_drive_at_any_gnss_rate_gets_the_models_r_with_epochs_at_its_fixes(
        tmp_path, r, dt_scale, keep_every, cycles_per_fix):
    """A receiver at a rate the model's 5 Hz is no whole multiple or fraction of: R = 20
    steps per cycle of 0.25 s (dt 12.5 ms), fixes read at their own times, as written."""
    from configs import tiny
    from conftest import synthetic_drive
    from jaxfuse import io, schema

    drive = synthetic_drive(num_cycles=16, r=r, seed=4)
    drive = drive._replace(frames=drive.frames._replace(dt=drive.frames.dt * dt_scale))
    folder = io.write_drive(drive, tmp_path / "log")
    read = evaluate.read_drive_at_model_rate(tiny.get_config(), folder)
    assert schema.predictions_per_update(read) == 20
    np.testing.assert_allclose(np.median(read.frames.dt), 0.0125, rtol=1e-4)
    written_times = io.read_log(folder).info.epoch_times  # on its own grid, as written
    times = io.read_log(folder, (20, 0.2)).info.epoch_times
    at_fix = np.isin(np.round(times, 6), np.round(written_times, 6))
    fix_epochs = np.flatnonzero(at_fix)
    assert np.all(np.diff(fix_epochs) == cycles_per_fix)  # m - 1 empty cycles between
    assert not np.asarray(read.gnss.available)[~at_fix].any()
    rows = np.searchsorted(np.round(written_times, 6), np.round(times[at_fix], 6))
    assert np.all(np.diff(rows) == keep_every) and rows.size >= 16 // keep_every - 1
    np.testing.assert_allclose(np.asarray(read.gnss.z)[at_fix],
                               np.asarray(drive.gnss.z)[rows], rtol=1e-6)
    yaw_rate = np.asarray(read.frames.imu)[:, 5]  # the written yaw rate is smooth: cos(t)
    assert np.abs(np.diff(yaw_rate)).max() < 5e-3


def test_main_job_trains_evaluates_and_writes_the_report(main_job):
    workdir, stdout = main_job
    report = workdir / "report"
    assert "Table II" in stdout and "Ours @ 5 Hz" in stdout
    data = json.loads((report / "metrics.json").read_text())
    assert set(data) == {"test", "trip", "test_by_receiver", "held_out_receiver"}
    by_receiver = data.pop("test_by_receiver")
    held_out = data.pop("held_out_receiver")
    assert held_out in by_receiver  # the zero-shot profile is tested
    for profile in by_receiver.values():
        assert set(profile) == set(evaluate.METHOD_LABELS)
    assert "zero-shot" in (report / "table.md").read_text()
    for split in data.values():
        assert set(split) == set(evaluate.METHOD_LABELS)
        assert split["agrobot"]["heading_rmse_rad"] is None
        for row in split.values():
            assert row["position_rmse_m"] >= 0 and row["speed_rmse_mps"] >= 0
    assert data["test"]["gnss"]["position_rmse_m"] != data["test"]["ours_5hz"]["position_rmse_m"]
    for name in ("error_distribution.png", "trip.png", "trip_error.png"):
        assert (report / name).stat().st_size > 10_000
    assert (report / "table.md").read_text().count("Ours @") >= 3


def test_comma2k19_report_from_the_trained_checkpoint(main_job, tmp_path):
    from jaxfuse.io import comma2k19

    try:
        segment = comma2k19.default_path()
    except FileNotFoundError as error:
        pytest.skip(f"comma2k19 sample not found ({error}); set JAXFUSE_COMMA2K19")
    workdir, _ = main_job
    out = tmp_path / "comma"
    # XLA's optimised pipeline: Agrobot's compile then runs faster than on the cheaper one
    # (tests/conftest.py), 57 against 74 s for this whole process; none of its shapes are
    # the main job's, so no cached compile is lost.
    result = subprocess.run(
        [sys.executable, "-m", "jaxfuse.evaluate", f"--checkpoint={workdir / 'best'}",
         f"--comma2k19={segment}", f"--out={out}"],  # the model config from the checkpoint
        cwd=REPO, capture_output=True, text=True, timeout=900,
        env={**os.environ, "JAX_DISABLE_MOST_OPTIMIZATIONS": "0"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    data = json.loads((out / "metrics.json").read_text())
    assert set(data) == {"comma2k19", "comma2k19_20s"}
    whole = data["comma2k19"]
    assert whole["gnss"]["frames"] > 5000
    # Held between 5 Hz epochs at highway speed, the fixes are metres off at most frames;
    # the filters, predicting between epochs, are not.
    assert whole["ekf_tuned"]["position_rmse_m"] < whole["gnss"]["position_rmse_m"] < 5.0
    assert all(np.isfinite(row["position_rmse_m"]) for row in whole.values())
    assert (out / "trip.png").stat().st_size > 10_000


def test_a_drive_report_says_what_its_cycles_make_of_the_rates():
    from conftest import synthetic_drive

    drive = synthetic_drive(10)
    drive = drive._replace(frames=drive.frames._replace(dt=drive.frames.dt * 1.25))  # 4 Hz
    note = evaluate.cycle_note(drive)
    assert note.startswith("Drive: cycles of 0.25 s (R = 20 steps)")
    assert "Ours @ 5 Hz every 0.25 s" in note and "Ours @ 1 Hz every 1.25 s" in note


def test_a_drive_without_truth_gets_every_methods_estimates_from_its_first_fix(
        model, params, tmp_path, monkeypatch):
    from conftest import synthetic_drive
    from jaxfuse.baselines import ekf, gnss

    drive = synthetic_drive(31)
    drive = drive._replace(truth=np.full_like(drive.truth, np.nan),
                           initial_state=np.full_like(drive.initial_state, np.nan))
    # Two baselines keep the compiles few; the learned filter runs at its three rates.
    monkeypatch.setattr(evaluate, "baseline_methods", lambda *paths: {
        "gnss": gnss.method(), "ekf_tuned": ekf.tuned_method(ekf.paper_params())})
    offset = (512000.0, 4123000.0)  # a UTM log's, re-centred by the reader: added back
    csv = evaluate.estimate_without_truth(default_config(), model, params, drive, 100.0,
                                          tmp_path, Path("unused"), Path("unused"), offset)
    table = np.genfromtxt(csv, delimiter=",", names=True)
    first = int(np.flatnonzero(drive.gnss.available)[0])
    assert table.size == (31 - first - 1) // 10 * 10
    np.testing.assert_allclose(table["t"], 100.0 + 0.2 * (first + 2 + np.arange(table.size)),
                               rtol=0, atol=1e-6)
    for key in ("ekf_tuned", "ours_5hz", "ours_1hz"):
        assert all(np.isfinite(table[f"{key}_{c}"]).all() for c in "x y v psi".split())
        error = np.hypot(table[f"{key}_x"][0] - offset[0] - drive.gnss.z[first, 0],
                         table[f"{key}_y"][0] - offset[1] - drive.gnss.z[first, 1])
        assert error < 5.0  # one cycle on from the fix it started at, at 8 to 10 m/s
    assert "no truth, so no error is computed" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000


def default_config():
    from configs import default

    return default.get_config()
