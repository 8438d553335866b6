"""The comma2k19 reader on the shared real sample segment (skipped where it is absent)."""

from pathlib import Path

import numpy as np
import pytest

from jaxfuse import schema
from jaxfuse.io import comma2k19
from jaxfuse.io.comma2k19 import read_comma2k19_route, read_comma2k19_segment


def _segment() -> Path:
    try:
        return comma2k19._segment_folder(comma2k19.default_path())
    except FileNotFoundError as error:
        pytest.skip(str(error))  # "comma2k19 sample not found at ...; set JAXFUSE_COMMA2K19"


@pytest.fixture(scope="module")
def segment():
    return _segment()


@pytest.fixture(scope="module")
def native(segment):
    return read_comma2k19_segment(segment)


@pytest.fixture(scope="module")
def five_hz(segment):
    return read_comma2k19_segment(segment, gnss_rate=5.0)


@pytest.fixture(scope="module")
def uncompensated(segment):
    return read_comma2k19_segment(segment, compensate_latency=False)


def _fix_rms(drive):
    ok = drive.gnss.available
    error = drive.gnss.z[ok, :2] - schema.epoch_truth(drive)[ok, :2]
    return float(np.sqrt(np.mean(np.sum(error.astype(np.float64) ** 2, -1))))


def test_shapes_rates_and_grid(native, five_hz):
    drive, info = native
    num_steps, num_epochs = drive.truth.shape[0], drive.gnss.available.shape[0]
    assert schema.predictions_per_update(drive) == info.predictions_per_update == 10
    assert num_steps == 10 * num_epochs and num_epochs > 500
    assert drive.frames.imu.shape == (num_steps, 6) and drive.frames.imu.dtype == np.float32
    assert drive.frames.chassis.shape == (num_steps, 10)
    np.testing.assert_allclose(drive.frames.dt, 0.01, atol=1e-5)
    np.testing.assert_array_equal(info.epoch_times, info.step_times[9::10])
    assert np.all(np.isfinite(drive.truth)) and np.all(np.isfinite(drive.initial_state))
    drive5 = five_hz.drive
    assert schema.predictions_per_update(drive5) == 20
    assert drive5.gnss.available.shape[0] == num_epochs // 2
    np.testing.assert_array_equal(drive5.gnss.z, drive.gnss.z[1 : 2 * (num_epochs // 2) : 2])
    np.testing.assert_array_equal(drive5.frames.imu, drive.frames.imu[: drive5.truth.shape[0]])


def test_grid_lies_where_every_stream_exists(native, segment):
    _, info = native
    for log in ("IMU/accelerometer", "CAN/speed", "CAN/steering_angle"):
        t = np.load(segment / "processed_log" / log / "t")
        assert t[0] <= info.t_initial and info.step_times[-1] <= t[-1], log
    t = np.load(segment / "global_pose" / "frame_times")
    assert t[0] <= info.t_initial and info.step_times[-1] <= t[-1]


def test_imu_is_in_the_vehicle_frame(native):
    imu = native.drive.frames.imu
    assert imu[:, 2].mean() == pytest.approx(9.8, abs=0.2)  # up reads +g
    assert abs(imu[:, 0].mean()) < 0.2  # mount pitch removed: no gravity leak forward
    assert abs(imu[:, 1].mean()) < 0.2


def test_truth_speed_matches_can_speed(native):
    drive = native.drive
    error = drive.truth[:, 2] - drive.frames.chassis[:, schema.CHASSIS_SPEED]
    assert 0.10 < np.sqrt(np.mean(error**2)) < 0.20  # README: 0.16 m/s RMS


def test_fix_latency_is_estimated_and_compensated(native, uncompensated):
    drive, info = native
    assert info.latency_estimated and info.latency == pytest.approx(0.08, abs=0.015)
    assert 1.3 < _fix_rms(uncompensated.drive) < 1.7  # README: 1.47 m as logged
    assert _fix_rms(drive) < 0.55  # README: 0.46 m after the 80 ms shift
    assert info.fix_rms_compensated == pytest.approx(_fix_rms(drive), abs=0.05)
    assert uncompensated.info.latency == 0.0


def test_fixes_are_at_their_measurement_times_so_the_drive_latency_is_zero(native):
    drive, info = native
    assert drive.gnss.latency.dtype == np.float32
    np.testing.assert_array_equal(drive.gnss.latency, 0.0)
    assert info.latency > 0.05  # what was removed is in the info


def test_explicit_latency_is_used(segment):
    drive, info = read_comma2k19_segment(segment, latency=0.08)
    assert info.latency == 0.08 and not info.latency_estimated
    assert _fix_rms(drive) < 0.55


def test_gnss_course_over_ground_agrees_with_truth_heading(native):
    drive = native.drive
    ok = drive.gnss.available & np.isfinite(drive.gnss.z[:, 3])
    error = schema.epoch_truth(drive)[ok, 3] - drive.gnss.z[ok, 3]
    error = np.angle(np.exp(1j * error))
    assert np.sqrt(np.mean(error**2)) < 0.02  # rad
    speed_error = schema.epoch_truth(drive)[ok, 2] - drive.gnss.z[ok, 2]
    assert np.sqrt(np.mean(speed_error**2)) < 0.2  # README: 0.12 m/s


def test_truth_path_integrates_truth_speed_and_heading(native):
    drive = native.drive
    v, psi = drive.truth[:, 2].astype(np.float64), drive.truth[:, 3].astype(np.float64)
    dt = drive.frames.dt.astype(np.float64)
    x = drive.initial_state[0] + np.cumsum(v * np.cos(psi) * dt)
    y = drive.initial_state[1] + np.cumsum(v * np.sin(psi) * dt)
    distance = np.sum(np.abs(v) * dt)
    assert distance > 900.0  # README: 1,012 m driven
    assert np.max(np.hypot(x - drive.truth[:, 0], y - drive.truth[:, 1])) < 2.0


def test_absent_fields_are_marked_absent(native):
    drive, info = native
    g = drive.gnss
    assert np.all(np.isnan(g.std)) and np.all(np.isnan(g.dop))
    assert np.all(g.solution_type == schema.SolutionType.UNKNOWN)
    assert np.all(drive.environment == schema.Environment.UNKNOWN)
    assert np.all(np.isnan(g.z[~g.available]))
    sats = g.num_satellites[g.available]
    assert np.all((sats >= 14) & (sats <= 16))  # README: 14-16 satellites per epoch
    assert np.all(np.isfinite(info.pseudorange_std_median[g.available]))
    assert info.absent["epochs_without_fix"] == int(np.sum(~g.available))
    assert info.absent["dop"] == g.available.size


def test_chassis_channels(native):
    chassis = native.drive.frames.chassis
    wheels = chassis[:, schema.CHASSIS_WHEELS].mean(-1)
    np.testing.assert_allclose(wheels, chassis[:, schema.CHASSIS_SPEED], atol=0.05)
    assert np.max(np.abs(chassis[:, schema.CHASSIS_STEERING])) < 0.5  # rad, highway
    assert np.all(chassis[:, schema.CHASSIS_STATIONARY] == 0)  # the car never stops
    np.testing.assert_array_equal(
        chassis[:, schema.CHASSIS_YAW_RATE], native.drive.frames.imu[:, schema.IMU_GZ]
    )


def _arrays(drive):
    return [*drive.frames, *drive.gnss, drive.truth, drive.initial_state, drive.environment]


def _split_segment(segment: Path, out: Path, cut: float) -> list[Path]:
    """The segment cut at boot time ``cut`` into two consecutive segment folders."""
    halves = [out / "route" / "0", out / "route" / "1"]
    for t_file in segment.rglob("t"):
        t, value = np.load(t_file), np.load(t_file.parent / "value")
        for half, keep in zip(halves, (t < cut, t >= cut), strict=True):
            folder = half / t_file.parent.relative_to(segment)
            folder.mkdir(parents=True, exist_ok=True)
            for name, array in (("t", t[keep]), ("value", value[keep])):
                with open(folder / name, "wb") as f:
                    np.save(f, array)
    times = np.load(segment / "global_pose" / "frame_times")
    for file in (segment / "global_pose").iterdir():
        array = np.load(file)
        for half, keep in zip(halves, (times < cut, times >= cut), strict=True):
            (half / "global_pose").mkdir(parents=True, exist_ok=True)
            with open(half / "global_pose" / file.name, "wb") as f:
                np.save(f, array[keep])
    return halves


def test_route_of_consecutive_segments_equals_the_whole(native, segment, tmp_path):
    cut = float(np.median(np.load(segment / "global_pose" / "frame_times")))
    route = read_comma2k19_route(_split_segment(segment, tmp_path, cut))
    for a, b in zip(_arrays(route.drive), _arrays(native.drive), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="backwards"):
        read_comma2k19_route(_split_segment(segment, tmp_path, cut)[::-1])


def test_missing_data_names_path_and_variable(tmp_path, monkeypatch):
    monkeypatch.setenv(comma2k19.ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=comma2k19.ENV_VAR) as error:
        read_comma2k19_segment()
    assert "nowhere" in str(error.value)
    with pytest.raises(FileNotFoundError, match="processed_log"):
        read_comma2k19_segment(tmp_path)
