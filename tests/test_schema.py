"""Schema helpers: cutting drives into cycles and windows, decimation, trimming."""

import numpy as np
import pytest

from conftest import synthetic_drive
from jaxfuse import schema


@pytest.fixture(scope="module")
def drive():
    return synthetic_drive(num_cycles=30, seed=9)


def test_to_cycles_reshapes_and_refuses_a_ragged_drive(drive):
    cycles = schema.drive_cycles(drive)
    assert cycles.frames.imu.shape == (30, 20, 6)
    np.testing.assert_array_equal(cycles.frames.dt[3], drive.frames.dt[60:80])
    with pytest.raises(ValueError, match="multiple"):
        schema.to_cycles(drive.frames._replace(dt=drive.frames.dt[:-1]), drive.gnss)


def test_decimation_keeps_the_epochs_that_end_the_longer_cycles(drive):
    slow = schema.decimate_gnss(drive, 5)
    assert schema.predictions_per_update(slow) == 100
    np.testing.assert_array_equal(slow.gnss.available, drive.gnss.available[4::5])
    np.testing.assert_array_equal(schema.epoch_truth(slow), drive.truth[99::100])
    with pytest.raises(ValueError, match="factor"):
        schema.decimate_gnss(drive, 7)


def test_trim_epochs_drops_whole_trailing_cycles(drive):
    trimmed = schema.trim_epochs(drive, 8)
    assert trimmed.gnss.z.shape == (24, 4) and trimmed.truth.shape == (480, 4)
    assert trimmed.frames.dt.shape == (480,) and trimmed.frames.imu.shape == (480, 6)
    np.testing.assert_array_equal(trimmed.truth, drive.truth[:480])


def test_split_windows_start_each_window_from_the_truth_before_it(drive):
    windows = schema.split_windows(drive, 200)
    assert windows.truth.shape == (3, 200, 4) and windows.gnss.z.shape == (3, 10, 4)
    np.testing.assert_array_equal(windows.initial_state[0], drive.initial_state)
    np.testing.assert_array_equal(windows.initial_state[1], drive.truth[199])
    np.testing.assert_array_equal(windows.initial_state[2], drive.truth[399])
    np.testing.assert_array_equal(windows.frames.imu[2], drive.frames.imu[400:600])
    with pytest.raises(ValueError, match="multiple of R"):
        schema.split_windows(drive, 210)


def _without_truth(drive, psi_reported=True, latency=0.0):
    z = drive.gnss.z.copy()
    if not psi_reported:
        z[:, 3] = np.nan
    gnss = drive.gnss._replace(z=z, latency=np.full_like(drive.gnss.latency, latency))
    return drive._replace(gnss=gnss, truth=np.full_like(drive.truth, np.nan),
                          initial_state=np.full_like(drive.initial_state, np.nan))


def test_a_drive_without_truth_starts_at_its_first_fix_moved_on_by_its_latency(drive):
    started, first = schema.start_from_fixes(_without_truth(drive, latency=0.1))
    assert first == int(np.flatnonzero(drive.gnss.available)[0])
    x, y, v, psi = drive.gnss.z[first]
    np.testing.assert_allclose(started.initial_state,
                               [x + 0.1 * v * np.cos(psi), y + 0.1 * v * np.sin(psi), v, psi],
                               rtol=1e-5, atol=1e-5)
    assert started.gnss.z.shape[0] == 30 - first - 1
    np.testing.assert_array_equal(started.frames.imu, drive.frames.imu[(first + 1) * 20 :])


@pytest.mark.parametrize("reversing", [False, True])
def test_without_a_reported_heading_the_start_takes_the_direction_to_a_fix_30_m_on(reversing):
    drive = synthetic_drive(num_cycles=30, seed=9, reversing=reversing)
    started, first = schema.start_from_fixes(_without_truth(drive, psi_reported=False))
    true_heading = drive.truth[(first + 1) * 20 - 1, 3]
    # Two fixes with 1 m of noise, 30 m apart on a turning drive, the gyro's turn taken off.
    error = np.angle(np.exp(1j * (started.initial_state[3] - true_heading)))
    assert abs(error) < 0.12


def test_a_drive_without_truth_or_a_heading_to_start_from_is_refused(drive):
    standing = _without_truth(drive, psi_reported=False)
    z = standing.gnss.z.copy()
    z[:, :2] = 5.0  # every fix at one place: no direction to take
    with pytest.raises(ValueError, match="gnss: expected a usable fix"):
        schema.start_from_fixes(standing._replace(gnss=standing.gnss._replace(z=z)))


def test_a_truth_that_starts_late_starts_the_drive_at_its_first_cycle(drive):
    assert schema.from_first_truth(drive) is drive
    truth = drive.truth.copy()
    truth[:50] = np.nan  # the reference still initialising for 2.5 cycles
    late = schema.from_first_truth(
        drive._replace(truth=truth, initial_state=np.full(4, np.nan, np.float32)))
    np.testing.assert_array_equal(late.initial_state, drive.truth[59])
    np.testing.assert_array_equal(late.truth, drive.truth[60:])
    np.testing.assert_array_equal(late.gnss.z, drive.gnss.z[3:])
    with pytest.raises(ValueError, match="truth: expected a finite truth"):
        schema.from_first_truth(drive._replace(truth=np.full_like(truth, np.nan),
                                               initial_state=np.full(4, np.nan)))


def test_a_gnss_speed_the_chassis_contradicts_is_dropped():
    z = np.zeros((4, 4), np.float32)
    z[:, 2] = [1.2, 1.2, 10.3, np.nan]  # unsigned while reversing; agreeing; agreeing; none
    gnss = schema.GnssEpochs(z, np.full((4, 4), np.nan, np.float32), np.full(4, np.nan),
                             np.full(4, np.nan), np.zeros(4, np.int32), np.ones(4, bool),
                             np.zeros(4, np.float32))
    chassis = np.array([-1.2, 1.0, 10.0, 3.0], np.float32)
    got = np.asarray(schema.without_contradicted_speed(gnss, chassis).z)
    np.testing.assert_array_equal(np.isnan(got[:, 2]), [True, False, False, True])
    np.testing.assert_array_equal(got[1:3, 2], z[1:3, 2])


def test_a_heading_too_vague_for_a_gain_is_dropped():
    """Vague where both the reported std (if any) and a Doppler course's std at the
    chassis' speed (0.1 m/s over it: above 0.05 rad below 2 m/s) exceed 0.05 rad."""
    z = np.zeros((6, 4), np.float32)
    z[:, 3] = [0.3, 0.3, 0.3, 0.3, 0.3, np.nan]
    std = np.full((6, 4), np.nan, np.float32)
    std[:, 3] = [0.003, 0.2, 0.2, np.nan, np.nan, np.nan]  # dual antenna at a stop; a 95 %
    # figure at 20 m/s; vague at 1 m/s; none at 1.5 m/s; none reversing at 3 m/s; no fix
    gnss = schema.GnssEpochs(z, std, np.full(6, np.nan), np.full(6, np.nan),
                             np.zeros(6, np.int32), np.ones(6, bool), np.zeros(6, np.float32))
    chassis = np.array([0.0, 20.0, 1.0, 1.5, -3.0, 10.0], np.float32)
    z[:, 2] = chassis  # speeds the chassis agrees with: screened keeps them
    np.testing.assert_allclose(np.asarray(schema.heading_std(gnss, chassis))[:5],
                               [0.003, 0.005, 0.1, 0.1 / 1.5, 0.1 / 3.0], rtol=1e-6)
    got = np.asarray(schema.screened(gnss, chassis).z)
    np.testing.assert_array_equal(np.isnan(got[:, 3]), [False, False, True, True, False, True])
    np.testing.assert_array_equal(got[:, :3], z[:, :3])
