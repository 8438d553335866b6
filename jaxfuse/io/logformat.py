"""The jaxfuse open log format: one CSV table per sensor stream, plus ``meta.json``.

A log is a directory::

    meta.json    {"format": "jaxfuse-log", "version": 1, ...}       required
    imu.csv      t, ax, ay, az, gx, gy, gz                          required
    chassis.csv  t, speed, wheel_fl, wheel_fr, wheel_rl, wheel_rr,
                 steering_wheel_angle, stationary, accel_forward,
                 accel_lateral, yaw_rate                             required
    gnss.csv     t, x, y, v, psi, std_x, std_y, std_v, std_psi,
                 num_satellites, dop, solution_type
                 [, available, environment]                         required
    truth.csv    t, x, y, v, psi                                    optional

Each CSV has a header row naming its columns (any order; other columns are ignored) and
one row per sample. ``nan`` marks a missing value. Every stream has its own timestamps,
all on one clock, strictly increasing within a file.

Units and frames (SI throughout; the schema's, see :mod:`jaxfuse.schema`):

* ``t``: seconds on the log's clock (any origin).
* IMU: specific force ``ax, ay, az`` in m/s^2 and angular rate ``gx, gy, gz`` in rad/s,
  vehicle frame x forward, y left, z up (a car at rest reads az = +9.8).
* chassis: ``speed`` m/s (negative reversing), wheel speeds m/s (unsigned),
  ``steering_wheel_angle`` rad (positive turning left), ``stationary`` 0/1,
  ``accel_forward``, ``accel_lateral`` m/s^2 (vehicle x, y), ``yaw_rate`` rad/s (about
  vehicle z). A channel the car lacks is a column of ``nan``.
* gnss: ``x, y`` metres east and north of the origin in ``meta.json`` (local ENU),
  ``v`` m/s, ``psi`` rad (ENU yaw, counter-clockwise from east), ``std_*`` the receiver's
  standard deviations in the same units, ``num_satellites``, ``dop`` (horizontal DOP),
  ``solution_type`` an integer :class:`~jaxfuse.schema.SolutionType` (-1 unknown).
  ``nan`` in ``v`` or ``psi`` means not measured (the filters treat it as unobserved),
  ``nan`` in a quality column means not reported. Optional ``available`` (0/1, default
  1: a row that stands for an epoch with no message) and ``environment`` (an integer
  :class:`~jaxfuse.schema.Environment`, default -1).
* truth: ``x, y, v, psi`` as for gnss. Without it the drive's truth is NaN.

``meta.json`` keys: ``format`` ("jaxfuse-log"), ``version`` (1), ``frame`` and ``units``
(informative), ``origin`` ({"lat_deg", "lon_deg", "alt_m"} or null), ``rate_hz`` (the
prediction rate, default 100), ``predictions_per_update`` (R, or null) and ``t_initial``
(the initial state's time, or null).

Reading. A log whose IMU and chassis share timestamps, whose GNSS rows fall on every R-th
of them and whose first step follows ``t_initial`` is already on a prediction grid (the
writer's output): it is read as it is, so a drive written and read back is identical.
Any other log is resampled by :mod:`jaxfuse.io.resample`, as the comma2k19 reader is:
epochs at the GNSS rows' times, ``rate_hz`` predictions between them, IMU, chassis and
truth interpolated. The reader validates: missing files and columns, times that are not
strictly increasing, non-finite values in required columns (every IMU and truth column,
``t``, and ``x, y`` of available GNSS rows) and values out of physical range, which is how
wrong units show (|speed| > 100 m/s suggests km/h, |angle| > 2 pi suggests degrees, a
rate > 10 rad/s suggests deg/s, an acceleration > 100 m/s^2 suggests mm/s^2 or the like).
Every failure raises a ValueError (FileNotFoundError for a missing file) naming the
file, the column and row, what was expected and what was found.

Parquet is not supported yet: pyarrow is not a dependency.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxfuse.io.resample import (
    DEFAULT_RATE_HZ,
    GnssTable,
    Grid,
    assemble_drive,
    fill_missing,
    make_grid,
    resample,
    resample_truth,
)
from jaxfuse.schema import (
    CHASSIS_ACCEL_FORWARD,
    CHASSIS_ACCEL_LATERAL,
    CHASSIS_CHANNELS,
    CHASSIS_SPEED,
    CHASSIS_STATIONARY,
    CHASSIS_STEERING,
    CHASSIS_WHEELS,
    CHASSIS_YAW_RATE,
    IMU_CHANNELS,
    MAX_ACCEL,
    MAX_ANGLE,
    MAX_RATE,
    MAX_SPEED,
    MAX_STEERING,
    STATE_NAMES,
    STATIONARY_SPEED,
    Drive,
    Environment,
    GnssEpochs,
    InputWarning,
    SensorFrames,
    SolutionType,
    predictions_per_update,
    validate_drive,
)

FORMAT_NAME = "jaxfuse-log"
FORMAT_VERSION = 1
IMU_COLUMNS = ("t", *IMU_CHANNELS)
CHASSIS_COLUMNS = ("t", *CHASSIS_CHANNELS)
GNSS_COLUMNS = (
    "t",
    "x",
    "y",
    "v",
    "psi",
    "std_x",
    "std_y",
    "std_v",
    "std_psi",
    "num_satellites",
    "dop",
    "solution_type",
)
GNSS_OPTIONAL_COLUMNS = ("available", "environment")
TRUTH_COLUMNS = ("t", *STATE_NAMES)

_TIME_FORMAT = "%.17g"  # float64 times, exact
_VALUE_FORMAT = "%.9g"  # float32 values, exact
_INT_FORMAT = "%d"

# (file, column) -> (limit on |value|, unit, what exceeding it suggests)
_RANGES = {
    **{("imu.csv", c): (MAX_ACCEL, "m/s^2", "not m/s^2") for c in ("ax", "ay", "az")},
    **{("imu.csv", c): (MAX_RATE, "rad/s", "deg/s") for c in ("gx", "gy", "gz")},
    **{
        ("chassis.csv", c): (MAX_SPEED, "m/s", "km/h")
        for c in ("speed", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
    },
    ("chassis.csv", "steering_wheel_angle"): (MAX_STEERING, "rad", "degrees"),
    ("chassis.csv", "accel_forward"): (MAX_ACCEL, "m/s^2", "not m/s^2"),
    ("chassis.csv", "accel_lateral"): (MAX_ACCEL, "m/s^2", "not m/s^2"),
    ("chassis.csv", "yaw_rate"): (MAX_RATE, "rad/s", "deg/s"),
    ("gnss.csv", "v"): (MAX_SPEED, "m/s", "km/h"),
    ("gnss.csv", "psi"): (MAX_ANGLE, "rad", "degrees"),
    ("gnss.csv", "std_psi"): (MAX_ANGLE, "rad", "degrees"),
    ("truth.csv", "v"): (MAX_SPEED, "m/s", "km/h"),
    ("truth.csv", "psi"): (MAX_ANGLE, "rad", "degrees"),
}


class LogMeta(NamedTuple):
    """The contents of ``meta.json`` (see the module docstring)."""

    origin: dict | None
    rate_hz: float
    predictions_per_update: int | None
    t_initial: float | None


def write_drive(
    drive: Drive,
    path: str | os.PathLike,
    origin: dict | None = None,
    t_initial: float = 0.0,
) -> Path:
    """Write one (unbatched) drive as a log directory that :func:`read_drive` reads back.

    Args:
      drive: a drive with ``T`` steps and ``N`` epochs (no leading batch axes).
      path: the directory, created if needed; existing files of the log are replaced.
      origin: the ENU origin, ``{"lat_deg", "lon_deg", "alt_m"}``, or None.
      t_initial: clock time of the initial state, s; step k is at t_initial + sum(dt[:k+1]).

    Returns:
      The directory's path.
    """
    frames = SensorFrames(*(np.asarray(a) for a in drive.frames))
    gnss = GnssEpochs(*(np.asarray(a) for a in drive.gnss))
    if frames.dt.ndim != 1:
        raise ValueError(f"drive: expected one unbatched drive, got dt of shape {frames.dt.shape}")
    r = predictions_per_update(drive)
    times = t_initial + np.cumsum(frames.dt.astype(np.float64))
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)

    def write(name, columns, table, formats):
        np.savetxt(
            out / name, table, fmt=formats, delimiter=",", header=",".join(columns), comments=""
        )

    floats = lambda k: [_TIME_FORMAT] + [_VALUE_FORMAT] * k
    write("imu.csv", IMU_COLUMNS, np.column_stack([times, frames.imu]), floats(len(IMU_CHANNELS)))
    write(
        "chassis.csv",
        CHASSIS_COLUMNS,
        np.column_stack([times, frames.chassis]),
        floats(len(CHASSIS_CHANNELS)),
    )
    gnss_table = np.column_stack(
        [
            times[r - 1 :: r],
            gnss.z,
            gnss.std,
            gnss.num_satellites,
            gnss.dop,
            gnss.solution_type,
            gnss.available,
            np.asarray(drive.environment),
        ]
    )
    write(
        "gnss.csv",
        GNSS_COLUMNS + GNSS_OPTIONAL_COLUMNS,
        gnss_table,
        floats(10) + [_INT_FORMAT] * 3,
    )
    truth = np.concatenate([np.asarray(drive.initial_state)[None], np.asarray(drive.truth)])
    write(
        "truth.csv",
        TRUTH_COLUMNS,
        np.column_stack([np.concatenate([[t_initial], times]), truth]),
        floats(len(STATE_NAMES)),
    )
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "frame": "vehicle x forward, y left, z up; world local ENU (m) around origin",
        "units": "SI: s, m, m/s, m/s^2, rad, rad/s",
        "origin": origin,
        "rate_hz": float(1.0 / np.median(frames.dt)),
        "predictions_per_update": r,
        "t_initial": float(t_initial),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


def read_meta(path: str | os.PathLike) -> LogMeta:
    """Read and check a log's ``meta.json``."""
    file = Path(path) / "meta.json"
    if not file.is_file():
        raise FileNotFoundError(f"{file}: missing; a {FORMAT_NAME} log needs meta.json")
    try:
        meta = json.loads(file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{file}: not valid JSON ({error})") from error
    if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{file}: expected format {FORMAT_NAME!r} version {FORMAT_VERSION}, got "
            f"format {meta.get('format')!r} version {meta.get('version')!r}"
        )
    r = meta.get("predictions_per_update")
    t_initial = meta.get("t_initial")
    return LogMeta(
        origin=meta.get("origin"),
        rate_hz=float(meta.get("rate_hz") or DEFAULT_RATE_HZ),
        predictions_per_update=None if r is None else int(r),
        t_initial=None if t_initial is None else float(t_initial),
    )


def _read_table(
    folder: Path,
    name: str,
    columns: tuple[str, ...],
    finite: tuple[str, ...],
    optional: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """Columns of one CSV by name, validated.

    Args:
      folder: the log directory.
      name: the file's name.
      columns: the columns it must have.
      finite: those of them that must be finite (the others may be NaN, never inf).
      optional: columns read where present.

    Returns:
      Column name to ``[rows]`` float64 values.
    """
    file = folder / name
    if not file.is_file():
        raise FileNotFoundError(f"{file}: missing; a {FORMAT_NAME} log needs {name}")
    with file.open() as f:
        header = [c.strip() for c in f.readline().strip().split(",")]
    missing = [c for c in columns if c not in header]
    if missing:
        raise ValueError(f"{file}: missing column(s) {', '.join(missing)}; header is {header}")
    try:
        data = np.loadtxt(file, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"{file}: not a table of numbers ({error})") from error
    if data.shape[0] == 0:
        raise ValueError(f"{file}: expected at least one row, got none")
    if data.shape[1] != len(header):
        raise ValueError(
            f"{file}: expected {len(header)} values per row (the header), got {data.shape[1]}"
        )
    table = {c: data[:, header.index(c)] for c in header if c in columns + optional}
    for column, values in table.items():
        bad = ~np.isfinite(values) if column in finite else np.isinf(values)
        if np.any(bad):
            row = int(np.argmax(bad))
            raise ValueError(
                f"{file}: column {column}: expected finite values, got {values[row]} at data "
                f"row {row + 1}"
            )
        limit = _RANGES.get((name, column))
        if limit is not None:
            bound, unit, hint = limit
            over = np.abs(values) > bound
            if np.any(over):
                row = int(np.argmax(over))
                raise ValueError(
                    f"{file}: column {column}: expected |value| <= {bound:.4g} {unit}, got "
                    f"{values[row]} at data row {row + 1} (are the units {hint}?)"
                )
    steps = np.diff(table["t"])
    if np.any(steps <= 0):
        row = int(np.argmax(steps <= 0)) + 1
        raise ValueError(
            f"{file}: column t: expected strictly increasing times, got t={table['t'][row]} at "
            f"data row {row + 1} after t={table['t'][row - 1]} at data row {row}"
        )
    return table


def _check_gnss(file: Path, table: dict[str, np.ndarray]) -> np.ndarray:
    """Availability of each GNSS row, after checking positions and labels."""
    available = table.get("available", np.ones_like(table["t"]))
    if not np.all((available == 0) | (available == 1)):
        row = int(np.argmax((available != 0) & (available != 1)))
        raise ValueError(
            f"{file}: column available: expected 0 or 1, got {available[row]} at data row {row + 1}"
        )
    available = available.astype(bool)
    checks = (
        ("solution_type", [int(s) for s in SolutionType]),
        ("environment", [int(e) for e in Environment]),
    )
    for column, allowed in checks:
        if column in table and not np.all(np.isin(table[column], allowed)):
            row = int(np.argmax(~np.isin(table[column], allowed)))
            raise ValueError(
                f"{file}: column {column}: expected one of {allowed}, got {table[column][row]} "
                f"at data row {row + 1}"
            )
    for column in ("std_x", "std_y", "std_v", "std_psi", "num_satellites", "dop"):
        if np.any(table[column] < 0):
            row = int(np.argmax(table[column] < 0))
            raise ValueError(
                f"{file}: column {column}: expected >= 0 or nan, got {table[column][row]} at "
                f"data row {row + 1}"
            )
    return available


def _aligned_grid(meta: LogMeta, imu_t, chassis_t, gnss_t) -> Grid | None:
    """The log's own prediction grid when it is already on one (see the module docstring)."""
    r = meta.predictions_per_update
    if (
        r is None
        or meta.t_initial is None
        or imu_t.size % r
        or not np.array_equal(imu_t, chassis_t)
    ):
        return None
    if meta.t_initial >= imu_t[0]:
        return None
    epoch_times = imu_t[r - 1 :: r]
    slot = np.searchsorted(epoch_times, gnss_t)
    slot_clipped = np.minimum(slot, epoch_times.size - 1)
    if not np.array_equal(epoch_times[slot_clipped], gnss_t):
        return None
    fix_index = np.full(epoch_times.size, -1, np.int64)
    fix_index[slot_clipped] = np.arange(gnss_t.size)
    return Grid(imu_t, meta.t_initial, epoch_times, fix_index, r)


def read_drive(path: str | os.PathLike) -> Drive:
    """Read and validate a log directory (see the module docstring) into a :class:`Drive`.

    Args:
      path: the log directory.

    Returns:
      The drive on the log's own grid or resampled onto a ``rate_hz`` grid with epochs at
      the GNSS rows' times.

    Raises:
      FileNotFoundError: a required file is missing.
      ValueError: a column is missing or a value fails validation (the message says which
        file, column and row, and what was expected).
    """
    folder = Path(path)
    meta = read_meta(folder)
    imu = _read_table(folder, "imu.csv", IMU_COLUMNS, ("t",))
    chassis = _read_table(folder, "chassis.csv", CHASSIS_COLUMNS, ("t",))
    gnss = _read_table(
        folder, "gnss.csv", GNSS_COLUMNS, ("t", "solution_type"), GNSS_OPTIONAL_COLUMNS
    )
    has_truth = (folder / "truth.csv").is_file()
    truth = _read_table(folder, "truth.csv", TRUTH_COLUMNS, TRUTH_COLUMNS) if has_truth else None
    available = _check_gnss(folder / "gnss.csv", gnss)

    grid = _aligned_grid(meta, imu["t"], chassis["t"], gnss["t"])
    if grid is None:
        streams = [imu["t"], chassis["t"]] + ([truth["t"]] if truth is not None else [])
        t_lo = max(t[0] for t in streams)
        t_hi = min(t[-1] for t in streams)
        grid = make_grid(gnss["t"], t_lo, t_hi, rate_hz=meta.rate_hz)

    steps = grid.step_times
    imu_samples = fill_missing(
        imu["t"], np.column_stack([imu[c] for c in IMU_CHANNELS]), IMU_CHANNELS,
        str(folder / "imu.csv"),
    )
    empty = ~np.isfinite(imu_samples).any(axis=0)
    if empty.any():
        raise ValueError(f"{folder / 'imu.csv'}: column {IMU_CHANNELS[int(np.argmax(empty))]}: "
                         f"expected at least one finite sample, got none")
    chassis_samples = fill_missing(
        chassis["t"], np.column_stack([chassis[c] for c in CHASSIS_CHANNELS]), CHASSIS_CHANNELS,
        str(folder / "chassis.csv"),
    )
    imu_values = resample(steps, imu["t"], imu_samples)
    chassis_values = derive_missing_chassis(
        imu_values, resample(steps, chassis["t"], chassis_samples), str(folder / "chassis.csv")
    )
    if truth is not None:
        truth_state = np.column_stack([truth[c] for c in STATE_NAMES])
        truth_values = resample_truth(grid, truth["t"], truth_state)
    else:
        truth_values = np.full((steps.size + 1, len(STATE_NAMES)), np.nan)
    m = gnss["t"].size
    table = GnssTable(
        t=gnss["t"],
        z=np.column_stack([gnss[c] for c in ("x", "y", "v", "psi")]),
        std=np.column_stack([gnss[c] for c in ("std_x", "std_y", "std_v", "std_psi")]),
        num_satellites=gnss["num_satellites"],
        dop=gnss["dop"],
        solution_type=gnss["solution_type"].astype(np.int64),
        environment=gnss.get("environment", np.full(m, Environment.UNKNOWN)).astype(np.int64),
        available=available,
    )
    return validate_drive(assemble_drive(grid, imu_values, chassis_values, table, truth_values))


def derive_missing_chassis(imu: np.ndarray, chassis: np.ndarray, source: str) -> np.ndarray:
    """Fill the chassis channels a car lacks (all-NaN columns) from the others, with an
    :class:`~jaxfuse.schema.InputWarning` listing them.

    Accelerations and yaw rate come from the IMU (ax, ay, gz), missing wheel speeds from
    |speed| and a missing speed from the mean wheel speed (unsigned), the stationary flag
    from |speed| < ``STATIONARY_SPEED``, and a missing steering angle is zero.

    Args:
      imu: ``[T, 6]`` IMU on the steps.
      chassis: ``[T, 10]`` chassis on the steps, NaN columns for absent channels.
      source: the file, for messages.

    Raises:
      ValueError: neither the speed nor all four wheel speeds are present (the control
        needs a speed).
    """
    chassis = np.array(chassis, np.float64)
    missing = ~np.isfinite(chassis).all(axis=0)
    wheels = chassis[:, CHASSIS_WHEELS]
    if missing[CHASSIS_SPEED]:
        if missing[CHASSIS_WHEELS].any():
            raise ValueError(f"{source}: column speed: expected the speed or all four wheel "
                             f"speeds, got neither")
        chassis[:, CHASSIS_SPEED] = wheels.mean(axis=1)
    speed = chassis[:, CHASSIS_SPEED]
    sources = {
        CHASSIS_ACCEL_FORWARD: imu[:, 0],
        CHASSIS_ACCEL_LATERAL: imu[:, 1],
        CHASSIS_YAW_RATE: imu[:, 5],
        CHASSIS_STATIONARY: (np.abs(speed) < STATIONARY_SPEED).astype(np.float64),
        CHASSIS_STEERING: np.zeros_like(speed),
        **{i: np.abs(speed) for i in range(CHASSIS_WHEELS.start, CHASSIS_WHEELS.stop)},
    }
    for channel, values in sources.items():
        if missing[channel]:
            chassis[:, channel] = values
    if missing.any():
        names = [CHASSIS_CHANNELS[i] for i in np.flatnonzero(missing)]
        warnings.warn(f"{source}: channel(s) {', '.join(names)} absent; derived (see "
                      f"derive_missing_chassis)", InputWarning, stacklevel=2)
    return chassis
