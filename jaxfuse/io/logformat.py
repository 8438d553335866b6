"""The jaxfuse open log format: one table per sensor stream, plus ``meta.json``.

A log is a directory::

    meta.json    {"format": "jaxfuse-log", "version": 1, ...}       required
    imu.csv      t, ax, ay, az, gx, gy, gz                          required
    chassis.csv  t, speed, wheel_fl, wheel_fr, wheel_rl, wheel_rr,
                 steering_wheel_angle, stationary, accel_forward,
                 accel_lateral, yaw_rate                             required
    gnss.csv     t, x, y, v, psi, std_x, std_y, std_v, std_psi,
                 num_satellites, dop, solution_type
                 [, available, environment, latency]                required
    truth.csv    t, x, y, v, psi                                    optional

Each table is a CSV file (the default) or a Parquet file of the same name and columns
(``imu.parquet``, ...; reading or writing one needs pyarrow, ``pip install -e
".[parquet]"``). A log may mix the two, one file per stream (both ``imu.csv`` and
``imu.parquet`` is refused as ambiguous). A CSV has a header row naming its columns; in
either kind columns come in any order and other columns are ignored, one row per sample.
``nan`` or an empty cell (a null in Parquet) marks a missing value. Every stream has its
own timestamps, all on one clock, strictly increasing within a file.

Units and frames (SI throughout; the schema's, see :mod:`jaxfuse.schema`):

* ``t``: seconds on the log's clock (any origin).
* IMU: specific force ``ax, ay, az`` in m/s^2 and angular rate ``gx, gy, gz`` in rad/s,
  vehicle frame x forward, y left, z up (a car at rest reads az = +9.8).
* chassis: ``speed`` m/s (negative reversing), wheel speeds m/s (unsigned),
  ``steering_wheel_angle`` rad (positive turning left), ``stationary`` 0/1,
  ``accel_forward``, ``accel_lateral`` m/s^2 (vehicle x, y), ``yaw_rate`` rad/s (about
  vehicle z). A channel the car lacks is a column of ``nan`` (see
  :func:`derive_missing_chassis`).
* gnss: ``x, y`` metres east and north of the origin in ``meta.json`` (local ENU),
  ``v`` m/s, ``psi`` rad (ENU yaw, counter-clockwise from east), ``std_*`` the receiver's
  standard deviations in the same units, ``num_satellites``, ``dop`` (horizontal DOP),
  ``solution_type`` an integer :class:`~jaxfuse.schema.SolutionType` (-1 or ``nan``:
  not reported). ``nan`` in ``v`` or ``psi`` means not measured (the filters treat it as
  unobserved), ``nan`` in a quality column means not reported. Optional ``available``
  (0/1, default 1: a row that stands for an epoch with no message), ``environment`` (an
  integer :class:`~jaxfuse.schema.Environment`, -1 or ``nan`` unknown) and ``latency``
  (the fix's age at its ``t``, s, in [0, 1]; ``nan`` only on rows with ``available`` 0).
  Rows stay at their ``t``: the latency is data for the filters, which compare each fix
  with their prediction ``latency`` s before its epoch.
* truth: ``x, y, v, psi`` as for gnss. Without it the drive's truth is NaN. A reference
  system's dropouts, as rows with ``nan`` (left out, with an InputWarning) or as missing
  rows, are gaps: the truth is NaN inside any interval above 3 times its median and
  0.25 s (:func:`jaxfuse.io.resample.truth_gaps`), not interpolated across, and those
  steps are not scored.

``meta.json`` keys: ``format`` ("jaxfuse-log"), ``version`` (1), ``frame`` and ``units``
(informative), ``origin`` ({"lat_deg", "lon_deg", "alt_m"} or null), ``rate_hz`` (the
prediction rate, default 100), ``predictions_per_update`` (R, or null), ``t_initial``
(the initial state's time, or null) and ``gnss_latency_s`` (optional: how old every fix
is at its ``t``, s, in [0, 1], or null).

Fix latency, in order: the gnss table's ``latency`` column (per row; meta.json must then
not give ``gnss_latency_s`` too); else ``gnss_latency_s`` on every epoch; else, where the
log has a truth, the latency estimated from it with
:func:`jaxfuse.io.resample.estimate_latency` (as the comma2k19 reader does), clipped to
[0, 0.4] s (the search range) and announced in an :class:`~jaxfuse.schema.InputWarning`
naming the file and the value; else 0, with an InputWarning that it is unknown. The
source is in :attr:`LogInfo.latency_source` (:func:`read_log`). :func:`write_drive`
writes ``gnss_latency_s`` when the drive's latency is one value on every epoch and the
``latency`` column otherwise.

Reading. A log whose IMU and chassis share timestamps, whose GNSS rows fall on every R-th
of them and whose first step follows ``t_initial`` is already on a prediction grid (the
writer's output): it is read as it is, so a drive written and read back is identical.
Any other log is resampled by :mod:`jaxfuse.io.resample`, as the comma2k19 reader is:
epochs at the GNSS rows' times, ``rate_hz`` predictions between them (a gap of 1.5 GNSS
periods, give or take float noise, is always two cycles, see
:func:`jaxfuse.io.resample.gap_periods`), IMU, chassis and truth interpolated.

Read for a model (``read_log(path, cycle)``, as ``evaluate --drive`` and ``train.py
--logs`` do), a GNSS rate that is neither a whole multiple nor a whole fraction of the
model's cycle (a 4 Hz or 8 Hz receiver for a 5 Hz model) gets cycles of every k-th fix or
of 1/m of a fix period, within a factor sqrt(2) of the model's
(:func:`jaxfuse.io.resample.model_cycle`), each split into the model's R steps: dt follows
the cycle (12.5 ms for 4 Hz), as it follows a receiver whose fix times jitter. A log on a
grid of its own whose R the model's cannot be brought to exactly is resampled so too.

Validation. The reader refuses, with a ValueError (FileNotFoundError for a missing file,
ImportError for a Parquet file without pyarrow) naming the file, the column and row, what
was expected and what was found:

* missing files and columns, cells that are not numbers, times that are not strictly
  increasing, non-finite values in required columns (``t``; NaN IMU and chassis samples
  are interpolated and NaN truth rows left out, see below), infinite values anywhere;
* values out of physical range, which is how wrong units show (|speed| > 100 m/s
  suggests km/h, |angle| > 2 pi suggests degrees, a rate > 10 rad/s suggests deg/s, an
  acceleration > 100 m/s^2 suggests mm/s^2 or the like); a gnss or truth ``psi`` beyond
  2 pi is read as a yaw in rad integrated over turns where it shows it
  (:func:`_wrap_unwrapped_heading`: no jumps between rows, turns as the gyro does and,
  wrapped, follows the direction of travel; wrapped with an InputWarning), else refused
  as degrees;
* gnss or truth ``x, y`` in other units than metres (:func:`_check_position_units`): a
  track, summed over chords of about 5 s, outside 1/3 to 3 times the distance the chassis
  speed drives over the same stretches (degrees of latitude and longitude read about
  1e-5 of it, millimetres 1000);
* a chassis ``speed`` (or a wheel speed) in km/h below 100 km/h: over the moving part of
  the drive (reference above 1 m/s, at least 10 samples) its median ratio to the GNSS
  speed, the truth speed or the other chassis speeds (wheels for ``speed``, ``speed``
  for a wheel) lies in [3.0, 4.3], about the 3.6 of km/h to m/s;
* an IMU or chassis stream sampled below :data:`MIN_RATE_HZ` (a 5 Hz IMU, say; their
  channels follow the car's motion, slower than 2 Hz, so a 10 to 50 Hz stream
  interpolates well):
  interpolating it onto the grid would invent the motion between its samples, so it is
  refused rather than silently smoothed (set ``rate_hz`` in meta.json to a rate the
  streams support); times in milliseconds, microseconds or nanoseconds fail this check
  first, and the message names the unit that would give the stream a sensor's rate;
* IMU or chassis channels in another frame convention where the drive shows it plainly
  (:func:`_check_frames`): a median az below half of g (z down, as NED and FRD IMUs
  have it, gravity on another axis, or taken out as a simulator's linear acceleration),
  a gz or chassis ``yaw_rate`` whose turns run against the truth's heading (the GNSS
  course without a truth; correlation below -0.7 over at least 1 rad of turning), an ax
  against the chassis speed's change (below -0.7 over at least 5 m/s of change), or a gz
  or ``yaw_rate`` that turns with that heading but more than 3 times as far or less than
  a third (deg/s: 57 times);
* a gnss or truth ``psi`` that is not the ENU yaw of the rows' own direction of travel
  (:func:`_check_heading_convention`, over 20 m and 10 m driven above 3 m/s): pi/2
  minus it (a compass bearing, or x and y swapped) or a constant offset beyond 0.3 rad;
* fixes on another clock than the truth's, where the latency estimate shows it: at the
  edge of its range, and more than a second away the fixes match the truth at under half
  the RMS (GPS time against UTC, 18 s);
* a ``gnss_latency_s`` or ``latency`` outside [0, 1] s, ``solution_type`` or
  ``environment`` outside their enums, negative std, satellites or DOP, ``available``
  other than 0/1.

It repairs, with an :class:`~jaxfuse.schema.InputWarning` naming the file: NaN IMU and
chassis samples (interpolated and counted, :func:`jaxfuse.io.resample.fill_missing`),
absent chassis channels (derived, :func:`derive_missing_chassis`), an available GNSS
row whose ``x`` or ``y`` is NaN: it is read as an epoch with no message (the warning
names the column and the first data row; the schema's own check would only name an
epoch index), and a receiver that reports no course on any row: its course is derived
from the track of its fixes (:mod:`jaxfuse.io.course`; :attr:`LogInfo.course_source`).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxfuse.io.course import MIN_PATH_M, WINDOW_S, course_from_fixes
from jaxfuse.io.resample import (
    DEFAULT_RATE_HZ,
    LATENCY_SEARCH,
    GnssTable,
    Grid,
    assemble_drive,
    estimate_latency,
    fill_missing,
    fix_rms,
    make_grid,
    model_cycle,
    resample,
    resample_truth,
    thin_fixes,
    whole_ratio,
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
    GRAVITY,
    IMU_CHANNELS,
    IMU_GZ,
    MAX_ACCEL,
    MAX_ANGLE,
    MAX_LATENCY,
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
    refuse_first,
    validate_drive,
)

FORMAT_NAME = "jaxfuse-log"
FORMAT_VERSION = 1
FILE_FORMATS = ("csv", "parquet")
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
GNSS_OPTIONAL_COLUMNS = ("available", "environment", "latency")
TRUTH_COLUMNS = ("t", *STATE_NAMES)
_INT_COLUMNS = ("solution_type", "available", "environment")

# IMU and chassis channels carry the car's motion, whose bandwidth is below ~2 Hz; many
# buses send the chassis at 10 to 50 Hz, and simulators step their IMU at 10 to 20 Hz.
# Three city drives' 50 Hz chassis thinned to 10 Hz and interpolated: position RMSE 3.142
# against 3.143 m (learned filter), 2.187 against 2.188 m (tuned EKF); their 200 Hz IMU
# thinned to 10 Hz: 3.751 / 3.138 / 4.222 against 3.748 / 3.137 / 4.217 m (learned
# filter), 2.064 / 1.524 / 2.708 against 2.063 / 1.523 / 2.704 m (tuned EKF). Slower
# streams are refused.
MIN_RATE_HZ = 10.0
KMH_PER_MS = 3.6
_KMH_RATIO = (3.0, 4.3)  # a speed column this many times its reference reads km/h
_MOVING_SPEED = 1.0  # m/s: reference speeds above it are the moving part of the drive
_MIN_MOVING = 10  # samples, fewer make no conclusion
_LATENCY_CLIP = (0.0, float(LATENCY_SEARCH[-1]))  # s, an estimate is clipped to this
_MIN_LATENCY_FIXES = 10  # fixes inside the truth needed to estimate the latency
_MIN_LATENCY_SPREAD = 0.05  # m of RMS change over the search: flatter is no estimate

_TIME_FORMAT = "%.17g"  # float64 times, exact
_VALUE_FORMAT = "%.9g"  # float32 values, exact
_INT_FORMAT = "%d"

# (stream, column) -> (limit on |value|, unit, what exceeding it suggests)
_RANGES = {
    **{("imu", c): (MAX_ACCEL, "m/s^2", "not m/s^2") for c in ("ax", "ay", "az")},
    **{("imu", c): (MAX_RATE, "rad/s", "deg/s") for c in ("gx", "gy", "gz")},
    **{
        ("chassis", c): (MAX_SPEED, "m/s", "km/h")
        for c in ("speed", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
    },
    ("chassis", "steering_wheel_angle"): (MAX_STEERING, "rad", "degrees"),
    ("chassis", "accel_forward"): (MAX_ACCEL, "m/s^2", "not m/s^2"),
    ("chassis", "accel_lateral"): (MAX_ACCEL, "m/s^2", "not m/s^2"),
    ("chassis", "yaw_rate"): (MAX_RATE, "rad/s", "deg/s"),
    ("gnss", "v"): (MAX_SPEED, "m/s", "km/h"),
    ("gnss", "std_psi"): (MAX_ANGLE, "rad", "degrees"),
    ("truth", "v"): (MAX_SPEED, "m/s", "km/h"),
}


class LogMeta(NamedTuple):
    """The contents of ``meta.json`` (see the module docstring).

    Attributes:
      origin: the ENU origin ``{"lat_deg", "lon_deg", "alt_m"}``, or None.
      rate_hz: the prediction rate, Hz.
      predictions_per_update: R of a log already on a grid, or None.
      t_initial: the initial state's time, s, or None.
      gnss_latency_s: every fix's age at its time, s, or None where not given.
    """

    origin: dict | None
    rate_hz: float
    predictions_per_update: int | None
    t_initial: float | None
    gnss_latency_s: float | None = None


class LogInfo(NamedTuple):
    """What :func:`read_log` found besides the drive.

    Attributes:
      meta: the log's :class:`LogMeta`.
      files: stream name ("imu", "chassis", "gnss", "truth") to the file read.
      latency_source: where ``gnss.latency`` came from: "column" (the gnss table's
        ``latency``), "meta" (``gnss_latency_s``), "estimated" (from the truth) or
        "unknown" (taken as 0).
      gnss_latency_s: the latency used on every epoch, s; NaN for a per-row column.
      t_initial: clock time of the initial state, s.
      step_times: ``[T]`` clock time of each prediction step, s.
      epoch_times: ``[N]`` clock time of each epoch (the fixes' stamps), s.
      predictions_per_update: R.
      course_source: where ``gnss.z``'s course came from: "receiver" (the gnss table's
        ``psi``), "derived" (from the track of the fixes, the receiver reporting none:
        :mod:`jaxfuse.io.course`) or "none" (neither).
      position_offset: (east, north) m taken off every x and y of the log (the drive's
        frame starts there), so that float32 keeps millimetres; add it back to map an
        estimate to the log's frame. (0, 0) for positions within
        :data:`MAX_PLAIN_POSITION_M` of the origin.
    """

    meta: LogMeta
    files: dict[str, Path]
    latency_source: str
    gnss_latency_s: float
    t_initial: float
    step_times: np.ndarray
    epoch_times: np.ndarray
    predictions_per_update: int
    course_source: str = "receiver"
    position_offset: tuple[float, float] = (0.0, 0.0)


class LogDrive(NamedTuple):
    """A drive read from an open-format log and the reader's :class:`LogInfo`."""

    drive: Drive
    info: LogInfo


def _pyarrow(file: Path, action: str = "reading"):
    """(pyarrow, pyarrow.parquet), or an ImportError saying how to install them."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as error:
        raise ImportError(
            f"{file}: {action} Parquet needs pyarrow, which is not installed; install the "
            f'optional extra with pip install -e ".[parquet]" (or pip install pyarrow), or '
            f"use CSV"
        ) from error
    return pyarrow, pyarrow.parquet


def write_drive(
    drive: Drive,
    path: str | os.PathLike,
    origin: dict | None = None,
    t_initial: float = 0.0,
    file_format: str = "csv",
) -> Path:
    """Write one (unbatched) drive as a log directory that :func:`read_drive` reads back.

    The fix latency goes into meta.json's ``gnss_latency_s`` when it is one value on every
    epoch, else into the gnss table's ``latency`` column. A drive whose truth and initial
    state are all NaN (read from a log without truth) is written without a truth table.

    Args:
      drive: a drive with ``T`` steps and ``N`` epochs (no leading batch axes).
      path: the directory, created if needed; existing files of the log are replaced
        (including the other format's twin of each table).
      origin: the ENU origin, ``{"lat_deg", "lon_deg", "alt_m"}``, or None.
      t_initial: clock time of the initial state, s; step k is at t_initial + sum(dt[:k+1]).
      file_format: "csv" or "parquet" (needs pyarrow: ``pip install -e ".[parquet]"``).

    Returns:
      The directory's path.
    """
    if file_format not in FILE_FORMATS:
        raise ValueError(f"file_format: expected one of {FILE_FORMATS}, got {file_format!r}")
    frames = SensorFrames(*(np.asarray(a) for a in drive.frames))
    gnss = GnssEpochs(*(np.asarray(a) for a in drive.gnss))
    if frames.dt.ndim != 1:
        raise ValueError(f"drive: expected one unbatched drive, got dt of shape {frames.dt.shape}")
    r = predictions_per_update(drive)
    latency = gnss.latency.astype(np.float64)
    refuse_first("drive.gnss.latency", ~((latency >= 0) & (latency <= MAX_LATENCY)), latency,
                 f"a fix age in [0, {MAX_LATENCY}] s")
    one_latency = bool(latency.size) and bool(np.all(latency == latency[0]))
    out = Path(path)
    if file_format == "parquet":
        pa, pq = _pyarrow(out, "writing")
    out.mkdir(parents=True, exist_ok=True)
    times = t_initial + np.cumsum(frames.dt.astype(np.float64))

    def write(stream, columns, arrays):
        other = "parquet" if file_format == "csv" else "csv"
        (out / f"{stream}.{other}").unlink(missing_ok=True)
        file = out / f"{stream}.{file_format}"
        if file_format == "parquet":
            kinds = {c: np.int32 if c in _INT_COLUMNS else np.float32 for c in columns}
            kinds["t"] = np.float64
            pq.write_table(
                pa.table({c: np.asarray(a).astype(kinds[c]) for c, a in zip(columns, arrays,
                                                                             strict=True)}),
                file,
            )
            return
        formats = [_TIME_FORMAT if c == "t" else _INT_FORMAT if c in _INT_COLUMNS
                   else _VALUE_FORMAT for c in columns]
        np.savetxt(file, np.column_stack(arrays), fmt=formats, delimiter=",",
                   header=",".join(columns), comments="")

    write("imu", IMU_COLUMNS, [times, *frames.imu.T])
    write("chassis", CHASSIS_COLUMNS, [times, *frames.chassis.T])
    gnss_columns = GNSS_COLUMNS + GNSS_OPTIONAL_COLUMNS[: 2 if one_latency else 3]
    gnss_arrays = [
        times[r - 1 :: r],
        *gnss.z.T,
        *gnss.std.T,
        gnss.num_satellites,
        gnss.dop,
        gnss.solution_type,
        gnss.available,
        np.asarray(drive.environment),
    ] + ([] if one_latency else [gnss.latency])
    write("gnss", gnss_columns, gnss_arrays)
    truth = np.concatenate([np.asarray(drive.initial_state)[None], np.asarray(drive.truth)])
    if np.all(np.isnan(truth)):
        for kind in FILE_FORMATS:
            (out / f"truth.{kind}").unlink(missing_ok=True)
    else:
        write("truth", TRUTH_COLUMNS, [np.concatenate([[t_initial], times]), *truth.T])
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "frame": "vehicle x forward, y left, z up; world local ENU (m) around origin",
        "units": "SI: s, m, m/s, m/s^2, rad, rad/s",
        "origin": origin,
        "rate_hz": float(1.0 / np.median(frames.dt)),
        "predictions_per_update": r,
        "t_initial": float(t_initial),
        "gnss_latency_s": float(latency[0]) if one_latency else None,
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
    if not isinstance(meta, dict):
        raise ValueError(f"{file}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{file}: expected format {FORMAT_NAME!r} version {FORMAT_VERSION}, got "
            f"format {meta.get('format')!r} version {meta.get('version')!r}"
        )
    r = meta.get("predictions_per_update")
    t_initial = meta.get("t_initial")
    latency = meta.get("gnss_latency_s")
    if latency is not None:
        number = isinstance(latency, int | float) and not isinstance(latency, bool)
        if not number or not 0.0 <= latency <= MAX_LATENCY:
            raise ValueError(
                f"{file}: gnss_latency_s: expected a fix age in [0, {MAX_LATENCY:g}] s or null, "
                f"got {latency!r} (milliseconds, or a clock offset?)"
            )
    return LogMeta(
        origin=meta.get("origin"),
        rate_hz=float(meta.get("rate_hz") or DEFAULT_RATE_HZ),
        predictions_per_update=None if r is None else int(r),
        t_initial=None if t_initial is None else float(t_initial),
        gnss_latency_s=None if latency is None else float(latency),
    )


def _stream_file(folder: Path, stream: str, required: bool) -> Path | None:
    """The stream's table, ``<stream>.csv`` or ``<stream>.parquet`` (not both)."""
    found = [folder / f"{stream}.{kind}" for kind in FILE_FORMATS]
    found = [f for f in found if f.is_file()]
    if len(found) > 1:
        raise ValueError(
            f"{found[0]} and {found[1]}: both exist; a {FORMAT_NAME} log holds one table per "
            f"stream (remove one)"
        )
    if not found and required:
        raise FileNotFoundError(
            f"{folder / (stream + '.csv')}: missing; a {FORMAT_NAME} log needs {stream}.csv "
            f"(or {stream}.parquet)"
        )
    return found[0] if found else None


def _load_csv(file: Path, wanted: tuple[str, ...]) -> tuple[list[str], dict[str, np.ndarray]]:
    """(header, wanted columns present in it as float64); empty cells are NaN."""
    lines = file.read_text().splitlines()
    header = [c.strip() for c in lines[0].split(",")] if lines else []
    rows = [line for line in lines[1:] if line.strip()]
    if not rows:
        raise ValueError(f"{file}: expected at least one row, got none")
    index = {c: header.index(c) for c in wanted if c in header}
    try:  # fast path: a clean table of numbers
        data = np.loadtxt(rows, delimiter=",", ndmin=2, dtype=np.float64)
        if data.shape[1] == len(header):
            return header, {c: data[:, i] for c, i in index.items()}
    except ValueError:
        pass
    # Slow path: empty cells, text in ignored columns, or an error to locate.
    columns = {c: np.empty(len(rows)) for c in index}
    for k, line in enumerate(rows):
        cells = line.split(",")
        if len(cells) != len(header):
            raise ValueError(
                f"{file}: expected {len(header)} values per row (the header), got "
                f"{len(cells)} at data row {k + 1}"
            )
        for c, i in index.items():
            cell = cells[i].strip()
            try:
                columns[c][k] = float(cell) if cell else np.nan
            except ValueError:
                raise ValueError(
                    f"{file}: column {c}: expected a number (not a table of numbers), got "
                    f"{cell!r} at data row {k + 1}"
                ) from None
    return header, columns


def _load_parquet(file: Path, wanted: tuple[str, ...]) -> tuple[list[str], dict[str, np.ndarray]]:
    """(column names, wanted columns present as float64); nulls are NaN."""
    pa, pq = _pyarrow(file)
    try:
        header = list(pq.read_schema(file).names)
        present = [c for c in wanted if c in header]
        table = pq.read_table(file, columns=present)
    except (pa.ArrowException, OSError) as error:
        raise ValueError(f"{file}: not a readable Parquet file ({error})") from error
    if table.num_rows == 0:
        raise ValueError(f"{file}: expected at least one row, got none")
    columns = {}
    for c in present:
        column = table.column(c)
        try:
            values = column.cast(pa.float64())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as error:
            raise ValueError(
                f"{file}: column {c}: expected numbers, got Parquet type {column.type}"
            ) from error
        columns[c] = np.asarray(values.fill_null(np.nan).to_numpy(), np.float64)
    return header, columns


def _truth_rows(file: Path, truth: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """The truth's complete rows: a row with a NaN (a reference system's dropout) is left
    out with an InputWarning, so the truth has a gap there that is not interpolated
    (:func:`jaxfuse.io.resample.truth_gaps`) and not scored; None if no row is complete."""
    complete = np.all([np.isfinite(truth[c]) for c in STATE_NAMES], axis=0)
    if complete.all():
        return truth
    first = int(np.argmin(complete))
    warnings.warn(f"{file}: {int((~complete).sum())} row(s) with nan (the first: data row "
                  f"{first + 1}) left out: the truth has gaps there, which are not scored",
                  InputWarning, stacklevel=3)
    if complete.sum() < 2:
        return None
    return {c: values[complete] for c, values in truth.items()}


def _read_table(
    file: Path,
    stream: str,
    columns: tuple[str, ...],
    finite: tuple[str, ...],
    optional: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """Columns of one table by name, validated.

    Args:
      file: the table, CSV or Parquet.
      stream: its stream ("imu", "chassis", "gnss", "truth"), for the physical ranges.
      columns: the columns it must have.
      finite: those of them that must be finite (the others may be NaN, never inf).
      optional: columns read where present.

    Returns:
      Column name to ``[rows]`` float64 values.
    """
    load = _load_parquet if file.suffix == ".parquet" else _load_csv
    header, table = load(file, columns + optional)
    missing = [c for c in columns if c not in header]
    if missing:
        raise ValueError(f"{file}: missing column(s) {', '.join(missing)}; header is {header}")
    for column, values in table.items():
        bad = ~np.isfinite(values) if column in finite else np.isinf(values)
        if np.any(bad):
            row = int(np.argmax(bad))
            raise ValueError(
                f"{file}: column {column}: expected finite values, got {values[row]} at data "
                f"row {row + 1}"
            )
        limit = _RANGES.get((stream, column))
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
    """Availability of each GNSS row, after checking positions and labels.

    NaN ``solution_type`` and ``environment`` cells become -1 (not reported) in ``table``;
    an available row without a finite x or y is turned into a row with no message.
    """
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
        if column not in table:
            continue
        table[column] = np.where(np.isnan(table[column]), -1.0, table[column])
        if not np.all(np.isin(table[column], allowed)):
            row = int(np.argmax(~np.isin(table[column], allowed)))
            raise ValueError(
                f"{file}: column {column}: expected one of {allowed} (or nan: not reported), "
                f"got {table[column][row]} at data row {row + 1}"
            )
    for column in ("std_x", "std_y", "std_v", "std_psi", "num_satellites", "dop"):
        if np.any(table[column] < 0):
            row = int(np.argmax(table[column] < 0))
            raise ValueError(
                f"{file}: column {column}: expected >= 0 or nan, got {table[column][row]} at "
                f"data row {row + 1}"
            )
    no_x, no_y = np.isnan(table["x"]), np.isnan(table["y"])
    lost = available & (no_x | no_y)
    if np.any(lost):
        row = int(np.argmax(lost))
        warnings.warn(
            f"{file}: {int(lost.sum())} available fix(es) have no position; they are treated "
            f"as missing epochs (available = 0); the first: column {'x' if no_x[row] else 'y'} "
            f"is nan at data row {row + 1}",
            InputWarning,
            stacklevel=3,
        )
        available = available & ~lost
    return available


_TIME_UNITS = (("milliseconds", 1e-3), ("microseconds", 1e-6), ("nanoseconds", 1e-9))
_MAX_SENSOR_RATE_HZ = 4000.0  # above any car IMU's output rate


def _check_rate(file: Path, t: np.ndarray, minimum_hz: float, why: str) -> None:
    """Refuse a stream sampled below ``minimum_hz`` (``why``: what that minimum is)."""
    if t.size < 2:
        return
    interval = float(np.median(np.diff(t)))
    rate = 1.0 / interval
    if rate < minimum_hz:
        # Loggers stamp in ms, us or ns as often as in s: name the unit whose rate fits,
        # as a condition (a 1 or 2 Hz stream in seconds reads as 1 or 2 kHz in ms).
        units = [f"; if t is in {unit} (the stream would be {1.0 / (interval * to_s):.4g} "
                 f"Hz), divide it by {1.0 / to_s:.0e} on every stream"
                 for unit, to_s in _TIME_UNITS
                 if minimum_hz <= 1.0 / (interval * to_s) <= _MAX_SENSOR_RATE_HZ]
        raise ValueError(
            f"{file}: column t: expected seconds and samples at {minimum_hz:.3g} Hz or more "
            f"({why}), got {rate:.3g} Hz (median interval {interval:.4g} s): interpolating "
            f"it onto the grid would invent the motion between samples (resample it "
            f"upstream, or set rate_hz in meta.json to a rate the streams support)"
            + (units[0] if units else "")
        )


def _speed_ratio(t, values, ref_t, ref) -> tuple[float, int] | None:
    """Median of |values| / |ref| over the moving reference samples (|ref| above
    ``_MOVING_SPEED``), values interpolated at the reference's times; None if too few."""
    if not np.all(np.isfinite(values)):
        return None
    ok = np.isfinite(ref) & (ref_t >= t[0]) & (ref_t <= t[-1]) & (np.abs(ref) > _MOVING_SPEED)
    if ok.sum() < _MIN_MOVING:
        return None
    column = np.interp(ref_t[ok], t, values)
    return float(np.median(np.abs(column) / np.abs(ref[ok]))), int(ok.sum())


def _check_speed_units(chassis_file: Path, t, chassis: np.ndarray, references) -> None:
    """Refuse a chassis speed (or wheel speed) that reads about 3.6 times its references.

    Args:
      chassis_file: the chassis table, for the message.
      t: ``[K]`` chassis times, s.
      chassis: ``[K, 10]`` chassis samples (NaN repaired; all-NaN columns absent).
      references: (description, times, speeds) of independent speeds in m/s.
    """
    wheels = chassis[:, CHASSIS_WHEELS]
    wheel_names = CHASSIS_CHANNELS[CHASSIS_WHEELS]
    checks = [(CHASSIS_SPEED, [(f"wheel speeds ({', '.join(wheel_names)})", t,
                                wheels.mean(axis=1))])]
    checks += [(i, [("chassis speed (speed)", t, chassis[:, CHASSIS_SPEED])])
               for i in range(CHASSIS_WHEELS.start, CHASSIS_WHEELS.stop)]
    low, high = _KMH_RATIO
    for channel, own in checks:
        for name, ref_t, ref in [*references, *own]:
            found = _speed_ratio(t, chassis[:, channel], ref_t, ref)
            if found is not None and low <= found[0] <= high:
                raise ValueError(
                    f"{chassis_file}: column {CHASSIS_CHANNELS[channel]}: expected m/s, got "
                    f"{found[0]:.2f} times the {name} over the moving part of the drive "
                    f"({found[1]} samples above {_MOVING_SPEED:g} m/s); are the units km/h "
                    f"({KMH_PER_MS} times m/s)"
                    + ("" if channel == CHASSIS_SPEED else
                       ", or is it the wheel's angular speed in rad/s (multiply by the tyre's "
                       "rolling radius, about 0.3 m)") + "?"
                )


# float32 (the drive's dtype) spaces values 1 mm apart at 8 km, 0.5 m at 4,000 km (UTM
# northings); positions further out are re-centred on a whole kilometre near the first.
MAX_PLAIN_POSITION_M = 8192.0


def _recentre(file: Path, tables: list[tuple[dict, np.ndarray]]) -> tuple[float, float]:
    """Take a whole-kilometre offset off every table's ``x`` and ``y`` (in place) where
    any of its ``rows`` (bool, ``[K]``: the available fixes, every truth row) lies beyond
    :data:`MAX_PLAIN_POSITION_M`, with an InputWarning; returns it. The offset is the
    first such row's position, rounded."""
    xy = np.concatenate([np.column_stack([t["x"][rows], t["y"][rows]]) for t, rows in tables])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    largest = float(np.max(np.abs(xy), initial=0.0))
    if largest <= MAX_PLAIN_POSITION_M:
        return 0.0, 0.0
    first = xy[0]
    offset = tuple(float(v) for v in np.round(first / 1000.0) * 1000.0)
    for t, _ in tables:
        t["x"], t["y"] = t["x"] - offset[0], t["y"] - offset[1]
    warnings.warn(InputWarning(
        f"{file}: columns x, y: positions up to {largest:.3g} m from the origin, where "
        f"float32 keeps only {float(np.spacing(np.float32(largest))):.2g} m; re-centred on "
        f"east {offset[0]:.0f} m, north {offset[1]:.0f} m (LogInfo.position_offset, which "
        f"evaluate --drive adds back to the estimates it writes)"), stacklevel=3)
    return offset


_CHORD_S = 5.0  # s between the positions whose distance the unit check compares
_MIN_CHORD_M = 20.0  # m the chassis covers over a chord for it to count
_MIN_TRACK_M = 100.0  # m of such chords the check needs
_TRACK_RATIO = (1.0 / 3.0, 3.0)  # the positions' distance over the chassis', for metres


def _track_ratio(t, x, y, chassis_t, distance) -> tuple[float, float] | None:
    """(the positions' distance over the chassis', chassis metres compared): summed over
    chords about :data:`_CHORD_S` long between finite positions, where the chassis covers
    at least :data:`_MIN_CHORD_M`; None under :data:`_MIN_TRACK_M`. ``distance`` ``[K]``:
    the chassis' cumulative distance at ``chassis_t``."""
    ok = np.isfinite(x) & np.isfinite(y) & (t >= chassis_t[0]) & (t <= chassis_t[-1])
    t, x, y = t[ok], x[ok], y[ok]
    if t.size < 2:
        return None
    a = np.unique(np.searchsorted(t, np.arange(t[0], t[-1], _CHORD_S)))  # about 5 s apart
    chassis = np.diff(np.interp(t[a], chassis_t, distance))
    chord = np.hypot(np.diff(x[a]), np.diff(y[a]))
    counted = chassis >= _MIN_CHORD_M
    if chassis[counted].sum() < _MIN_TRACK_M:
        return None
    return float(chord[counted].sum() / chassis[counted].sum()), float(chassis[counted].sum())


def _chassis_speed(chassis: np.ndarray) -> np.ndarray | None:
    """``[K]`` |speed| from chassis samples ``[K, 10]``: the ``speed`` channel, else the
    wheels' mean (from which it is derived later); None where neither is given."""
    speed = chassis[:, CHASSIS_SPEED]
    if not np.all(np.isfinite(speed)):
        speed = chassis[:, CHASSIS_WHEELS].mean(axis=1)
    return np.abs(speed) if np.all(np.isfinite(speed)) else None


def _check_position_units(files: dict, chassis_t, chassis: np.ndarray, gnss: dict,
                          available: np.ndarray, truth: dict | None) -> None:
    """Refuse fixes or a truth whose track is far from what the chassis speed drives: x
    and y in degrees of latitude and longitude, or in millimetres or kilometres, rather
    than metres east and north of the origin."""
    speed = _chassis_speed(chassis)
    if speed is None:
        return
    distance = np.concatenate([[0.0], np.cumsum(np.diff(chassis_t) * 0.5 * (speed[1:]
                                                                           + speed[:-1]))])
    tables = [("gnss", {c: gnss[c][available] for c in ("t", "x", "y")})]
    tables += [("truth", truth)] if truth is not None else []
    low, high = _TRACK_RATIO
    for stream, table in tables:
        found = _track_ratio(table["t"], table["x"], table["y"], chassis_t, distance)
        if found is None or low <= found[0] <= high:
            continue
        ratio, metres = found
        guess = ("degrees of latitude and longitude (about 1e-5; convert them with "
                 "jaxfuse.io.geodesy.geodetic_to_enu)" if ratio < 1e-4 else
                 "kilometres (1e-3)?" if ratio < low else "feet (3.28)?" if ratio < 30 else
                 "centimetres (100) or millimetres (1000)?")
        raise ValueError(
            f"{files[stream]}: columns x, y: expected metres east and north of the origin, "
            f"got a track {ratio:.3g} times as long as the {metres:.0f} m that "
            f"{files['chassis'].name}'s speed drives over the same stretches: {guess}")


# Frame checks refuse only what is plainly a convention away from the schema's.
_UP_FRACTION = 0.5  # of g: a median az below this is more than 60 deg from z up
_MIN_TURNING_RAD = 1.0  # total heading change the yaw-rate check needs
_MIN_ACCELERATION_MPS = 5.0  # total speed change the forward check needs
_SIGN_CORRELATION = 0.7  # |correlation| beyond which a reversed sign is plain
_CHECK_INTERVAL_S = 0.5  # s: increments compared over intervals of about this


def _increments(t, values, ref_t, ref, moving) -> tuple[np.ndarray, np.ndarray] | None:
    """(reference increments, integrated ``values`` over the same intervals) over about
    :data:`_CHECK_INTERVAL_S` between samples of ``ref`` (taken where ``moving``); None
    where too few."""
    keep = np.isfinite(ref) & moving & (ref_t > t[0]) & (ref_t < t[-1])
    ref_t, ref = ref_t[keep], ref[keep]
    if ref_t.size < 3:
        return None
    step = max(1, round(_CHECK_INTERVAL_S / max(float(np.median(np.diff(ref_t))), 1e-3)))
    ref_t, ref = ref_t[::step], ref[::step]
    close = np.diff(ref_t) < 3.0 * _CHECK_INTERVAL_S  # no gap between the two samples
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1]) * np.diff(t))])
    integrated = np.diff(np.interp(ref_t, t, integral))
    return np.diff(ref)[close], integrated[close]


def _correlation(found, least: float) -> float | None:
    """The correlation of :func:`_increments`' pair, over reference increments of at
    least ``least`` in all; None where there are too few or either side is constant."""
    if found is None or found[0].size < 5 or np.sum(np.abs(found[0])) < least:
        return None
    if np.std(found[0]) == 0 or np.std(found[1]) == 0:
        return None
    return float(np.corrcoef(found[0], found[1])[0, 1])


def _reversed_correlation(found, least: float) -> float | None:
    """:func:`_correlation` where the integrated signal plainly runs against its
    reference (below -:data:`_SIGN_CORRELATION`), else None."""
    correlation = _correlation(found, least)
    return correlation if correlation is not None and correlation < -_SIGN_CORRELATION else None


_SCALE_RANGE = (1.0 / 3.0, 3.0)  # the integrated rate over the reference's turns: rad/s


def _plain_scale(found, least: float) -> float | None:
    """The least-squares slope of :func:`_increments`' integrated signal on its
    reference where the two plainly agree in sign (:func:`_correlation` above
    :data:`_SIGN_CORRELATION`) but the scale is outside :data:`_SCALE_RANGE`, else None."""
    correlation = _correlation(found, least)
    if correlation is None or correlation <= _SIGN_CORRELATION:
        return None
    scale = _slope(found)
    return None if _SCALE_RANGE[0] <= scale <= _SCALE_RANGE[1] else scale


def _slope(found) -> float:
    """The least-squares slope of :func:`_increments`' integrated signal on its reference,
    with an intercept: a gyro bias adds a constant to every integrated increment."""
    return float(np.cov(found[0], found[1])[0, 1] / np.var(found[0], ddof=1))


# m driven between the positions whose direction is compared: the truth's, and the
# fixes' (metres of error each)
_TRAVEL_BASELINE_M = {"truth": 10.0, "gnss": 20.0}
_TRAVEL_SPEED = 3.0  # m/s: slower, a heading and the direction of travel may part
_AGREEMENT = 0.8  # mean resultant length of two angles that plainly agree
_DISAGREEMENT = 0.5  # and below which they do not


def _travel_agreement(stream: str, t, x, y, psi, v) -> tuple[float, float, float, float] | None:
    """How ``psi`` agrees with the direction of travel of ``x, y`` over baselines of
    :data:`_TRAVEL_BASELINE_M` above :data:`_TRAVEL_SPEED` (``[K]`` rows, NaN rows left
    out): (mean resultant length of heading minus travel, its mean angle, the same for
    pi/2 minus the heading, how much the travel stayed one direction); None where the
    drive drives too little to tell."""
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(psi) & np.isfinite(v)
    t, x, y, psi, v = (np.asarray(a, np.float64)[ok] for a in (t, x, y, psi, v))
    if t.size < 10:
        return None
    driven = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    ahead = np.searchsorted(driven, driven + _TRAVEL_BASELINE_M[stream])
    rows = np.flatnonzero((ahead < t.size) & (np.abs(v) > _TRAVEL_SPEED))
    rows = rows[t[ahead[rows]] - t[rows] < 10.0]  # no gap between
    if rows.size < 10:
        return None
    far = ahead[rows]
    travel = np.arctan2(y[far] - y[rows], x[far] - x[rows])
    heading = np.angle(np.exp(1j * psi[rows]) + np.exp(1j * psi[far]))  # mid-baseline
    forward = np.where(v[rows] < 0, heading + np.pi, heading)  # reversing: travel behind

    def agreement(difference):
        mean = np.mean(np.exp(1j * difference))
        return float(np.abs(mean)), float(np.angle(mean))

    same, offset = agreement(forward - travel)
    mirrored, _ = agreement(forward + travel - np.pi / 2)
    turned = float(np.abs(np.mean(np.exp(1j * travel))))  # 1: one direction all along
    return same, offset, mirrored, turned


def _follows_travel(found: tuple[float, float, float, float] | None) -> bool:
    return found is not None and found[0] >= _AGREEMENT and abs(found[1]) < 0.3


def _wrap_unwrapped_heading(file: Path, stream: str, table: dict[str, np.ndarray], rows,
                            imu_t: np.ndarray, gz: np.ndarray) -> None:
    """Wrap a ``psi`` column beyond +-2 pi into [-pi, pi) in ``table`` where it reads as a
    yaw in rad integrated over turns (an INS's or a simulator's), with an InputWarning:
    no jump above pi between rows, its turns those of the gyro's ``gz`` (a slope within
    1/3 to 3, where degrees read 57), and, wrapped, following the direction of travel.
    Refused otherwise (degrees, a wild value, or too little driving to tell).

    Args:
      file, stream: the table, for the message, and "gnss" or "truth".
      table: its columns; ``rows``: those to read (the available fixes).
      imu_t, gz: ``[K]`` the IMU's times (s) and yaw rates (rad/s, NaN repaired).
    """
    psi = table["psi"]
    beyond = np.abs(np.nan_to_num(psi)) > MAX_ANGLE
    if not beyond.any():
        return
    row = int(np.argmax(beyond))
    t, x, y, v = (table[c][rows] for c in ("t", "x", "y", "v"))
    heading = psi[rows]
    steps = np.abs(np.diff(heading[np.isfinite(heading)]))
    jump = float(steps.max()) if steps.size else 0.0
    found = scale = None
    if jump <= np.pi:  # an integrated yaw has no jumps of 2 pi
        found = _travel_agreement(stream, t, x, y, np.angle(np.exp(1j * heading)), v)
        turns = _increments(imu_t, gz, t, heading, np.abs(v) > _MOVING_SPEED)
        correlation = _correlation(turns, _MIN_TURNING_RAD)
        if correlation is not None and abs(correlation) > _SIGN_CORRELATION:
            scale = abs(_slope(turns))
    plain = scale is not None and _SCALE_RANGE[0] <= scale <= _SCALE_RANGE[1]
    if not (plain and _follows_travel(found)):
        how = (f"it jumps by {jump:.3g} between rows" if jump > np.pi else
               "the drive turns too little to tell" if scale is None else
               f"the gyro's gz turns {scale:.3g} times as far" if not plain else
               "the drive is too short or slow to tell" if found is None else
               f"wrapped it does not follow the direction of travel of x, y (agreement "
               f"{found[0]:.2f})")
        raise ValueError(
            f"{file}: column psi: expected |value| <= {MAX_ANGLE:.4g} rad, got {psi[row]} at "
            f"data row {row + 1} (are the units degrees? A yaw in rad integrated over turns "
            f"is read where it turns as the gyro does and, wrapped, follows the direction of "
            f"travel; here {how})")
    warnings.warn(InputWarning(
        f"{file}: column psi: {int(beyond.sum())} value(s) beyond +-2 pi (the first "
        f"{psi[row]:.4g} at data row {row + 1}) read as a yaw in rad integrated over turns "
        f"(it turns {scale:.2f} times as far as the gyro's gz and, wrapped, follows the "
        f"direction of travel: agreement {found[0]:.2f}); wrapped into [-pi, pi)"),
        stacklevel=3)
    table["psi"] = np.angle(np.exp(1j * psi))


def _check_heading_convention(file: Path, stream: str, t, x, y, psi, v) -> None:
    """Refuse a ``psi`` column that is not the ENU yaw of the positions' direction of
    travel where the drive shows it plainly: a compass bearing (clockwise from north,
    so pi/2 - yaw, or x and y swapped) or a constant offset. Both are common when logs
    are converted, and a filter fed them takes every heading fix as wild or follows it.

    Args:
      file: the table, for the message.
      stream: "truth" or "gnss" (:data:`_TRAVEL_BASELINE_M`).
      t, x, y, psi, v: ``[K]`` the rows' times (s), positions (m), headings (rad) and
        speeds (m/s); rows with a NaN are left out.
    """
    found = _travel_agreement(stream, t, x, y, psi, v)
    if found is None:
        return
    same, offset, mirrored, turned = found
    if _follows_travel(found):
        return
    if mirrored >= _AGREEMENT and same < _DISAGREEMENT and turned < 0.9:
        raise ValueError(
            f"{file}: column psi: expected the ENU yaw (counter-clockwise from east, x "
            f"east, y north), got pi/2 minus the direction of travel of x, y (agreement "
            f"{mirrored:.2f}, against {same:.2f} for the yaw itself): a compass bearing "
            f"(clockwise from north: psi = pi/2 - bearing), or x and y swapped?")
    if same >= _AGREEMENT:
        raise ValueError(
            f"{file}: column psi: expected the ENU yaw of the direction of travel of x, y, "
            f"got it offset by a constant {offset:.2f} rad ({np.degrees(offset):.0f} deg; "
            f"agreement {same:.2f}): a yaw from another axis, or a heading antenna mounted "
            f"across the car (add {-offset:.2f} rad)?")


def _check_frames(files: dict, imu_t: np.ndarray, imu_samples: np.ndarray, chassis_t: np.ndarray,
                  chassis_samples: np.ndarray, gnss: dict, available: np.ndarray,
                  truth: dict | None) -> None:
    """Refuse IMU and chassis channels in another frame convention than the schema's
    (x forward, y left, z up; rates counter-clockwise positive seen from above), where
    the drive shows it plainly: gravity on another axis or pointing down, a yaw rate
    that turns against the heading of the truth (or the GNSS course), a forward
    acceleration against the speed's change. Converted logs get these wrong often
    (NED or FRD IMUs: z down, y right), and a filter fed them drifts without a word."""
    imu_file = files["imu"]
    medians = {c: float(np.median(imu_samples[:, i])) for i, c in enumerate(("ax", "ay", "az"))}
    if medians["az"] < _UP_FRACTION * GRAVITY:
        axis = max(medians, key=lambda c: abs(medians[c]))
        hint = ("z points down (an FRD or NED IMU: negate ay, az, gy and gz)"
                if medians["az"] < -_UP_FRACTION * GRAVITY else
                f"in units of g (multiply ax, ay and az by {GRAVITY:.2f})"
                if 0.8 < medians["az"] < 1.2 else
                f"no axis holds gravity: a linear acceleration with gravity taken out? (the "
                f"format wants the specific force an IMU measures: add {GRAVITY:.2f} to az "
                f"only if the car drove on the level)"
                if max(abs(m) for m in medians.values()) < _UP_FRACTION * GRAVITY else
                f"gravity is on {axis} (rotate the IMU into x forward, y left, z up)")
        raise ValueError(
            f"{imu_file}: column az: expected about +{GRAVITY:.1f} m/s^2 (z up: a car at rest "
            f"reads az = +{GRAVITY:.1f}), got a median of {medians['az']:.2f}, and ax / ay "
            f"{medians['ax']:.2f} / {medians['ay']:.2f}: {hint}")
    if truth is not None:
        heading_t, heading, speed_t, speed = truth["t"], truth["psi"], truth["t"], truth["v"]
        source = f"truth heading ({files['truth'].name} column psi)"
    else:
        heading_t, heading = gnss["t"][available], gnss["psi"][available]
        # The chassis' speed where there is one: a GGA receiver reports none of its own.
        chassis_speed = _chassis_speed(chassis_samples)
        speed_t, speed = ((chassis_t, chassis_speed) if chassis_speed is not None else
                          (gnss["t"][available], gnss["v"][available]))
        source = f"GNSS course ({files['gnss'].name} column psi)"
    heading = np.array(heading, np.float64)
    finite = np.isfinite(heading)
    heading[finite] = np.unwrap(heading[finite])  # across gaps too, not through a filler
    moving = np.abs(np.interp(heading_t, speed_t, np.nan_to_num(speed))) > _MOVING_SPEED
    turning = [(imu_file, "gz", imu_t, imu_samples[:, IMU_GZ])]
    if np.isfinite(chassis_samples[:, CHASSIS_YAW_RATE]).all():
        turning.append((files["chassis"], "yaw_rate", chassis_t,
                        chassis_samples[:, CHASSIS_YAW_RATE]))
    for file, column, t, values in turning:
        found = _increments(t, values, heading_t, heading, moving)
        scale = _plain_scale(found, _MIN_TURNING_RAD)
        if scale is not None:
            guess = ("deg/s (multiply by pi/180)" if 40.0 < scale < 80.0 else
                     "another unit or a scale factor")
            raise ValueError(
                f"{file}: column {column}: expected rad/s, got a yaw rate that turns "
                f"{scale:.3g} times as far as the {source} over the drive's turns: {guess}?")
        correlation = _reversed_correlation(found, _MIN_TURNING_RAD)
        if correlation is not None:
            raise ValueError(
                f"{file}: column {column}: expected a yaw rate counter-clockwise positive "
                f"seen from above (z up), got one that turns against the {source} "
                f"(correlation {correlation:.2f} over the drive's turns); is it z down "
                f"(negate it)?")
    speed = chassis_samples[:, CHASSIS_SPEED]
    correlation = _reversed_correlation(
        _increments(imu_t, imu_samples[:, 0], chassis_t, speed, np.abs(speed) > _MOVING_SPEED),
        _MIN_ACCELERATION_MPS)
    if correlation is not None:
        raise ValueError(
            f"{imu_file}: column ax: expected the forward specific force (x forward), got "
            f"one that runs against the change of {files['chassis'].name}'s speed "
            f"(correlation {correlation:.2f}); is x backward (negate ax and ay, or rotate "
            f"the IMU)?")


_CLOCK_SEARCH = np.arange(-60.0, 60.0 + 1e-9, 0.1)  # s: shifts tried for a clock offset
_MIN_CLOCK_OFFSET_S = 1.0  # beyond any latency: the streams are on different clocks


def _check_clock_offset(gnss_file: Path, truth_file: Path, fix_t, fix_en, truth_t, truth_en,
                        latency_rms: float) -> None:
    """Refuse fixes that match the truth far better shifted by more than a second than
    at any latency: their clock differs from the truth's (GPS time is 18 s ahead of
    UTC), and no filter can use them so."""
    errors = fix_rms(fix_t, fix_en, truth_t, truth_en, _CLOCK_SEARCH)
    if not np.any(np.isfinite(errors)):
        return
    best = int(np.nanargmin(errors))
    shift = float(_CLOCK_SEARCH[best])
    if abs(shift) > _MIN_CLOCK_OFFSET_S and errors[best] < 0.5 * latency_rms:
        raise ValueError(
            f"{gnss_file}: column t: expected the fixes on {truth_file.name}'s clock, got "
            f"fixes that match it best {abs(shift):.1f} s {'late' if shift > 0 else 'early'}"
            f" ({errors[best]:.3g} m RMS, against {latency_rms:.3g} m at any latency in "
            f"[{LATENCY_SEARCH[0]:g}, {LATENCY_SEARCH[-1]:g}] s): the streams' clocks differ "
            f"(GPS time runs 18 s ahead of UTC); put every stream on one clock")


def _latency(meta: LogMeta, folder: Path, files: dict, gnss: dict, available: np.ndarray,
             truth: dict | None) -> tuple[np.ndarray, str, float]:
    """Per-row fix latency, its source and its one value (NaN for a column); see the
    module docstring."""
    gnss_file, meta_file = files["gnss"], folder / "meta.json"
    rows = gnss["t"].size
    column = gnss.get("latency")
    if column is not None:
        if meta.gnss_latency_s is not None:
            raise ValueError(
                f"{gnss_file}: column latency: {meta_file} also gives gnss_latency_s; give the "
                f"latency in one place"
            )
        bad = ~((column >= 0) & (column <= MAX_LATENCY)) & ~(np.isnan(column) & ~available)
        if np.any(bad):
            row = int(np.argmax(bad))
            raise ValueError(
                f"{gnss_file}: column latency: expected a fix age in [0, {MAX_LATENCY:g}] s "
                f"(nan only where available is 0), got {column[row]} at data row {row + 1} "
                f"(milliseconds, or a clock offset?)"
            )
        fill = float(np.median(column[available])) if available.any() else 0.0
        return np.where(np.isnan(column), fill, column), "column", float("nan")
    if meta.gnss_latency_s is not None:
        return np.full(rows, meta.gnss_latency_s), "meta", meta.gnss_latency_s
    not_given = (f"{meta_file} has no gnss_latency_s and {gnss_file.name} no latency "
                 f"column")
    if truth is not None:
        ok = available
        fix_en = np.column_stack([gnss["x"][ok], gnss["y"][ok]])
        truth_en = np.column_stack([truth["x"], truth["y"]])
        errors = fix_rms(gnss["t"][ok], fix_en, truth["t"], truth_en, LATENCY_SEARCH)
        inside = np.sum((gnss["t"][ok] >= truth["t"][0]) & (gnss["t"][ok] <= truth["t"][-1]))
        spread = np.nanmax(errors) - np.nanmin(errors) if np.any(np.isfinite(errors)) else 0.0
        if inside >= _MIN_LATENCY_FIXES and spread >= _MIN_LATENCY_SPREAD:
            estimate = estimate_latency(gnss["t"][ok], fix_en, truth["t"], truth_en)
            if np.isfinite(estimate):
                value = float(np.clip(estimate, *_LATENCY_CLIP))
                note = "" if value == estimate else f", clipped from {estimate:.3f} s"
                edge = LATENCY_SEARCH[[1, -2]]
                if not edge[0] < estimate < edge[1]:
                    _check_clock_offset(gnss_file, files["truth"], gnss["t"][ok], fix_en,
                                        truth["t"], truth_en, float(np.nanmin(errors)))
                    note += (f"; the best shift is at the edge of the search range "
                             f"[{LATENCY_SEARCH[0]:g}, {LATENCY_SEARCH[-1]:g}] s, so the "
                             f"fixes or the truth may be off in time")
                warnings.warn(
                    f"{gnss_file}: fix latency estimated from {files['truth'].name} as "
                    f"{value:.3f} s{note}, used on every epoch ({not_given}; set "
                    f"gnss_latency_s in meta.json to give it)",
                    InputWarning, stacklevel=3,
                )
                return np.full(rows, value), "estimated", value
        why = (f"it cannot be estimated from {files['truth'].name}: {inside} fixes inside it, "
               f"the fix-to-truth RMS changes by {spread:.3g} m over the shifts tried")
    else:
        why = "there is no truth to estimate it from"
    warnings.warn(f"{gnss_file}: fix latency unknown ({not_given}, and {why}); it is taken "
                  f"as 0 s (set gnss_latency_s in meta.json to give it)",
                  InputWarning, stacklevel=3)
    return np.zeros(rows), "unknown", 0.0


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


def _model_grid(fix_t, t_lo: float, t_hi: float, rate_hz: float,
                cycle: tuple[int, float] | None) -> Grid:
    """The resampled grid: at ``rate_hz``, unless the fix period there
    gives a number of steps per cycle that neither divides nor is divided by the model's R
    (a 4 Hz or 8 Hz receiver for a 5 Hz model). Then the cycle is every k-th fix or 1/m of
    a fix period (:func:`jaxfuse.io.resample.model_cycle`), still with epochs at the fixes'
    own times, and R steps split each cycle: a 4 Hz receiver's 0.25 s cycles have 12.5 ms
    steps (dt is data, as for a receiver whose fix times jitter)."""
    fix_t = np.asarray(fix_t, np.float64)
    if cycle is None or fix_t.size < 2:
        return make_grid(fix_t, t_lo, t_hi, rate_hz=rate_hz)
    r_model, cycle_s = cycle
    period = float(np.median(np.diff(fix_t)))
    if whole_ratio(max(1, round(period * rate_hz)), r_model):
        return make_grid(fix_t, t_lo, t_hi, rate_hz=rate_hz)
    keep_every, cycles_per_fix = model_cycle(period, cycle_s)
    length = period * keep_every / cycles_per_fix
    kept = thin_fixes(fix_t, keep_every, period)
    grid = make_grid(fix_t[kept], t_lo, t_hi, rate_hz=r_model / length, period=length)
    fix_index = np.where(grid.fix_index >= 0, kept[np.maximum(grid.fix_index, 0)], -1)
    return grid._replace(fix_index=fix_index)


def read_log(path: str | os.PathLike, cycle: tuple[int, float] | None = None) -> LogDrive:
    """Read and validate a log directory (see the module docstring).

    Args:
      path: the log directory.
      cycle: (R, seconds): the model's steps per cycle and cycle length. A log whose GNSS
        period, at its ``rate_hz``, spans a number of steps that R neither divides nor is
        divided by gets R steps per cycle of k fix periods or 1/m of one
        (:func:`_model_grid`); None: ``rate_hz`` whatever the period.

    Returns:
      :class:`LogDrive`: the drive, on the log's own grid or resampled onto a ``rate_hz``
      grid with epochs at the GNSS rows' times, and its :class:`LogInfo`.

    Raises:
      FileNotFoundError: a required file is missing.
      ImportError: a table is Parquet and pyarrow is not installed.
      ValueError: a column is missing or a value fails validation (the message says which
        file, column and row, and what was expected).

    Warns:
      InputWarning: for each repair (see the module docstring) and for a fix latency that
        was estimated or is unknown.
    """
    folder = Path(path)
    meta = read_meta(folder)
    files = {s: _stream_file(folder, s, required=s != "truth")
             for s in ("imu", "chassis", "gnss", "truth")}
    if files["truth"] is None:
        del files["truth"]
    imu = _read_table(files["imu"], "imu", IMU_COLUMNS, ("t",))
    chassis = _read_table(files["chassis"], "chassis", CHASSIS_COLUMNS, ("t",))
    gnss = _read_table(files["gnss"], "gnss", GNSS_COLUMNS, ("t",), GNSS_OPTIONAL_COLUMNS)
    truth = (_truth_rows(files["truth"], _read_table(files["truth"], "truth", TRUTH_COLUMNS,
                                                     ("t",)))
             if "truth" in files else None)
    available = _check_gnss(files["gnss"], gnss)
    latency, latency_source, latency_value = _latency(meta, folder, files, gnss, available,
                                                      truth)

    grid = _aligned_grid(meta, imu["t"], chassis["t"], gnss["t"])
    if grid is not None and cycle is not None and not whole_ratio(grid.predictions_per_update,
                                                                  cycle[0]):
        grid = None  # on a grid of its own, but one the model's R cannot be brought to
    if grid is None:
        streams = [imu["t"], chassis["t"]] + ([truth["t"]] if truth is not None else [])
        t_lo = max(t[0] for t in streams)
        t_hi = min(t[-1] for t in streams)
        grid = _model_grid(gnss["t"], t_lo, t_hi, meta.rate_hz, cycle)
    for stream, table in (("imu", imu), ("chassis", chassis)):
        _check_rate(files[stream], table["t"], MIN_RATE_HZ,
                    "its channels follow the car's motion, slower than 2 Hz")

    steps = grid.step_times
    imu_samples = fill_missing(
        imu["t"], np.column_stack([imu[c] for c in IMU_CHANNELS]), IMU_CHANNELS,
        str(files["imu"]),
    )
    empty = ~np.isfinite(imu_samples).any(axis=0)
    if empty.any():
        raise ValueError(f"{files['imu']}: column {IMU_CHANNELS[int(np.argmax(empty))]}: "
                         f"expected at least one finite sample, got none")
    chassis_samples = fill_missing(
        chassis["t"], np.column_stack([chassis[c] for c in CHASSIS_CHANNELS]), CHASSIS_CHANNELS,
        str(files["chassis"]),
    )
    references = [(f"GNSS speed ({files['gnss'].name} column v)", gnss["t"][available],
                   gnss["v"][available])]
    if truth is not None:
        references.append((f"truth speed ({files['truth'].name} column v)", truth["t"],
                           truth["v"]))
    _check_speed_units(files["chassis"], chassis["t"], chassis_samples, references)
    _check_position_units(files, chassis["t"], chassis_samples, gnss, available, truth)
    # the headings first: the frame checks compare the yaw rates with them
    for stream, table, rows in (("gnss", gnss, available), ("truth", truth, None)):
        if table is not None:
            rows = slice(None) if rows is None else rows
            _wrap_unwrapped_heading(files[stream], stream, table, rows, imu["t"],
                                    imu_samples[:, IMU_GZ])
            _check_heading_convention(files[stream], stream, *(table[c][rows] for c in
                                                               ("t", "x", "y", "psi", "v")))
    course_source = _fill_course(files["gnss"], gnss, available, imu["t"],
                                 imu_samples[:, IMU_CHANNELS.index("gz")])
    position_offset = _recentre(files["gnss"], [(gnss, available)] + (
        [(truth, np.ones(truth["t"].size, bool))] if truth is not None else []))
    _check_frames(files, imu["t"], imu_samples, chassis["t"], chassis_samples, gnss, available,
                  truth)
    imu_values = resample(steps, imu["t"], imu_samples)
    chassis_values = derive_missing_chassis(
        imu_values, resample(steps, chassis["t"], chassis_samples), str(files["chassis"])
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
        latency=latency,
    )
    drive = validate_drive(assemble_drive(grid, imu_values, chassis_values, table, truth_values))
    info = LogInfo(
        meta=meta,
        files=files,
        latency_source=latency_source,
        gnss_latency_s=latency_value,
        t_initial=grid.initial_time,
        step_times=grid.step_times,
        epoch_times=grid.epoch_times,
        predictions_per_update=grid.predictions_per_update,
        course_source=course_source,
        position_offset=position_offset,
    )
    return LogDrive(drive, info)


def _fill_course(file: Path, gnss: dict[str, np.ndarray], available: np.ndarray,
                 gyro_t: np.ndarray, gyro_z: np.ndarray) -> str:
    """Derive ``gnss["psi"]`` from the track where the receiver reports no course on any
    available row (:mod:`jaxfuse.io.course`), in place, with an InputWarning; returns
    :attr:`LogInfo.course_source`."""
    if np.isfinite(gnss["psi"][available]).any():
        return "receiver"
    xy = np.column_stack([gnss["x"], gnss["y"]])
    derived = course_from_fixes(gnss["t"], xy, available, gyro_t, gyro_z)
    count = int(np.isfinite(derived).sum())
    warnings.warn(InputWarning(
        f"{file}: column psi: the receiver reports no course; derived one from the track "
        f"of the fixes on {count} of {int(available.sum())} available rows (where the car "
        f"drove at least {MIN_PATH_M:g} m in the last {WINDOW_S:g} s; jaxfuse.io.course), "
        f"since the learned filter corrects its heading only from a course"), stacklevel=3)
    gnss["psi"] = derived
    return "derived" if count else "none"


def read_drive(path: str | os.PathLike, cycle: tuple[int, float] | None = None) -> Drive:
    """:func:`read_log`'s drive (see it and the module docstring)."""
    return read_log(path, cycle).drive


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
