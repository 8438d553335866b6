"""The open log format: exact round trip, resampling of asynchronous logs, validation."""

import json
from pathlib import Path

import numpy as np
import pytest

from jaxfuse import schema
from jaxfuse.io.logformat import GNSS_COLUMNS, read_drive, write_drive

NUM_EPOCHS, R = 6, 10


def _drive(seed: int = 0) -> schema.Drive:
    """A small synthetic drive with every kind of absent value the schema allows."""
    rng = np.random.default_rng(seed)
    t, n = NUM_EPOCHS * R, NUM_EPOCHS
    f32 = np.float32
    imu = rng.normal(size=(t, 6)).astype(f32)
    imu[:, 2] += 9.81
    chassis = rng.uniform(0.0, 20.0, (t, 10)).astype(f32)
    chassis[:, schema.CHASSIS_STEERING] = rng.uniform(-0.5, 0.5, t)
    chassis[:, schema.CHASSIS_STATIONARY] = 0.0
    chassis[:, schema.CHASSIS_YAW_RATE] = imu[:, schema.IMU_GZ]
    z = np.column_stack(
        [rng.normal(0, 50, (n, 2)), rng.uniform(0, 20, n), rng.uniform(-3, 3, n)]
    ).astype(f32)
    z[1, 3] = np.nan  # heading not measured
    std = rng.uniform(0.1, 3.0, (n, 4)).astype(f32)
    std[:, 3] = np.nan
    gnss = schema.GnssEpochs(
        z=z,
        std=std,
        num_satellites=rng.integers(0, 20, n).astype(f32),
        dop=np.where(np.arange(n) == 2, np.nan, rng.uniform(0.5, 3, n)).astype(f32),
        solution_type=rng.integers(-1, 5, n).astype(np.int32),
        available=np.arange(n) != 3,
    )
    truth = np.column_stack(
        [rng.normal(0, 50, (t, 2)), rng.uniform(0, 20, t), rng.uniform(-np.pi, np.pi, t)]
    ).astype(f32)
    return schema.Drive(
        frames=schema.SensorFrames(imu, chassis, rng.uniform(0.008, 0.012, t).astype(f32)),
        gnss=gnss,
        truth=truth,
        initial_state=truth[0] * f32(0.9),
        environment=rng.integers(-1, 6, n).astype(np.int32),
    )


def _arrays(drive):
    return [*drive.frames, *drive.gnss, drive.truth, drive.initial_state, drive.environment]


@pytest.mark.parametrize("t_initial", [0.0, 46408.5475])
def test_written_drive_reads_back_identically(tmp_path, t_initial):
    drive = _drive()
    write_drive(
        drive,
        tmp_path,
        origin={"lat_deg": 37.7, "lon_deg": -122.5, "alt_m": 30.0},
        t_initial=t_initial,
    )
    back = read_drive(tmp_path)
    for a, b in zip(_arrays(drive), _arrays(back), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert json.loads((tmp_path / "meta.json").read_text())["origin"]["lat_deg"] == 37.7


def _write_csv(path: Path, columns, rows):
    np.savetxt(
        path, np.asarray(rows), fmt="%.17g", delimiter=",", header=",".join(columns), comments=""
    )


def _asynchronous_log(folder: Path) -> None:
    """Streams at their own rates and offsets, linear in time so interpolation is exact."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"format": "jaxfuse-log", "version": 1, "origin": None}
    (folder / "meta.json").write_text(json.dumps(meta))
    t_imu = np.arange(-0.497, 3.0, 0.0096)  # ~104 Hz
    imu = np.column_stack([t_imu, 0.1 * t_imu, 0 * t_imu, 9.8 + 0 * t_imu] + [0.01 * t_imu] * 3)
    _write_csv(folder / "imu.csv", ("t", *schema.IMU_CHANNELS), imu)
    t_can = np.arange(-0.499, 3.0, 0.0113)
    chassis = np.column_stack([t_can] + [5.0 + t_can] * 5 + [0 * t_can] * 4 + [np.nan * t_can])
    _write_csv(folder / "chassis.csv", ("t", *schema.CHASSIS_CHANNELS), chassis)
    # 5 Hz fixes with one missing (t = 1.4) and 2 ms of jitter.
    t_fix = np.array([0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.6, 1.8, 2.0, 2.2, 2.4, 2.6, 2.8])
    t_fix = t_fix + np.resize([0.002, -0.002], t_fix.size)
    gnss_columns = GNSS_COLUMNS
    nan = np.full_like(t_fix, np.nan)
    _write_csv(
        folder / "gnss.csv",
        gnss_columns,
        np.column_stack(
            [
                t_fix,
                2 * t_fix,
                -t_fix,
                5 + t_fix,
                0 * t_fix,
                nan,
                nan,
                nan,
                nan,
                12 + 0 * t_fix,
                nan,
                1 + 0 * t_fix,
            ]
        ),
    )
    t_truth = np.arange(-0.5, 3.0, 0.05)
    _write_csv(
        folder / "truth.csv",
        ("t", "x", "y", "v", "psi"),
        np.column_stack([t_truth, 2 * t_truth, -t_truth, 5 + t_truth, 0.1 * t_truth]),
    )


def test_asynchronous_log_is_resampled_onto_the_grid(tmp_path):
    _asynchronous_log(tmp_path)
    with pytest.warns(schema.InputWarning, match="yaw_rate absent; derived"):
        drive = read_drive(tmp_path)  # the log has no yaw_rate channel
    assert schema.predictions_per_update(drive) == 20  # 5 Hz GNSS on a 100 Hz grid
    g = drive.gnss
    np.testing.assert_array_equal(g.available, np.arange(g.available.size) != 6)
    np.testing.assert_array_equal(np.isnan(g.z[:, 0]), ~g.available)
    steps = np.cumsum(drive.frames.dt.astype(np.float64))
    times = steps + (0.202 - steps[19])  # epoch 0 sits at the first fix's time
    epoch_t = times[19::20]
    ok = g.available
    # Epochs sit at their own (jittered) times: the fix's x = 2 t matches the grid time.
    np.testing.assert_allclose(g.z[ok, 0], 2 * epoch_t[ok], atol=1e-5)
    np.testing.assert_allclose(drive.frames.imu[:, 0], 0.1 * times, atol=1e-5)
    np.testing.assert_allclose(drive.frames.chassis[:, 0], 5 + times, atol=1e-5)
    np.testing.assert_array_equal(drive.frames.chassis[:, schema.CHASSIS_YAW_RATE],
                                  drive.frames.imu[:, schema.IMU_GZ])
    np.testing.assert_allclose(drive.truth[:, 3], 0.1 * times, atol=1e-5)
    np.testing.assert_allclose(
        drive.initial_state[0], 2 * (times[0] - drive.frames.dt[0]), atol=1e-5
    )
    np.testing.assert_allclose(drive.frames.dt, 0.01, atol=3e-4)
    assert np.all(g.solution_type[ok] == schema.SolutionType.SINGLE)
    assert g.solution_type[6] == schema.SolutionType.UNKNOWN
    assert np.all(drive.environment == schema.Environment.UNKNOWN)


def _edit(folder: Path, name: str, column: str, row: int, value: str) -> None:
    lines = (folder / name).read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(column)] = value
    lines[row] = ",".join(cells)
    (folder / name).write_text("\n".join(lines) + "\n")


def _drop_column(folder: Path, name: str, column: str) -> None:
    lines = [line.split(",") for line in (folder / name).read_text().splitlines()]
    i = lines[0].index(column)
    (folder / name).write_text("\n".join(",".join(c[:i] + c[i + 1 :]) for c in lines) + "\n")


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (
            lambda f: _drop_column(f, "chassis.csv", "wheel_fl"),
            r"chassis.csv: missing column\(s\) wheel_fl",
        ),
        (
            lambda f: _edit(f, "imu.csv", "t", 5, "0.001"),
            r"imu.csv: column t: expected strictly increasing.*row 5",
        ),
        (
            lambda f: _edit(f, "gnss.csv", "t", 3, _cell(f, "gnss.csv", "t", 2)),
            r"gnss.csv: column t: expected strictly increasing.*row 3",
        ),
        (lambda f: _edit(f, "truth.csv", "x", 2, "inf"), r"truth.csv: column x: expected finite"),
        (
            lambda f: _edit(f, "chassis.csv", "speed", 7, "120"),
            r"chassis.csv: column speed: expected \|value\| <= 100 m/s, got 120.* km/h",
        ),
        (
            lambda f: _edit(f, "gnss.csv", "psi", 1, "90"),
            r"gnss.csv: column psi: expected \|value\| <= 6.283 rad, got 90.*degrees",
        ),
        (
            lambda f: _edit(f, "imu.csv", "gx", 1, "30"),
            r"imu.csv: column gx: .*rad/s, got 30.*deg/s",
        ),
        (
            lambda f: _edit(f, "imu.csv", "az", 1, "9810"),
            r"imu.csv: column az: expected \|value\| <= 100 m/s\^2",
        ),
        (
            lambda f: _edit(f, "gnss.csv", "solution_type", 1, "7"),
            r"gnss.csv: column solution_type: expected one of",
        ),
        (lambda f: _edit(f, "gnss.csv", "dop", 1, "-1"), r"gnss.csv: column dop: expected >= 0"),
        (lambda f: _edit(f, "chassis.csv", "t", 2, "abc"), r"chassis.csv: not a table of numbers"),
        (
            lambda f: (f / "meta.json").write_text('{"format": "jaxfuse-log", "version": 9}'),
            r"meta.json: expected format 'jaxfuse-log' version 1",
        ),
    ],
    ids=[
        "missing-column",
        "non-monotonic",
        "duplicate-time",
        "inf",
        "speed-kmh",
        "psi-degrees",
        "gyro-degs",
        "accel",
        "solution-type",
        "negative-dop",
        "not-numbers",
        "version",
    ],
)
def test_validation_errors_name_file_column_and_row(tmp_path, corrupt, message):
    write_drive(_drive(), tmp_path)
    corrupt(tmp_path)
    with pytest.raises(ValueError, match=message):
        read_drive(tmp_path)


def test_nan_imu_samples_are_interpolated_and_counted(tmp_path):
    drive = _drive()
    write_drive(drive, tmp_path)
    for row in (4, 5):
        _edit(tmp_path, "imu.csv", "gz", row, "nan")
    with pytest.warns(schema.InputWarning, match=r"imu.csv: NaN samples interpolated .* gz \(2\)"):
        back = read_drive(tmp_path)
    gz = back.frames.imu[:, schema.IMU_GZ]
    t = np.cumsum(drive.frames.dt.astype(np.float64))
    expected = np.interp(t[3:5], t[[2, 5]], drive.frames.imu[[2, 5], schema.IMU_GZ])
    np.testing.assert_allclose(gz[3:5], expected, rtol=1e-5)
    np.testing.assert_array_equal(np.delete(gz, [3, 4]), np.delete(drive.frames.imu[:, 5], [3, 4]))


def test_an_available_fix_without_position_becomes_a_missing_epoch(tmp_path):
    write_drive(_drive(), tmp_path)
    _edit(tmp_path, "gnss.csv", "x", 1, "nan")
    with pytest.warns(schema.InputWarning, match="treated as missing epochs"):
        back = read_drive(tmp_path)
    assert not back.gnss.available[0] and back.gnss.available[1]


def test_absent_chassis_channels_are_derived_and_a_missing_speed_refused(tmp_path):
    write_drive(_drive(), tmp_path)
    rows = len((tmp_path / "chassis.csv").read_text().splitlines())
    for row in range(1, rows):
        for column in ("yaw_rate", "stationary"):
            _edit(tmp_path, "chassis.csv", column, row, "nan")
    with pytest.warns(schema.InputWarning, match="stationary, yaw_rate absent; derived"):
        back = read_drive(tmp_path)
    chassis = back.frames.chassis
    np.testing.assert_array_equal(chassis[:, schema.CHASSIS_YAW_RATE], back.frames.imu[:, 5])
    np.testing.assert_array_equal(chassis[:, schema.CHASSIS_STATIONARY],
                                  np.abs(chassis[:, 0]) < 0.1)
    for row in range(1, rows):
        for column in ("speed", "wheel_fl"):
            _edit(tmp_path, "chassis.csv", column, row, "nan")
    with pytest.raises(ValueError, match="column speed: expected the speed or all four wheel"):
        read_drive(tmp_path)


def _cell(folder: Path, name: str, column: str, row: int) -> str:
    lines = (folder / name).read_text().splitlines()
    return lines[row].split(",")[lines[0].split(",").index(column)]


@pytest.mark.parametrize("name", ["meta.json", "imu.csv", "chassis.csv", "gnss.csv"])
def test_missing_file_is_named(tmp_path, name):
    write_drive(_drive(), tmp_path)
    (tmp_path / name).unlink()
    with pytest.raises(FileNotFoundError, match=name):
        read_drive(tmp_path)


def test_truth_is_optional(tmp_path):
    drive = _drive()
    write_drive(drive, tmp_path)
    (tmp_path / "truth.csv").unlink()
    back = read_drive(tmp_path)
    assert np.all(np.isnan(back.truth)) and np.all(np.isnan(back.initial_state))
    np.testing.assert_array_equal(back.frames.imu, drive.frames.imu)
