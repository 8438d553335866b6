"""The course over ground that the readers derive from the track of a receiver's fixes."""

import numpy as np
import pytest

from conftest import synthetic_drive, turning_drive
from jaxfuse import schema
from jaxfuse.io.course import course_from_fixes
from jaxfuse.io.logformat import read_log, write_drive

GYRO_T = np.arange(-2.0, 40.0, 0.005)


def _circle(speed=10.0, radius=50.0, rate_hz=10.0):
    t = np.arange(0.0, 30.0, 1.0 / rate_hz)
    heading = 0.5 + speed / radius * t
    xy = np.stack([radius * np.sin(heading), -radius * np.cos(heading)], axis=1)
    return t, xy, heading, np.full(GYRO_T.size, speed / radius)


def _angle_error(a, b):
    return np.angle(np.exp(1j * (a - b)))


def test_a_circle_gives_its_heading_and_the_gyro_removes_the_fit_lag():
    t, xy, heading, yaw_rate = _circle()
    usable = np.ones(t.size, bool)
    course = course_from_fixes(t, xy, usable, GYRO_T, yaw_rate)
    defined = np.isfinite(course)
    assert defined[10:].all() and not defined[:3].any()  # 3 fixes and 5 m first
    np.testing.assert_allclose(_angle_error(course[defined], heading[defined]), 0.0, atol=1e-9)
    # Without the gyro the fit reads the heading at the window's mean time, 0.45 s back.
    lagging = course_from_fixes(t, xy, usable, GYRO_T, 0.0 * yaw_rate)
    np.testing.assert_allclose(_angle_error(lagging[10:], heading[10:]), -0.2 * 0.45,
                               atol=1e-9)


def test_a_course_uses_no_later_fix():
    t, xy, _, yaw_rate = _circle()
    usable = np.ones(t.size, bool)
    later = xy.copy()
    later[150:] += np.random.default_rng(0).normal(0, 30.0, later[150:].shape)
    np.testing.assert_array_equal(course_from_fixes(t, xy, usable, GYRO_T, yaw_rate)[:150],
                                  course_from_fixes(t, later, usable, GYRO_T, yaw_rate)[:150])


@pytest.mark.parametrize("case", ["slow", "stopped", "unusable", "jump", "nan"])
def test_no_course_where_the_track_shows_no_direction(case):
    t, xy, _, yaw_rate = _circle()
    usable = np.ones(t.size, bool)
    quiet = slice(100, 200)
    if case in ("slow", "stopped"):  # 3 m/s: 2.7 m over the window, under 5 m
        xy = xy.copy()
        xy[quiet] = xy[100] + (0.3 if case == "slow" else 0.0) * np.outer(
            np.arange(100), [1.0, 0.0])
        where = slice(110, 200)
    elif case == "unusable":
        usable[quiet] = False
        where = quiet
    elif case == "nan":
        xy = xy.copy()
        xy[quiet] = np.nan
        where = quiet
    else:  # a 12 m jump: the fixes scatter about any line through the window
        xy = xy.copy()
        xy[150:] += [12.0, 0.0]
        where = slice(151, 157)
    course = course_from_fixes(t, xy, usable, GYRO_T, yaw_rate)
    assert np.isnan(course[where]).all()
    assert np.isfinite(course[220:]).all()


def test_a_log_without_course_reads_with_one_from_its_track(tmp_path):
    drive = synthetic_drive(60, seed=3)
    truth = schema.epoch_truth(drive)
    z = np.array(drive.gnss.z)
    measured = np.isfinite(z[:, 0])
    z[:, :2] = np.where(measured[:, None], truth[:, :2], np.nan)
    reported = write_drive(drive._replace(gnss=drive.gnss._replace(z=z)), tmp_path / "course")
    z[:, 3] = np.nan
    silent = write_drive(drive._replace(gnss=drive.gnss._replace(z=z)), tmp_path / "none")
    assert read_log(reported).info.course_source == "receiver"
    with pytest.warns(schema.InputWarning, match=r"gnss.csv: column psi: the receiver reports "
                      r"no course; derived one from the track of the fixes on \d+ of \d+ "
                      r"available rows"):
        log = read_log(silent)
    assert log.info.course_source == "derived"
    course = np.asarray(log.drive.gnss.z[:, 3])
    assert np.isfinite(course).sum() >= 0.8 * measured.sum()
    error = _angle_error(course, truth[:, 3])
    assert np.nanmax(np.abs(error)) < 0.01  # exact fixes: only the gyro's noise is left


def test_a_reversed_gyro_is_refused_against_the_course_of_the_track(tmp_path):
    """A log without truth whose receiver reports no course or speed (an NMEA GGA
    logger): the frame check runs on the course derived from the track, with the
    chassis' speed telling moving from standing."""
    drive = turning_drive()
    z = np.array(drive.gnss.z)
    measured = np.isfinite(z[:, 0])
    z[:, :2] = np.where(measured[:, None], schema.epoch_truth(drive)[:, :2], np.nan)
    z[:, 2:] = np.nan
    imu = np.array(drive.frames.imu)
    imu[:, schema.IMU_GZ] *= -1.0
    folder = write_drive(drive._replace(gnss=drive.gnss._replace(z=z),
                                        frames=drive.frames._replace(imu=imu)), tmp_path)
    (folder / "truth.csv").unlink()
    with pytest.warns(schema.InputWarning, match="reports no course"), \
            pytest.raises(ValueError, match=r"column gz: .* against the GNSS course"):
        read_log(folder)
