"""Time alignment shared by the log readers: the prediction grid, resampling, assembly.

Both readers (comma2k19 and the open log format) hand their streams, already in the
jaxfuse frames and units and on one clock, to this module, which alone decides where the
prediction steps and GNSS epochs fall.

The grid is built from the GNSS fix times, so that each epoch sits exactly at its own
time (no interpolation of a measurement): consecutive epochs are ``R`` prediction steps
apart with ``R = round(period * rate_hz)`` and the ``R`` steps of a cycle split it evenly.
With regular fix times the grid is uniform (10 ms for 10 Hz fixes and a 100 Hz grid);
where fix times jitter, ``dt`` follows them (the schema makes ``dt`` data). A gap between
fixes spans ``k`` periods, ``k`` the gap's length in periods rounded half up with a
tolerance of :data:`GAP_TOLERANCE` periods (so a gap of 1.5 periods, give or take float
noise, is always 2: two cycles, the first an epoch with ``available = False``, with steps
of 0.75 nominal); it becomes ``k - 1`` epochs with ``available = False``, and a fix
with ``k = 0`` (less than half a period after the previous one) is dropped. Epoch ``n``
is the last step of cycle ``n``, step ``(n + 1) * R - 1``, and the initial state is at
the start of cycle 0. IMU, chassis and truth are linearly interpolated onto the step
times (headings unwrapped first); the grid is trimmed to the window where every stream
exists.

Latency. A fix's age at its stamp is data (``GnssTable.latency``, carried to
``GnssEpochs.latency``). Where a log does not say it, :func:`estimate_latency` finds it
from the truth: the shift s (a 5 ms grid search over :data:`LATENCY_SEARCH`, refined by a
parabola through the best three) minimising the RMS horizontal distance between the fixes
and the truth interpolated at (fix time - s). Both readers use it.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from jaxfuse.schema import (
    CHASSIS_DIM,
    IMU_DIM,
    STATE_DIM,
    Drive,
    Environment,
    GnssEpochs,
    InputWarning,
    SensorFrames,
    SolutionType,
)

DEFAULT_RATE_HZ = 100.0
GAP_TOLERANCE = 1e-3  # periods: a gap this close below a half-integer count rounds up
LATENCY_SEARCH = np.arange(-0.1, 0.4 + 1e-9, 0.005)  # s, shifts tried by estimate_latency


class Grid(NamedTuple):
    """Prediction steps and GNSS epochs on the readers' common clock.

    Attributes:
      step_times: ``[T]`` time of each prediction step, s, strictly increasing.
      initial_time: time of the initial state, one step before step 0, s.
      epoch_times: ``[N]`` time of epoch n, equal to ``step_times[(n + 1) * R - 1]``, s.
      fix_index: ``[N]`` int, index of the fix read at each epoch, -1 for none.
      predictions_per_update: R, steps per epoch (``T = N * R``).
    """

    step_times: np.ndarray
    initial_time: float
    epoch_times: np.ndarray
    fix_index: np.ndarray
    predictions_per_update: int


class GnssTable(NamedTuple):
    """GNSS fixes at their own times, in the world frame (inputs of :func:`assemble_drive`).

    Attributes:
      t: ``[M]`` fix times, s.
      z: ``[M, 4]`` [x, y, v, psi] (m, m, m/s, rad); NaN where not measured.
      std: ``[M, 4]`` reported standard deviations, NaN where not reported.
      num_satellites: ``[M]`` satellites, NaN where not reported.
      dop: ``[M]`` dilution of precision, NaN where not reported.
      solution_type: ``[M]`` int, a :class:`SolutionType`.
      environment: ``[M]`` int, an :class:`Environment`.
      available: ``[M]`` bool, False for a row that stands for an epoch with no message
        (its values are kept as they are, as the schema allows any value there).
      latency: ``[M]`` the fix's age at its time ``t``, s (0 where the time is already the
        measurement time), in [0, :data:`~jaxfuse.schema.MAX_LATENCY`].
    """

    t: np.ndarray
    z: np.ndarray
    std: np.ndarray
    num_satellites: np.ndarray
    dop: np.ndarray
    solution_type: np.ndarray
    environment: np.ndarray
    available: np.ndarray
    latency: np.ndarray


def wrap_angle(angle) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def make_grid(
    fix_times,
    t_lo: float,
    t_hi: float,
    rate_hz: float = DEFAULT_RATE_HZ,
    period: float | None = None,
) -> Grid:
    """The prediction grid whose epochs sit at the fix times (see the module docstring).

    Args:
      fix_times: ``[M]`` fix times, s, strictly increasing.
      t_lo, t_hi: the window where all other streams exist, s; the initial state and
        every step fall inside it.
      rate_hz: nominal prediction rate, Hz.
      period: nominal GNSS period, s; default the median interval between fixes.

    Returns:
      :class:`Grid`.
    """
    fix_times = np.asarray(fix_times, np.float64)
    if fix_times.ndim != 1 or fix_times.size < 2:
        raise ValueError(f"fix_times: expected at least 2 fixes, got shape {fix_times.shape}")
    gaps = np.diff(fix_times)
    if np.any(gaps <= 0):
        row = int(np.argmax(gaps <= 0)) + 1
        raise ValueError(f"fix_times: expected strictly increasing times; row {row} is not")
    if period is None:
        period = float(np.median(gaps))
    r = max(1, round(period * rate_hz))

    keep = np.concatenate([[True], gap_periods(gaps, period) >= 1])
    kept = np.flatnonzero(keep)
    times = fix_times[kept]
    slots = np.concatenate([[0], np.cumsum(np.maximum(gap_periods(np.diff(times), period), 1))])
    slots = slots.astype(np.int64)
    slot_times = np.interp(np.arange(slots[-1] + 1), slots, times)
    slot_fix = np.full(slot_times.size, -1, np.int64)
    slot_fix[slots] = kept
    # Cycle n runs from the previous slot's time to slot n's time; slot 0's cycle starts
    # one nominal period earlier.
    starts = np.concatenate([[slot_times[0] - period], slot_times[:-1]])
    valid = np.flatnonzero((starts >= t_lo) & (slot_times <= t_hi))
    if valid.size == 0:
        raise ValueError(
            f"no GNSS epoch between t={t_lo:.3f} s and t={t_hi:.3f} s, where every stream exists"
        )
    first, last = int(valid[0]), int(valid[-1])
    bounds = np.concatenate([[starts[first]], slot_times[first : last + 1]])
    num_epochs = last - first + 1
    steps = np.interp(np.arange(1, num_epochs * r + 1) / r, np.arange(num_epochs + 1), bounds)
    return Grid(
        step_times=steps,
        initial_time=float(bounds[0]),
        epoch_times=bounds[1:],
        fix_index=slot_fix[first : last + 1],
        predictions_per_update=r,
    )


# The most a cycle may differ from the model's, as a factor either way (see model_cycle).
CYCLE_FACTOR_LIMIT = 1.42
_WHOLE_TOLERANCE = 0.01  # relative: a period ratio this close to an integer is it


def whole_ratio(r: int, r_model: int) -> bool:
    """Whether R = ``r`` steps per cycle are brought to ``r_model`` exactly, one dividing
    the other (:func:`jaxfuse.io.segments.conform`: every k-th fix kept, or k - 1 empty
    cycles between fixes)."""
    return r % r_model == 0 or r_model % r == 0


def model_cycle(period: float, cycle_s: float) -> tuple[int, int]:
    """How fixes every ``period`` s meet a model whose cycle is ``cycle_s``: (k, m), a cycle
    of k fix periods (every k-th fix kept) or of 1/m of one (m - 1 cycles with no message
    between fixes). A period that is a whole fraction or multiple of the cycle gets it
    exactly (10 Hz for 0.2 s: (2, 1); 1 Hz: (1, 5)). Any other gets the cycle within
    :data:`CYCLE_FACTOR_LIMIT` of ``cycle_s`` that keeps the most fixes, or for a receiver
    slower than the model the one with the fewest steps between them (4 Hz: (1, 1), 0.25
    s; 8 Hz: (2, 1), 0.25 s; 2 Hz: (1, 2), 0.25 s; 6 Hz: (1, 1), 0.167 s): a cycle of
    length L within a factor sqrt(2) of ``cycle_s`` always exists."""
    if not (period > 0 and cycle_s > 0):
        raise ValueError(f"period, cycle_s: expected > 0, got {period}, {cycle_s}")
    fixes_per_cycle = cycle_s / period
    if fixes_per_cycle >= 1.0:
        k = round(fixes_per_cycle)
        if abs(fixes_per_cycle - k) > _WHOLE_TOLERANCE * fixes_per_cycle:
            k = math.ceil(fixes_per_cycle / CYCLE_FACTOR_LIMIT)
        return k, 1
    cycles_per_fix = 1.0 / fixes_per_cycle
    m = round(cycles_per_fix)
    if abs(cycles_per_fix - m) > _WHOLE_TOLERANCE * cycles_per_fix:
        m = math.ceil(cycles_per_fix / CYCLE_FACTOR_LIMIT)
    return 1, m


def thin_fixes(fix_times, keep_every: int, period: float) -> np.ndarray:
    """Indices of the fixes kept when only every ``keep_every``-th is wanted: a fix is kept
    once it lies at least ``keep_every - 1/2`` periods after the last one kept, so an
    outage restarts the count at the next fix. ``[K]`` int64."""
    fix_times = np.asarray(fix_times, np.float64)
    if keep_every <= 1:
        return np.arange(fix_times.size)
    kept, last = [], -np.inf
    for i, t in enumerate(fix_times):
        if t - last >= (keep_every - 0.5) * period * (1.0 - GAP_TOLERANCE):
            kept.append(i)
            last = t
    return np.asarray(kept, np.int64)


def gap_periods(gaps, period: float) -> np.ndarray:
    """How many GNSS periods each gap between fixes spans: its length in periods rounded
    half up, with a tolerance of :data:`GAP_TOLERANCE` periods so that float noise around a
    half-integer (1.5 periods +- 1e-12) cannot flip the count. ``[K]`` int64."""
    ratio = np.asarray(gaps, np.float64) / period
    return np.floor(ratio + 0.5 + GAP_TOLERANCE).astype(np.int64)


def decimate_grid(grid: Grid, factor: int) -> Grid:
    """Keep every ``factor``-th epoch (dropping the tail so N divides), R grows by factor.

    The kept epochs end each longer cycle, as :func:`jaxfuse.schema.decimate_gnss` does.
    """
    if factor < 1:
        raise ValueError(f"factor: expected >= 1, got {factor}")
    num_epochs = grid.epoch_times.size // factor
    if num_epochs == 0:
        raise ValueError(f"factor: {factor} exceeds the {grid.epoch_times.size} epochs")
    r = grid.predictions_per_update * factor
    keep = slice(factor - 1, num_epochs * factor, factor)
    return Grid(
        step_times=grid.step_times[: num_epochs * r],
        initial_time=grid.initial_time,
        epoch_times=grid.epoch_times[keep],
        fix_index=grid.fix_index[keep],
        predictions_per_update=r,
    )


def resample(t_new, t, values) -> np.ndarray:
    """Linear interpolation of a stream onto new times, column by column.

    Times that equal the stream's own are passed through bit for bit (so an exported
    drive reads back identically).

    Args:
      t_new: ``[K]`` times, s.
      t: ``[M]`` the stream's times, s, increasing.
      values: ``[M]`` or ``[M, C]`` samples.

    Returns:
      ``[K]`` or ``[K, C]`` float64.
    """
    t_new = np.asarray(t_new, np.float64)
    t = np.asarray(t, np.float64)
    values = np.asarray(values, np.float64)
    if t.shape == t_new.shape and np.array_equal(t, t_new):
        return values.copy()
    if values.ndim == 1:
        return np.interp(t_new, t, values)
    return np.stack([np.interp(t_new, t, column) for column in values.T], axis=-1)


def resample_angle(t_new, t, angle) -> np.ndarray:
    """:func:`resample` for an angle in radians: unwrapped, interpolated, wrapped."""
    t_new = np.asarray(t_new, np.float64)
    if np.shape(t) == t_new.shape and np.array_equal(t, t_new):
        return np.asarray(angle, np.float64).copy()
    return wrap_angle(np.interp(t_new, t, np.unwrap(np.asarray(angle, np.float64))))


# A truth (reference system) interval longer than this many times its median, and than
# TRUTH_GAP_MIN_S, is a dropout: the reference is not interpolated across it.
TRUTH_GAP_FACTOR = 3.0
TRUTH_GAP_MIN_S = 0.25


def truth_gaps(times, t) -> np.ndarray:
    """``[K]`` bool: the ``times`` that fall inside a dropout of a truth sampled at ``t``
    (an interval above :data:`TRUTH_GAP_FACTOR` times the median and
    :data:`TRUTH_GAP_MIN_S`), or outside its span by more than half that limit."""
    times = np.asarray(times, np.float64)
    t = np.asarray(t, np.float64)
    intervals = np.diff(t)
    limit = max(TRUTH_GAP_FACTOR * float(np.median(intervals)), TRUTH_GAP_MIN_S)
    after = np.clip(np.searchsorted(t, times), 1, t.size - 1)
    spanning = intervals[after - 1] > limit
    on_a_sample = (t[after] == times) | (t[after - 1] == times)
    outside = (times < t[0] - limit / 2) | (times > t[-1] + limit / 2)
    return (spanning & ~on_a_sample & (times > t[0]) & (times < t[-1])) | outside


def resample_truth(grid: Grid, t, state) -> np.ndarray:
    """Truth [x, y, v, psi] at the initial time and every step, ``[T + 1, 4]`` float64;
    NaN inside the truth's dropouts (:func:`truth_gaps`), which are not interpolated."""
    times = np.concatenate([[grid.initial_time], grid.step_times])
    state = np.asarray(state, np.float64)
    resampled = np.concatenate(
        [resample(times, t, state[:, :3]), resample_angle(times, t, state[:, 3])[:, None]],
        axis=-1,
    )
    if np.size(t) > 1:
        resampled[truth_gaps(times, t)] = np.nan
    return resampled


def fix_rms(fix_t, fix_en, truth_t, truth_en, shifts) -> np.ndarray:
    """RMS horizontal distance, m, of fixes to the truth at (fix time - shift), per shift.

    Args:
      fix_t: ``[M]`` fix times, s.
      fix_en: ``[M, 2]`` fix east, north, m.
      truth_t: ``[K]`` truth times, s, increasing.
      truth_en: ``[K, 2]`` truth east, north, m.
      shifts: ``[S]`` shifts, s.

    Returns:
      ``[S]``; fixes whose shifted time falls outside the truth are left out (NaN where
      none is left).
    """
    fix_t = np.asarray(fix_t, np.float64)
    fix_en = np.asarray(fix_en, np.float64)
    truth_t = np.asarray(truth_t, np.float64)
    truth_en = np.asarray(truth_en, np.float64)
    t = fix_t[None, :] - np.asarray(shifts, np.float64)[:, None]
    inside = (t >= truth_t[0]) & (t <= truth_t[-1])
    east = np.interp(t, truth_t, truth_en[:, 0]) - fix_en[None, :, 0]
    north = np.interp(t, truth_t, truth_en[:, 1]) - fix_en[None, :, 1]
    sq = np.where(inside, east**2 + north**2, 0.0)
    count = inside.sum(1)
    return np.where(count > 0, np.sqrt(sq.sum(1) / np.maximum(count, 1)), np.nan)


def estimate_latency(fix_t, fix_en, truth_t, truth_en, shifts=LATENCY_SEARCH) -> float:
    """The fix latency, s: the shift in ``shifts`` (evenly spaced) minimising
    :func:`fix_rms`, refined by a parabola through the best three.

    The result lies within half a search step of ``shifts``' range; one at its edge means
    the minimum may lie beyond it. NaN where no shift leaves a fix inside the truth.
    """
    shifts = np.asarray(shifts, np.float64)
    errors = fix_rms(fix_t, fix_en, truth_t, truth_en, shifts)
    if not np.all(np.isfinite(errors)):
        return float("nan")
    i = int(np.clip(np.argmin(errors), 1, shifts.size - 2))
    e0, e1, e2 = errors[i - 1 : i + 2]
    curvature = e0 - 2 * e1 + e2
    offset = 0.5 * (e0 - e2) / curvature if curvature > 0 else 0.0
    return float(shifts[i] + np.clip(offset, -1.0, 1.0) * (shifts[1] - shifts[0]))


def fill_missing(times, values, names, source: str) -> np.ndarray:
    """NaN samples of each column, linearly interpolated in time from the nearest finite
    samples (held at the ends); each repaired column is counted in an
    :class:`~jaxfuse.schema.InputWarning`. A column with no finite sample stays NaN.

    Args:
      times: ``[K]`` sample times, s.
      values: ``[K, C]`` samples.
      names: the C column names, for the warning.
      source: the file or stream, for the warning.

    Returns:
      ``[K, C]`` float64 samples.
    """
    values = np.array(values, np.float64)
    repaired = []
    for column, name in enumerate(names):
        finite = np.isfinite(values[:, column])
        if finite.all() or not finite.any():
            continue
        values[~finite, column] = np.interp(
            times[~finite], times[finite], values[finite, column]
        )
        repaired.append(f"{name} ({int((~finite).sum())})")
    if repaired:
        warnings.warn(
            f"{source}: NaN samples interpolated from their neighbours in column(s) "
            f"{', '.join(repaired)}",
            InputWarning,
            stacklevel=2,
        )
    return values


def assemble_drive(grid: Grid, imu, chassis, gnss: GnssTable, truth_with_initial) -> Drive:
    """A :class:`Drive` from streams already on the grid and fixes at their own times.

    Args:
      grid: the :class:`Grid`.
      imu: ``[T, 6]`` IMU on the steps, vehicle frame.
      chassis: ``[T, 10]`` chassis channels on the steps.
      gnss: the fixes; epoch n reads fix ``grid.fix_index[n]``.
      truth_with_initial: ``[T + 1, 4]`` truth at the initial time, then every step.

    Returns:
      The drive, float32 (int32 labels, bool availability); epochs without a row have NaN
      values, UNKNOWN solution type and environment, are not available and have the
      median latency of the available fixes (so a constant latency stays constant; 0
      where there is none).
    """
    num_steps = grid.step_times.size
    for name, array, width in (("imu", imu, IMU_DIM), ("chassis", chassis, CHASSIS_DIM)):
        if np.shape(array) != (num_steps, width):
            raise ValueError(f"{name}: expected shape {(num_steps, width)}, got {np.shape(array)}")
    if np.shape(truth_with_initial) != (num_steps + 1, STATE_DIM):
        raise ValueError(
            f"truth: expected shape {(num_steps + 1, STATE_DIM)}, "
            f"got {np.shape(truth_with_initial)}"
        )
    index = grid.fix_index
    matched = index >= 0
    take = np.where(matched, index, 0)

    def gather(values, fill):
        out = np.asarray(values)[take]
        mask = matched.reshape(matched.shape + (1,) * (out.ndim - 1))
        return np.where(mask, out, fill)

    latency = np.asarray(gnss.latency, np.float64)
    finite = latency[np.asarray(gnss.available, bool) & np.isfinite(latency)]
    latency_fill = float(np.median(finite)) if finite.size else 0.0
    dt = np.diff(np.concatenate([[grid.initial_time], grid.step_times]))
    truth = np.asarray(truth_with_initial, np.float64)
    f32 = np.float32
    return Drive(
        frames=SensorFrames(
            imu=np.asarray(imu, f32), chassis=np.asarray(chassis, f32), dt=dt.astype(f32)
        ),
        gnss=GnssEpochs(
            z=gather(gnss.z, np.nan).astype(f32),
            std=gather(gnss.std, np.nan).astype(f32),
            num_satellites=gather(gnss.num_satellites, np.nan).astype(f32),
            dop=gather(gnss.dop, np.nan).astype(f32),
            solution_type=gather(gnss.solution_type, SolutionType.UNKNOWN).astype(np.int32),
            available=gather(gnss.available, False).astype(bool),
            latency=gather(latency, latency_fill).astype(f32),
        ),
        truth=truth[1:].astype(f32),
        initial_state=truth[0].astype(f32),
        environment=gather(gnss.environment, Environment.UNKNOWN).astype(np.int32),
    )
