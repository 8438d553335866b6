"""The open log format: exact round trip, resampling of asynchronous logs, validation."""

import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import synthetic_drive, turning_drive
from jaxfuse import schema
from jaxfuse.io.logformat import GNSS_COLUMNS, read_drive, read_log, write_drive

NUM_EPOCHS, R = 6, 10


def _drive(seed: int = 0, latency=0.05) -> schema.Drive:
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
        latency=np.broadcast_to(np.asarray(latency, f32), (n,)).copy(),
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


def _asynchronous_log(
    folder: Path, fix_delay: float = 0.0, imu_interval: float = 0.0096, **meta_keys
) -> None:
    """Streams at their own rates and offsets, linear in time so interpolation is exact;
    the fixes describe the car ``fix_delay`` s before their stamps."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"format": "jaxfuse-log", "version": 1, "origin": None, **meta_keys}
    (folder / "meta.json").write_text(json.dumps(meta))
    t_imu = np.arange(-0.497, 3.0, imu_interval)  # ~104 Hz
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
                2 * (t_fix - fix_delay),
                -(t_fix - fix_delay),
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
    _asynchronous_log(tmp_path, gnss_latency_s=0.0)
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
        (
            lambda f: _edit(f, "chassis.csv", "t", 2, "abc"),
            r"chassis.csv: column t: expected a number.*'abc' at data row 2",
        ),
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


@pytest.mark.parametrize(("column", "row"), [("x", 1), ("y", 5)])
def test_an_available_fix_without_position_becomes_a_missing_epoch(tmp_path, column, row):
    write_drive(_drive(), tmp_path)
    _edit(tmp_path, "gnss.csv", column, row, "nan")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        back = read_drive(tmp_path)
    messages = [str(w.message) for w in caught if issubclass(w.category, schema.InputWarning)]
    # One warning, from the reader, naming the file, the column and the data row (the
    # schema's own check, which names only an epoch index, has nothing left to repair).
    assert len(messages) == 1, messages
    assert "gnss.csv: 1 available fix(es) have no position" in messages[0]
    assert f"column {column} is nan at data row {row}" in messages[0]
    assert "treated as missing epochs" in messages[0]
    assert not back.gnss.available[row - 1]
    assert back.gnss.available.sum() == _drive().gnss.available.sum() - 1


@pytest.mark.parametrize("cell", ["", "nan"])
def test_an_unreported_solution_type_is_unknown(tmp_path, cell):
    write_drive(_drive(), tmp_path)
    _edit(tmp_path, "gnss.csv", "solution_type", 2, cell)
    _edit(tmp_path, "gnss.csv", "environment", 4, cell)
    back = read_drive(tmp_path)
    assert back.gnss.solution_type[1] == schema.SolutionType.UNKNOWN
    assert back.environment[3] == schema.Environment.UNKNOWN
    expected = _drive()
    np.testing.assert_array_equal(np.delete(back.gnss.solution_type, 1),
                                  np.delete(expected.gnss.solution_type, 1))


def test_empty_cells_are_missing_and_text_columns_are_ignored(tmp_path):
    drive = _drive()
    write_drive(drive, tmp_path)
    _edit(tmp_path, "gnss.csv", "dop", 1, "")
    lines = (tmp_path / "imu.csv").read_text().splitlines()
    lines = [lines[0] + ",note"] + [line + ",some text" for line in lines[1:]]
    (tmp_path / "imu.csv").write_text("\n".join(lines) + "\n")
    back = read_drive(tmp_path)
    assert np.isnan(back.gnss.dop[0])
    np.testing.assert_array_equal(back.frames.imu, drive.frames.imu)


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
    # A drive without truth is written without truth.csv, and reads back.
    write_drive(back, tmp_path / "again")
    assert not (tmp_path / "again" / "truth.csv").exists()
    again = read_drive(tmp_path / "again")
    for a, b in zip(_arrays(back), _arrays(again), strict=True):
        np.testing.assert_array_equal(a, b)


# --- Fix latency -------------------------------------------------------------------------


def test_latency_from_meta_is_on_every_epoch(tmp_path):
    _asynchronous_log(tmp_path, fix_delay=0.08, gnss_latency_s=0.08)
    with pytest.warns(schema.InputWarning, match="yaw_rate absent"):
        drive, info = read_log(tmp_path)
    assert info.latency_source == "meta" and info.gnss_latency_s == 0.08
    assert info.meta.gnss_latency_s == 0.08
    assert drive.gnss.latency.dtype == np.float32
    np.testing.assert_array_equal(drive.gnss.latency, np.float32(0.08))
    # The fixes stay at their stamps: the filters compensate the latency.
    epoch_t = info.epoch_times[drive.gnss.available]
    np.testing.assert_allclose(drive.gnss.z[drive.gnss.available, 0], 2 * (epoch_t - 0.08),
                               atol=1e-5)


@pytest.mark.filterwarnings("ignore:.*yaw_rate absent")
@pytest.mark.parametrize(
    ("delay", "expected", "note"),
    [(0.12, 0.12, r"0\.120 s, used"), (-0.05, 0.0, r"0\.000 s, clipped from -0\.050 s")],
)
def test_latency_is_estimated_from_the_truth_with_a_warning(tmp_path, delay, expected, note):
    _asynchronous_log(tmp_path, fix_delay=delay)
    with pytest.warns(schema.InputWarning, match=r"gnss.csv: fix latency estimated from "
                                                 r"truth.csv as " + note):
        drive, info = read_log(tmp_path)
    assert info.latency_source == "estimated"
    assert info.gnss_latency_s == pytest.approx(expected, abs=1e-6)
    np.testing.assert_allclose(drive.gnss.latency, expected, atol=1e-6)


@pytest.mark.filterwarnings("ignore:.*yaw_rate absent")
def test_latency_without_meta_or_truth_is_zero_with_a_warning(tmp_path):
    _asynchronous_log(tmp_path, fix_delay=0.1)
    (tmp_path / "truth.csv").unlink()
    with pytest.warns(schema.InputWarning, match=r"gnss.csv: fix latency unknown .*no truth"
                                                 r".*taken as 0 s"):
        drive, info = read_log(tmp_path)
    assert info.latency_source == "unknown" and info.gnss_latency_s == 0.0
    np.testing.assert_array_equal(drive.gnss.latency, 0.0)


def test_per_epoch_latency_is_a_column_and_reads_back(tmp_path):
    drive = _drive(latency=np.linspace(0.0, 0.25, NUM_EPOCHS))
    write_drive(drive, tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["gnss_latency_s"] is None
    assert "latency" in (tmp_path / "gnss.csv").read_text().splitlines()[0].split(",")
    back, info = read_log(tmp_path)
    assert info.latency_source == "column" and np.isnan(info.gnss_latency_s)
    for a, b in zip(_arrays(drive), _arrays(back), strict=True):
        np.testing.assert_array_equal(a, b)
    # A constant latency goes into meta.json instead.
    write_drive(_drive(latency=0.05), tmp_path)
    assert json.loads((tmp_path / "meta.json").read_text())["gnss_latency_s"] == float(
        np.float32(0.05))
    assert "latency" not in (tmp_path / "gnss.csv").read_text().splitlines()[0].split(",")


def test_bad_latencies_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"drive.gnss.latency: expected a fix age"):
        write_drive(_drive(latency=np.array([0.1, np.nan, 0, 0, 0, 0])), tmp_path)
    _asynchronous_log(tmp_path, gnss_latency_s=80)
    with pytest.raises(ValueError, match=r"meta.json: gnss_latency_s: expected a fix age in "
                                         r"\[0, 1\] s or null, got 80 \(milliseconds"):
        read_drive(tmp_path)
    write_drive(_drive(latency=np.linspace(0.0, 0.25, NUM_EPOCHS)), tmp_path)
    _edit(tmp_path, "gnss.csv", "latency", 2, "120")
    with pytest.raises(ValueError, match=r"gnss.csv: column latency: expected a fix age .*"
                                         r"got 120.0 at data row 2"):
        read_drive(tmp_path)
    _edit(tmp_path, "gnss.csv", "latency", 2, "0.1")
    meta = json.loads((tmp_path / "meta.json").read_text())
    (tmp_path / "meta.json").write_text(json.dumps({**meta, "gnss_latency_s": 0.1}))
    with pytest.raises(ValueError, match=r"column latency: .*also gives gnss_latency_s"):
        read_drive(tmp_path)


# --- Parquet -----------------------------------------------------------------------------


def test_parquet_log_reads_back_equal_to_its_csv_twin(tmp_path):
    pytest.importorskip(
        "pyarrow.parquet",
        reason='pyarrow is not installed: pip install -e ".[parquet]" (the test extra has it)',
    )
    drive = _drive(latency=np.linspace(0.0, 0.25, NUM_EPOCHS))
    origin = {"lat_deg": 37.7, "lon_deg": -122.5, "alt_m": 30.0}
    write_drive(drive, tmp_path / "csv", origin=origin, t_initial=46408.5475)
    write_drive(drive, tmp_path / "parquet", origin=origin, t_initial=46408.5475,
                file_format="parquet")
    names = sorted(f.name for f in (tmp_path / "parquet").iterdir())
    assert names == ["chassis.parquet", "gnss.parquet", "imu.parquet", "meta.json",
                     "truth.parquet"]
    from_csv, from_parquet = read_log(tmp_path / "csv"), read_log(tmp_path / "parquet")
    for a, b, c in zip(_arrays(drive), _arrays(from_csv.drive), _arrays(from_parquet.drive),
                       strict=True):
        assert a.dtype == b.dtype == c.dtype
        np.testing.assert_array_equal(b, a)
        np.testing.assert_array_equal(c, b)
    np.testing.assert_array_equal(from_parquet.info.step_times, from_csv.info.step_times)
    assert from_parquet.info.files["imu"].name == "imu.parquet"
    # Writing CSV over it replaces the Parquet tables; a log with both is refused.
    write_drive(drive, tmp_path / "parquet")
    assert not list((tmp_path / "parquet").glob("*.parquet"))
    write_drive(drive, tmp_path / "both", file_format="parquet")
    write_drive(drive, tmp_path / "csv2")
    (tmp_path / "both" / "imu.csv").write_bytes((tmp_path / "csv2" / "imu.csv").read_bytes())
    with pytest.raises(ValueError, match=r"imu.csv and .*imu.parquet: both exist"):
        read_drive(tmp_path / "both")


def test_parquet_nulls_and_bad_types(tmp_path):
    pa = pytest.importorskip("pyarrow", reason='pyarrow is not installed: pip install -e '
                                               '".[parquet]"')
    pq = pytest.importorskip("pyarrow.parquet")
    write_drive(_drive(), tmp_path, file_format="parquet")
    table = pq.read_table(tmp_path / "gnss.parquet")
    column = table.column("solution_type").to_pylist()
    column[2] = None
    table = table.set_column(table.column_names.index("solution_type"), "solution_type",
                             pa.array(column, pa.int32()))
    pq.write_table(table, tmp_path / "gnss.parquet")
    assert read_drive(tmp_path).gnss.solution_type[2] == schema.SolutionType.UNKNOWN
    table = table.set_column(table.column_names.index("dop"), "dop",
                             pa.array(["a"] * table.num_rows))
    pq.write_table(table, tmp_path / "gnss.parquet")
    with pytest.raises(ValueError, match=r"gnss.parquet: column dop: expected numbers"):
        read_drive(tmp_path)


def test_parquet_without_pyarrow_says_how_to_install_it(tmp_path, monkeypatch):
    write_drive(_drive(), tmp_path)
    (tmp_path / "imu.csv").unlink()
    (tmp_path / "imu.parquet").write_bytes(b"PAR1")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"imu.parquet: reading Parquet needs pyarrow.*"
                                          r"pip install -e \"\.\[parquet\]\""):
        read_drive(tmp_path)
    with pytest.raises(ImportError, match=r"writing Parquet needs pyarrow"):
        write_drive(_drive(), tmp_path / "out", file_format="parquet")


# --- Rates and units ---------------------------------------------------------------------


@pytest.mark.parametrize("stream, channel, tolerance", [
    ("imu", schema.IMU_GZ, 0.002),  # rad/s: a smooth yaw rate of 0.1 rad/s
    ("chassis", schema.CHASSIS_SPEED, 0.1),  # m/s: 8 to 10 m/s with 0.02 m/s of noise
])
def test_a_stream_at_10_hz_is_read_and_a_slower_one_refused(tmp_path, stream, channel,
                                                            tolerance):
    """An IMU (a simulator stepping at 10 Hz) or a chassis bus at 10 Hz is interpolated
    onto the 100 Hz grid; at 5 Hz it is refused."""
    drive = synthetic_drive(num_cycles=20, r=20)
    write_drive(drive, tmp_path)
    table = tmp_path / f"{stream}.csv"
    lines = table.read_text().splitlines()
    table.write_text("\n".join(lines[:1] + lines[1::10]) + "\n")  # 10 Hz
    read = read_log(tmp_path)
    written_t = np.cumsum(drive.frames.dt.astype(np.float64))
    written = getattr(drive.frames, stream)[:, channel]
    np.testing.assert_allclose(getattr(read.drive.frames, stream)[:, channel],
                               np.interp(read.info.step_times, written_t, written),
                               atol=tolerance)
    table.write_text("\n".join(lines[:1] + lines[1::20]) + "\n")  # 5 Hz
    with pytest.raises(ValueError, match=rf"{stream}.csv: column t: expected seconds and "
                                         rf"samples at 10 Hz or more .* got 5 Hz"):
        read_drive(tmp_path)


@pytest.mark.parametrize("scale, unit", [(1e3, "milliseconds"), (1e6, "microseconds"),
                                         (1e9, "nanoseconds")])
def test_times_in_another_unit_are_refused_naming_it(tmp_path, scale, unit):
    """A logger's stamps in ms, us or ns on every stream: refused at the first stream's
    rate check, naming the unit that gives it a sensor's rate."""
    write_drive(synthetic_drive(num_cycles=10, r=20), tmp_path)
    for table in tmp_path.glob("*.csv"):
        lines = table.read_text().splitlines()
        t = lines[0].split(",").index("t")
        rows = [line.split(",") for line in lines[1:]]
        for row in rows:
            row[t] = repr(float(row[t]) * scale)
        table.write_text("\n".join([lines[0], *(",".join(row) for row in rows)]) + "\n")
    with pytest.raises(ValueError, match=rf"column t: expected seconds .* if t is in {unit} "
                                         rf"\(the stream would be 100 Hz\)"):
        read_drive(tmp_path)


def _with_chassis(drive: schema.Drive, scale_speed: float = 1.0, scale_wheels: float = 1.0):
    chassis = np.array(drive.frames.chassis)
    chassis[:, schema.CHASSIS_SPEED] *= scale_speed
    chassis[:, schema.CHASSIS_WHEELS] *= scale_wheels
    return drive._replace(frames=drive.frames._replace(chassis=chassis))


@pytest.mark.parametrize(
    ("scale_speed", "scale_wheels", "without", "message"),
    [
        (3.6, 1.0, (), r"column speed: expected m/s, got 3.6\d times the GNSS speed.*km/h"),
        (3.6, 3.6, (), r"column speed: .* times the GNSS speed.*km/h"),
        (3.6, 3.6, ("gnss_v",), r"column speed: .* times the truth speed.*km/h"),
        (3.6, 1.0, ("gnss_v", "truth"), r"column speed: .* times the wheel speeds.*km/h"),
        (1.0, 3.6, ("gnss_v", "truth"), r"column wheel_fl: .* times the chassis speed.*km/h"),
        (1.0, 3.6, (), r"column wheel_fl: .* times the GNSS speed.*km/h"),
        (1.0, 1.0 / 0.3, (), r"column wheel_fl: .* km/h .*, or is it the wheel's angular "
                             r"speed in rad/s"),
    ],
    ids=["vs-gnss", "all-kmh", "vs-truth", "vs-wheels", "wheels-kmh", "wheels-vs-gnss",
         "wheels-rad-s"],
)
def test_a_speed_in_kmh_below_100_is_detected(tmp_path, scale_speed, scale_wheels, without,
                                              message):
    drive = synthetic_drive(num_cycles=30, r=20)  # 8 +- 2 m/s: 29 km/h passes the range check
    write_drive(_with_chassis(drive, scale_speed, scale_wheels), tmp_path)
    if "gnss_v" in without:
        rows = len((tmp_path / "gnss.csv").read_text().splitlines())
        for row in range(1, rows):
            _edit(tmp_path, "gnss.csv", "v", row, "nan")
    if "truth" in without:
        (tmp_path / "truth.csv").unlink()
    with pytest.raises(ValueError, match=r"chassis.csv: " + message):
        read_drive(tmp_path)


def test_speeds_in_m_s_pass_the_unit_check(tmp_path):
    drive = synthetic_drive(num_cycles=30, r=20)
    write_drive(drive, tmp_path)
    back = read_drive(tmp_path)
    np.testing.assert_array_equal(back.frames.chassis, drive.frames.chassis)


@pytest.mark.parametrize("stream, flip, truth, column, found", [
    ("imu", (1, 2, 4, 5), True, "imu.csv: column az", "z points down"),  # an FRD IMU
    ("imu", (schema.IMU_GZ,), True, "imu.csv: column gz", "turns against the truth heading"),
    ("imu", (schema.IMU_GZ,), False, "imu.csv: column gz", "turns against the GNSS course"),
    ("imu", (0, 1), True, "imu.csv: column ax", "runs against the change of chassis.csv"),
    ("chassis", (schema.CHASSIS_YAW_RATE,), True, "chassis.csv: column yaw_rate",
     "turns against the truth heading"),
])
def test_channels_in_another_frame_are_refused_naming_the_column(tmp_path, stream, flip,
                                                                 truth, column, found):
    """Against the truth's heading, or the GNSS course where the log has no truth."""
    drive = turning_drive()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", schema.InputWarning)
        read_drive(write_drive(drive, tmp_path / "as_is"))  # the schema's frame reads
    values = np.array(getattr(drive.frames, stream))
    values[:, list(flip)] *= -1.0
    folder = write_drive(drive._replace(frames=drive.frames._replace(**{stream: values})),
                         tmp_path / "flipped")
    if not truth:
        (folder / "truth.csv").unlink()
    with pytest.raises(ValueError, match=rf"{re.escape(column)}: expected .*{found}"):
        read_drive(folder)


@pytest.mark.parametrize("every", [2, 4])
def test_a_gnss_course_with_gaps_is_unwrapped_across_them(tmp_path, every):
    """Without a truth, courses missing every 2nd or 4th epoch (as below a receiver's course
    speed) while the car circles through +-pi: the yaw rate reads as it is, and is refused
    reversed."""
    drive = turning_drive()
    z = np.array(drive.gnss.z)
    z[::every, 3] = np.nan
    drive = drive._replace(gnss=drive.gnss._replace(z=z))
    imu = np.array(drive.frames.imu)
    imu[:, schema.IMU_GZ] *= -1.0
    reversed_gz = drive._replace(frames=drive.frames._replace(imu=imu))
    folders = [write_drive(d, tmp_path / name) for d, name in ((drive, "as_is"),
                                                                (reversed_gz, "reversed"))]
    for folder in folders:
        (folder / "truth.csv").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", schema.InputWarning)
        read_drive(folders[0])
    with pytest.raises(ValueError, match=r"column gz: .* against the GNSS course"):
        read_drive(folders[1])


def _edited(drive, table: str, edit):
    """``drive`` with ``edit`` applied to its truth or fixes ``[K, 4]`` (x, y, v, psi)."""
    if table == "truth":
        return drive._replace(truth=edit(np.array(drive.truth)))
    return drive._replace(gnss=drive.gnss._replace(z=edit(np.array(drive.gnss.z))))


def _bearing(s):
    s[:, 3] = np.angle(np.exp(1j * (np.pi / 2 - s[:, 3])))
    return s


def _swapped(s):
    return s[:, [1, 0, 2, 3]]


def _quarter_turned(s):
    s[:, 3] = np.angle(np.exp(1j * (s[:, 3] - np.pi / 2)))
    return s


@pytest.mark.parametrize("table, edit, found", [
    ("truth", _bearing, "pi/2 minus the direction of travel"),
    ("gnss", _bearing, "pi/2 minus the direction of travel"),
    ("gnss", _swapped, "or x and y swapped"),
    ("truth", _quarter_turned, r"offset by a constant -1\.57 rad"),
])
def test_a_heading_in_another_convention_is_refused(tmp_path, table, edit, found):
    folder = write_drive(_edited(turning_drive(), table, edit), tmp_path / "log")
    pattern = rf"{table}\.csv: column psi: expected the ENU yaw.*{found}"
    with pytest.raises(ValueError, match=pattern):
        read_drive(folder)


def _integrated(s, to=1.0):
    """The heading as an INS or simulator integrates it over turns (no wrapping), in rad
    from 4 pi on, or scaled by ``to`` (degrees)."""
    finite = np.isfinite(s[:, 3])
    s[finite, 3] = (np.unwrap(s[finite, 3]) + 4 * np.pi) * to
    return s


@pytest.mark.parametrize("table", ["truth", "gnss"])
def test_a_yaw_integrated_over_turns_is_wrapped_and_in_degrees_refused(tmp_path, table):
    drive = turning_drive()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", schema.InputWarning)
        plain = read_drive(write_drive(drive, tmp_path / "plain"))
    def integrated(to=1.0):
        edited = _edited(drive, table, lambda s: _integrated(s, to))
        if table == "truth":  # the truth's first row is the initial state's
            start = np.array(drive.initial_state)
            start[3] = edited.truth[0, 3] - np.angle(np.exp(1j * (drive.truth[0, 3] - start[3])))
            edited = edited._replace(initial_state=start)
        return edited

    folder = write_drive(integrated(), tmp_path / "integrated")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read = read_drive(folder)
    assert any(f"{table}.csv: column psi:" in str(w.message) and "integrated over turns"
               in str(w.message) for w in caught)
    for got, expected in ((read.truth, plain.truth), (read.gnss.z, plain.gnss.z)):
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(expected))
        same = np.isfinite(expected[:, 3])
        np.testing.assert_allclose(np.cos(got[same, 3] - expected[same, 3]), 1.0, atol=1e-9)
    folder = write_drive(integrated(180.0 / np.pi), tmp_path / "degrees")
    with pytest.raises(ValueError, match=rf"{table}.csv: column psi: expected \|value\| <= "
                                         rf"6.283 rad, .*are the units degrees"):
        read_drive(folder)


def test_a_truth_with_dropouts_is_read_with_gaps_where_it_has_no_rows(tmp_path):
    drive = synthetic_drive(num_cycles=30, r=20)
    write_drive(drive, tmp_path)
    lines = (tmp_path / "truth.csv").read_text().splitlines()
    header = lines[0].split(",")
    nan_cells = [",".join(c if h == "t" else "nan"
                          for h, c in zip(header, line.split(","), strict=True))
                 for line in lines[101:151]]  # 0.5 s of NaN rows from data row 101
    kept = lines[:101] + nan_cells + lines[151:301] + lines[361:]  # then 0.6 s of no rows
    (tmp_path / "truth.csv").write_text("\n".join(kept) + "\n")
    with pytest.warns(schema.InputWarning, match=r"truth.csv: 50 row\(s\) with nan .* data "
                                                 r"row 101"):
        read = read_drive(tmp_path)
    missing = ~np.isfinite(read.truth).all(axis=1)
    # Data row 1 is the initial state's; data row k is step k - 2.
    expected = np.zeros(600, bool)
    expected[99:149] = expected[299:359] = True
    np.testing.assert_array_equal(missing, expected)
    np.testing.assert_array_equal(read.truth[~missing], drive.truth[~expected])


@pytest.mark.parametrize("table", ["gnss", "truth"])
@pytest.mark.parametrize("scale, found", [(1e-5, "degrees"), (1e-3, "kilometres"),
                                          (1e3, "millimetres")])
def test_positions_in_other_units_are_refused(tmp_path, table, scale, found):
    """x and y as degrees of latitude and longitude (about 1e-5 of the metres the chassis
    speed drives), kilometres or millimetres: refused, naming the columns and the likely
    unit, rather than scored."""
    drive = turning_drive()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", schema.InputWarning)
        read_drive(write_drive(drive, tmp_path / "metres"))

    def scaled(values):
        values[:, :2] *= scale
        return values

    folder = write_drive(_edited(drive, table, scaled), tmp_path / "other")
    with pytest.raises(ValueError, match=rf"{table}.csv: columns x, y: expected metres .*"
                                         rf"{found}"):
        read_drive(folder)


@pytest.mark.parametrize("stream, channels, scale, found", [
    ("imu", (schema.IMU_GZ,), 4.0, "imu.csv: column gz: expected rad/s, got a yaw rate that "
     "turns 4"),
    ("chassis", (schema.CHASSIS_YAW_RATE,), 0.2, "chassis.csv: column yaw_rate: expected "
     "rad/s, got a yaw rate that turns 0.2"),
    ("imu", (0, 1, 2), 1.0 / 9.81, "imu.csv: column az: .* in units of g"),
])
def test_rates_and_forces_at_another_scale_are_refused(tmp_path, stream, channels, scale,
                                                       found):
    """A yaw rate that turns with the truth but 4 or 0.2 times as far (a scale or unit
    the range check does not see, as deg/s on a gentle drive), an IMU in g."""
    drive = turning_drive()
    values = np.array(getattr(drive.frames, stream))
    values[:, list(channels)] *= scale
    folder = write_drive(drive._replace(frames=drive.frames._replace(**{stream: values})),
                         tmp_path)
    with pytest.raises(ValueError, match=found):
        read_drive(folder)


def test_an_imu_without_gravity_is_refused_naming_it(tmp_path):
    """A simulator's linear acceleration (gravity taken out): named as such, not as
    gravity on another axis."""
    drive = turning_drive()
    imu = np.array(drive.frames.imu)
    imu[:, 2] -= schema.GRAVITY
    folder = write_drive(drive._replace(frames=drive.frames._replace(imu=imu)), tmp_path)
    with pytest.raises(ValueError, match=r"imu.csv: column az: .* no axis holds gravity: a "
                                         r"linear acceleration with gravity taken out"):
        read_drive(folder)


def test_positions_far_from_the_origin_are_recentred_to_keep_millimetres(tmp_path):
    """UTM-like coordinates (4,000 km north), where float32 keeps 0.25 m: the reader
    takes a whole-kilometre offset off, says so, and reads the drive it reads without."""
    drive = turning_drive()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", schema.InputWarning)
        plain = read_log(write_drive(drive, tmp_path / "plain")).drive
    folder = write_drive(drive, tmp_path / "utm")
    shift = (512345.0, 4123456.0)
    for name in ("gnss.csv", "truth.csv"):
        lines = (folder / name).read_text().splitlines()
        header = lines[0].split(",")
        rows = []
        for line in lines[1:]:
            cells = line.split(",")
            for column, value in zip(("x", "y"), shift, strict=True):
                i = header.index(column)
                cells[i] = repr(float(cells[i]) + value)
            rows.append(",".join(cells))
        (folder / name).write_text("\n".join([lines[0], *rows]) + "\n")
    with pytest.warns(schema.InputWarning, match=r"gnss.csv: columns x, y: positions up to "
                                                 r".* re-centred on east 512000 m, north "
                                                 r"4123000 m"):
        log = read_log(folder)
    assert log.info.position_offset == (512000.0, 4123000.0)
    residual = np.float32([345.0, 456.0])
    np.testing.assert_allclose(log.drive.gnss.z[:, :2], plain.gnss.z[:, :2] + residual,
                               atol=1e-3)
    np.testing.assert_allclose(log.drive.truth[:, :2], plain.truth[:, :2] + residual,
                               atol=1e-3)


@pytest.mark.filterwarnings("ignore:.*yaw_rate absent")
def test_fixes_on_another_clock_than_the_truth_are_refused(tmp_path):
    """Fixes stamped 1.5 s late (a clock offset, as GPS time against UTC): beyond the
    latency search, where they match the truth exactly; refused, with the offset."""
    _asynchronous_log(tmp_path, fix_delay=1.5)
    with pytest.raises(ValueError, match=r"gnss.csv: column t: expected the fixes on "
                                         r"truth.csv's clock, got fixes that match it best "
                                         r"1\.5 s late"):
        read_log(tmp_path)
