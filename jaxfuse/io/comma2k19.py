"""Reader for comma2k19 segments and routes (comma.ai's public driving dataset).

A segment folder holds ``processed_log/`` (IMU, CAN, GNSS) and ``global_pose/`` (the
ground truth); every array is a NumPy file without extension, each log a pair ``t`` (the
device's boot clock, shared by every log of a route) and ``value``. See
``shared/data/comma2k19/README.md``.

What the reader does, and why:

* **Clock and grid.** Every stream is already on the boot clock. Fix times come from the
  fix's own UTC stamp (regular at 10 Hz) moved onto the boot clock by the segment's
  median offset between logged arrival time and stamp: arrival times jitter (9 ms RMS,
  up to 40 ms on the sample), the stamps do not. The latency is then removed (below) and
  :mod:`jaxfuse.io.resample` builds the 100 Hz grid with each epoch at its fix's time,
  trimmed to where IMU, CAN, GNSS and truth all exist. ``gnss_rate="native"`` keeps the
  10 Hz fixes (R = 10); ``gnss_rate=5.0`` keeps every second one (R = 20).
* **Latency.** The u-blox fix is about 80 ms older than its time stamp says. With
  ``compensate_latency=True`` and no ``latency`` given, the reader finds it from the data
  with :func:`jaxfuse.io.resample.estimate_latency` (shared with the open log format):
  the shift s (a 5 ms grid search over [-0.1, 0.4] s, refined by a parabola through the
  best three) minimising the RMS horizontal distance between the fixes and the truth
  interpolated at (fix time - s). Fixes are then placed at (fix time - s), so the drive's
  ``gnss.latency`` is 0 on every epoch (the info's ``latency`` says what was removed);
  with ``compensate_latency=False`` the fixes stay at their stamps and ``gnss.latency``
  is still 0 (the filters then see the uncompensated lag).
* **Frames.** IMU [forward, right, down] becomes [forward, left, up] (y and z negated).
  The phone is mounted pitched about 3 degrees and yawed about 1 degree from the car;
  with ``mount_calibration=True`` (default, needs the truth) the IMU is rotated into the
  car's frame: its forward axis is the mean direction of travel seen in the device frame
  (speed-weighted, above 3 m/s) and its up axis the mean local vertical orthogonalised
  against it (so zero mean bank and grade are assumed). Without the rotation gravity
  leaks about 0.55 m/s^2 into the forward acceleration and the truth heading is off by
  the mount's yaw.
* **Truth.** ECEF positions to ENU around the first truth position (the origin, returned
  in the info); heading is the ENU yaw of the car's forward axis taken from the
  orientation (smooth at any speed, unlike the velocity direction); speed is the ENU
  velocity projected on that axis (signed). The truth is comma's camera position.
* **Chassis.** speed (CAN), four wheel speeds and steering wheel angle (degrees to rad,
  positive left) come from CAN. The car gives no acceleration or yaw rate, so
  ``accel_forward``, ``accel_lateral`` and ``yaw_rate`` are the vehicle-frame IMU's ax, ay
  and gz (so ``yaw_rate`` duplicates the IMU channel), and ``stationary`` is
  ``|speed| < 0.1 m/s``. CAN speed is unsigned: reversing reads positive.
* **GNSS.** z = [east, north, fix speed, course over ground]; the course over ground
  (bearing, clockwise from north, turned into ENU yaw) is the direction of travel, not a
  dual-antenna heading, and is NaN below 0.5 m/s where it is meaningless. The fix reports
  no covariance, DOP or fix type: ``std`` and ``dop`` are NaN and ``solution_type`` is
  UNKNOWN, as the schema says for absent fields (filters treat a NaN component of z as
  unobserved and networks see a presence flag beside a zero). ``num_satellites`` counts
  the raw_gnss_ublox rows of the fix's epoch, matched by GPS time; the median
  pseudorange std of the epoch is returned in the info (the schema has no field for it).

Without a path, the data are looked for in ``$JAXFUSE_COMMA2K19``, then
``<repo>/../shared/data/comma2k19`` and ``./../shared/data/comma2k19``; a folder holding
one route folder holding one segment resolves to that segment.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxfuse.io import geodesy
from jaxfuse.io.resample import (
    DEFAULT_RATE_HZ,
    GnssTable,
    assemble_drive,
    decimate_grid,
    estimate_latency,
    fix_rms,
    make_grid,
    resample,
    resample_truth,
    wrap_angle,
)
from jaxfuse.schema import (
    CHASSIS_ACCEL_FORWARD,
    CHASSIS_ACCEL_LATERAL,
    CHASSIS_DIM,
    CHASSIS_SPEED,
    CHASSIS_STATIONARY,
    CHASSIS_STEERING,
    CHASSIS_WHEELS,
    CHASSIS_YAW_RATE,
    IMU_GZ,
    STATIONARY_SPEED,
    Drive,
    Environment,
    SolutionType,
    validate_drive,
)

ENV_VAR = "JAXFUSE_COMMA2K19"
NATIVE_GNSS_RATE_HZ = 10.0
GPS_UTC_LEAP_SECONDS = 18.0  # GPS - UTC from 2017-01-01 on; comma2k19 was recorded in 2018
_GPS_EPOCH_UNIX_S = 315964800.0  # 1980-01-06 in Unix seconds
_SECONDS_PER_WEEK = 604800.0
MIN_COG_SPEED = 0.5  # m/s, below which course over ground is meaningless
_MOUNT_MIN_SPEED = 3.0  # m/s, travel direction used for the mount calibration
DERIVED_CHASSIS = ("stationary", "accel_forward", "accel_lateral", "yaw_rate")

_LOGS = {
    "accelerometer": "processed_log/IMU/accelerometer",
    "gyro": "processed_log/IMU/gyro",
    "speed": "processed_log/CAN/speed",
    "wheel_speed": "processed_log/CAN/wheel_speed",
    "steering": "processed_log/CAN/steering_angle",
    "fix": "processed_log/GNSS/live_gnss_ublox",
}
_RAW_GNSS = "processed_log/GNSS/raw_gnss_ublox"
_POSE = ("frame_times", "frame_positions", "frame_velocities", "frame_orientations")

# FRD (forward, right, down) to FLU (forward, left, up).
_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


class Comma2k19Info(NamedTuple):
    """What the reader found besides the drive.

    Attributes:
      origin: (lat deg, lon deg, alt m) of the ENU origin, the first truth position.
      latency: the fix latency removed, s (0.0 when not compensated).
      latency_estimated: True if ``latency`` was estimated from the data.
      fix_rms_raw: RMS horizontal fix-to-truth distance at the logged times, m.
      fix_rms_compensated: the same after removing ``latency``, m.
      t_initial: boot-clock time of the initial state, s.
      step_times: ``[T]`` boot-clock time of each prediction step, s.
      epoch_times: ``[N]`` boot-clock time of each epoch (latency removed), s.
      predictions_per_update: R.
      mount_rotation: ``[3, 3]`` rotation from the device's FLU axes into the car's.
      pseudorange_std_median: ``[N]`` median raw pseudorange std of each epoch, m (NaN
        where none).
      absent: counts of absent values: GNSS epochs without a fix, epochs without a speed
        heading, and per absent field the epochs (``std``, ``dop``, ``solution_type``,
        ``num_satellites``).
      derived_chassis: chassis channels derived from other sensors, not measured by the car.
    """

    origin: tuple[float, float, float]
    latency: float
    latency_estimated: bool
    fix_rms_raw: float
    fix_rms_compensated: float
    t_initial: float
    step_times: np.ndarray
    epoch_times: np.ndarray
    predictions_per_update: int
    mount_rotation: np.ndarray
    pseudorange_std_median: np.ndarray
    absent: dict[str, int]
    derived_chassis: tuple[str, ...]


class RealDrive(NamedTuple):
    """A drive read from a real log and the reader's :class:`Comma2k19Info`."""

    drive: Drive
    info: Comma2k19Info


def default_path() -> Path:
    """The comma2k19 data folder: ``$JAXFUSE_COMMA2K19`` or the shared sample's folder.

    Raises:
      FileNotFoundError: naming the places tried and the variable.
    """
    env = os.environ.get(ENV_VAR)
    if env:
        candidates = [Path(env)]
    else:
        repo = Path(__file__).resolve().parents[2]
        candidates = [
            repo.parent / "shared" / "data" / "comma2k19",
            Path.cwd().parent / "shared" / "data" / "comma2k19",
        ]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"comma2k19 sample not found at {', '.join(map(str, candidates))}; "
        f"set {ENV_VAR} to a segment folder (or a folder holding one)"
    )


def _segment_folder(path: Path) -> Path:
    """A segment folder from itself or a folder holding exactly one route/segment chain."""
    for _ in range(3):
        if (path / "processed_log").is_dir():
            return path
        children = [p for p in path.iterdir() if p.is_dir()] if path.is_dir() else []
        if len(children) != 1:
            break
        path = children[0]
    raise FileNotFoundError(
        f"{path}: not a comma2k19 segment folder (no processed_log/); set {ENV_VAR} or pass "
        "the segment's path"
    )


def _load(folder: Path, log: str) -> tuple[np.ndarray, np.ndarray]:
    t_file, value_file = folder / log / "t", folder / log / "value"
    if not t_file.is_file() or not value_file.is_file():
        raise FileNotFoundError(f"{folder / log}: missing 't' or 'value'")
    return np.load(t_file).astype(np.float64), np.load(value_file).astype(np.float64)


def _read_raw(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The logs the reader uses, as (t, value) pairs; value arrays are 2-D."""
    logs = {}
    for name, log in _LOGS.items():
        t, value = _load(folder, log)
        logs[name] = (t, value.reshape(t.size, -1))
    if (folder / _RAW_GNSS).is_dir():
        logs["raw_gnss"] = _load(folder, _RAW_GNSS)
    pose = [np.load(folder / "global_pose" / name).astype(np.float64) for name in _POSE]
    logs["pose"] = (pose[0], np.concatenate(pose[1:], axis=-1))
    return logs


def _concatenate(segments: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One route from consecutive segments' logs (they share the boot clock)."""
    logs = {}
    for name in segments[0]:
        if any(name not in s for s in segments):
            continue
        t = np.concatenate([s[name][0] for s in segments])
        value = np.concatenate([s[name][1] for s in segments])
        if np.any(np.diff(t) < 0):
            raise ValueError(f"{name}: times go backwards across segments; pass them in order")
        logs[name] = (t, value)
    return logs


def _mount_rotation(flu_to_enu: np.ndarray, v_enu: np.ndarray) -> np.ndarray:
    """Rotation from the device's FLU axes into the car's (see the module docstring)."""
    v_device = np.einsum("nji,nj->ni", flu_to_enu, v_enu)
    speed = np.linalg.norm(v_device, axis=-1)
    moving = speed > _MOUNT_MIN_SPEED
    if not np.any(moving):
        return np.eye(3)
    forward = v_device[moving].sum(0)  # speed-weighted mean direction
    forward /= np.linalg.norm(forward)
    up = flu_to_enu[moving, 2, :].mean(0)  # ENU up in device coordinates
    up -= (up @ forward) * forward
    up /= np.linalg.norm(up)
    return np.stack([forward, np.cross(up, forward), up])


def _satellites(fix_gps_s, raw) -> tuple[np.ndarray, np.ndarray]:
    """Per fix: raw_gnss_ublox rows of its epoch and their median pseudorange std."""
    num = np.full(fix_gps_s.size, np.nan)
    pr_std = np.full(fix_gps_s.size, np.nan)
    if raw is None or raw[1].size == 0:
        return num, pr_std
    rows = raw[1]
    row_gps = rows[:, 1] * _SECONDS_PER_WEEK + rows[:, 2]
    # Epoch times repeat exactly within an epoch; round to the millisecond to group them.
    epochs, group, counts = np.unique(np.round(row_gps, 3), return_inverse=True, return_counts=True)
    order = np.lexsort((rows[:, 5], group))  # by epoch, then by std within it
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sorted_std = rows[order, 5]
    median = 0.5 * (sorted_std[starts + (counts - 1) // 2] + sorted_std[starts + counts // 2])
    j = np.clip(np.searchsorted(epochs, fix_gps_s), 1, epochs.size - 1)
    j = np.where(np.abs(epochs[j - 1] - fix_gps_s) < np.abs(epochs[j] - fix_gps_s), j - 1, j)
    matched = np.abs(epochs[j] - fix_gps_s) < 0.05
    num[matched] = counts[j[matched]]
    pr_std[matched] = median[j[matched]]
    return num, pr_std


def _truth(pose: np.ndarray, mount_calibration: bool):
    """(origin, truth [M, 4] in ENU, mount rotation) from global_pose rows [M, 10]."""
    positions, velocities, quaternions = pose[:, :3], pose[:, 3:6], pose[:, 6:10]
    origin = tuple(float(a) for a in geodesy.ecef_to_geodetic(positions[0]))
    ecef_to_enu = geodesy.ecef_to_enu_rotation(origin[0], origin[1])
    truth_enu = geodesy.ecef_to_enu(positions, *origin)
    v_enu = velocities @ ecef_to_enu.T
    # Device FLU axes into ENU, per truth sample.
    flu_to_enu = ecef_to_enu @ geodesy.quaternion_to_matrix(quaternions) @ _FRD_TO_FLU
    mount = _mount_rotation(flu_to_enu, v_enu) if mount_calibration else np.eye(3)
    forward = flu_to_enu @ mount[0]  # the car's forward axis in ENU, [M, 3]
    state = np.stack(
        [
            truth_enu[:, 0],
            truth_enu[:, 1],
            np.sum(v_enu * forward, axis=-1),
            np.arctan2(forward[:, 1], forward[:, 0]),
        ],
        axis=-1,
    )
    return origin, state, mount


def _frames(logs, steps: np.ndarray, mount: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IMU ``[T, 6]`` in the car's frame and chassis ``[T, 10]`` on the step times."""
    speed_t, speed = logs["speed"]
    imu_t, accel = logs["accelerometer"]
    gyro_t, gyro = logs["gyro"]
    to_vehicle = mount @ _FRD_TO_FLU
    imu = np.concatenate(
        [
            resample(steps, imu_t, accel) @ to_vehicle.T,
            resample(steps, gyro_t, gyro) @ to_vehicle.T,
        ],
        axis=-1,
    )
    chassis = np.empty((steps.size, CHASSIS_DIM))
    can_speed = resample(steps, speed_t, speed[:, 0])
    chassis[:, CHASSIS_SPEED] = can_speed
    chassis[:, CHASSIS_WHEELS] = resample(steps, *logs["wheel_speed"])
    steer_t, steer = logs["steering"]
    chassis[:, CHASSIS_STEERING] = np.radians(resample(steps, steer_t, steer[:, 0]))
    chassis[:, CHASSIS_STATIONARY] = np.abs(can_speed) < STATIONARY_SPEED
    chassis[:, CHASSIS_ACCEL_FORWARD] = imu[:, 0]
    chassis[:, CHASSIS_ACCEL_LATERAL] = imu[:, 1]
    chassis[:, CHASSIS_YAW_RATE] = imu[:, IMU_GZ]
    return imu, chassis


def _to_drive(
    logs,
    gnss_rate,
    compensate_latency: bool,
    latency: float | None,
    mount_calibration: bool,
    rate_hz: float,
) -> RealDrive:
    pose_t, pose = logs["pose"]
    origin, truth_state, mount = _truth(pose, mount_calibration)

    fix_t_logged, fix = logs["fix"]
    fix_utc_s = fix[:, 3] / 1000.0
    fix_t = fix_utc_s + np.median(fix_t_logged - fix_utc_s)
    order = np.argsort(fix_t, kind="stable")
    fix, fix_t, fix_utc_s = fix[order], fix_t[order], fix_utc_s[order]
    fix_enu = geodesy.geodetic_to_enu(fix[:, 0], fix[:, 1], fix[:, 4], *origin)
    if not compensate_latency:
        shift = 0.0
    elif latency is None:
        shift = estimate_latency(fix_t, fix_enu, pose_t, truth_state[:, :2])
    else:
        shift = float(latency)
    rms_raw, rms_after = fix_rms(fix_t, fix_enu[:, :2], pose_t, truth_state[:, :2], [0.0, shift])
    fix_t = fix_t - shift

    streams_t = [logs[name][0] for name in ("speed", "wheel_speed", "steering")]
    streams_t += [logs["accelerometer"][0], logs["gyro"][0], pose_t]
    t_lo = max(t[0] for t in streams_t)
    t_hi = min(t[-1] for t in streams_t)
    grid = make_grid(fix_t, t_lo, t_hi, rate_hz=rate_hz, period=1.0 / NATIVE_GNSS_RATE_HZ)
    if gnss_rate != "native":
        factor = round(NATIVE_GNSS_RATE_HZ / float(gnss_rate))
        if factor < 1 or abs(NATIVE_GNSS_RATE_HZ / factor - float(gnss_rate)) > 1e-6:
            raise ValueError(
                f"gnss_rate: expected 'native' or {NATIVE_GNSS_RATE_HZ:g} Hz divided by an "
                f"integer, got {gnss_rate!r}"
            )
        grid = decimate_grid(grid, factor)
    steps = grid.step_times

    imu, chassis = _frames(logs, steps, mount)

    fix_gps_s = fix_utc_s - _GPS_EPOCH_UNIX_S + GPS_UTC_LEAP_SECONDS
    num_sats, pr_std = _satellites(fix_gps_s, logs.get("raw_gnss"))
    cog = wrap_angle(np.pi / 2 - np.radians(fix[:, 5]))
    cog = np.where(fix[:, 2] >= MIN_COG_SPEED, cog, np.nan)
    m = fix_t.size
    table = GnssTable(
        t=fix_t,
        z=np.stack([fix_enu[:, 0], fix_enu[:, 1], fix[:, 2], cog], axis=-1),
        std=np.full((m, 4), np.nan),
        num_satellites=num_sats,
        dop=np.full(m, np.nan),
        solution_type=np.full(m, SolutionType.UNKNOWN),
        environment=np.full(m, Environment.UNKNOWN),
        available=np.ones(m, bool),
        latency=np.zeros(m),  # the fixes are at their measurement times
    )
    drive = validate_drive(
        assemble_drive(grid, imu, chassis, table, resample_truth(grid, pose_t, truth_state))
    )
    present = grid.fix_index >= 0
    pr_std_epochs = np.where(present, pr_std[np.maximum(grid.fix_index, 0)], np.nan)
    g = drive.gnss
    absent = {
        "epochs_without_fix": int(np.sum(~present)),
        "z_psi": int(np.sum(present & np.isnan(g.z[:, 3]))),
        "std": int(np.sum(np.isnan(g.std).all(-1))),
        "dop": int(np.sum(np.isnan(g.dop))),
        "solution_type": int(np.sum(g.solution_type == SolutionType.UNKNOWN)),
        "num_satellites": int(np.sum(np.isnan(g.num_satellites))),
    }
    info = Comma2k19Info(
        origin=origin,
        latency=shift,
        latency_estimated=compensate_latency and latency is None,
        fix_rms_raw=float(rms_raw),
        fix_rms_compensated=float(rms_after),
        t_initial=grid.initial_time,
        step_times=steps,
        epoch_times=grid.epoch_times,
        predictions_per_update=grid.predictions_per_update,
        mount_rotation=mount,
        pseudorange_std_median=pr_std_epochs,
        absent=absent,
        derived_chassis=DERIVED_CHASSIS,
    )
    return RealDrive(drive, info)


def read_comma2k19_route(
    paths: Sequence[str | os.PathLike],
    gnss_rate: str | float = "native",
    compensate_latency: bool = True,
    latency: float | None = None,
    mount_calibration: bool = True,
    rate_hz: float = DEFAULT_RATE_HZ,
) -> RealDrive:
    """Read consecutive segments of one route as one drive.

    Args:
      paths: segment folders in order (``<dongle>|<start>/<n>/``); they share a clock.
      gnss_rate: ``"native"`` (10 Hz, R = 10) or a rate that divides it, e.g. ``5.0``
        (every second fix, R = 20).
      compensate_latency: remove the fix latency (estimated unless ``latency`` is given).
      latency: the fix latency in seconds, to use instead of estimating it.
      mount_calibration: rotate the IMU from the device's axes into the car's.
      rate_hz: the nominal prediction rate, Hz.

    Returns:
      :class:`RealDrive`: the drive (T steps, N epochs, T = N * R) and its info.
    """
    if not paths:
        raise ValueError("paths: expected at least one segment folder")
    segments = [_read_raw(_segment_folder(Path(p))) for p in paths]
    logs = segments[0] if len(segments) == 1 else _concatenate(segments)
    return _to_drive(logs, gnss_rate, compensate_latency, latency, mount_calibration, rate_hz)


def read_comma2k19_segment(
    path: str | os.PathLike | None = None,
    gnss_rate: str | float = "native",
    compensate_latency: bool = True,
    latency: float | None = None,
    mount_calibration: bool = True,
    rate_hz: float = DEFAULT_RATE_HZ,
) -> RealDrive:
    """Read one segment (see :func:`read_comma2k19_route` for the arguments).

    Args:
      path: the segment folder, or a folder holding one route with one segment (the
        shared sample's layout); default :func:`default_path`.

    Returns:
      :class:`RealDrive`.
    """
    folder = _segment_folder(Path(path) if path is not None else default_path())
    return read_comma2k19_route(
        [folder],
        gnss_rate=gnss_rate,
        compensate_latency=compensate_latency,
        latency=latency,
        mount_calibration=mount_calibration,
        rate_hz=rate_hz,
    )
