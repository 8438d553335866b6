"""Course over ground from the track of the fixes, for receivers that report none.

A receiver that gives position alone (an NMEA GGA logger, many simulators' GNSS sensors)
leaves the learned filter no heading measurement. Its gain is diagonal (``eq:update``), so
it corrects the heading only from a measured course, and a gyro bias then turns the
heading without bound: 0.11 deg/s made 0.2 rad and 12 m of RMSE over a 3-minute drive.
The tuned EKF corrects the heading through its covariance instead. The direction of
travel is in the track itself, so the readers derive a course from it, as a receiver
derives one from its Doppler: the direction of a least-squares velocity through the fixes
of the last ``window_s``, turned on to the newest fix's time by the gyro's yaw over the
half window that the fit lags. Causal: a fix's course uses that fix and earlier ones.

Where the car covered less than ``min_path_m`` in the window (slow, or stopped), or the
fixes scatter about the line by more than ``max_residual_fraction`` of that path (a jump,
a turn too tight for the window), there is no course, as a Doppler receiver gives none
at walking pace. The receiver reports no std for it, and none is invented.
"""

from __future__ import annotations

import numpy as np

WINDOW_S = 1.0  # s of fixes each course is fitted through (at least MIN_FIXES of them)
MIN_FIXES = 3
MIN_PATH_M = 5.0  # m driven over the window, below which the direction is noise
MAX_RESIDUAL_FRACTION = 0.2  # RMS scatter about the fitted line, as a share of the path


def course_from_fixes(t: np.ndarray, xy: np.ndarray, usable: np.ndarray,
                      gyro_t: np.ndarray, gyro_z: np.ndarray,
                      window_s: float = WINDOW_S, min_path_m: float = MIN_PATH_M,
                      max_residual_fraction: float = MAX_RESIDUAL_FRACTION) -> np.ndarray:
    """The course over ground at each fix, from the fixes before it.

    Args:
      t: ``[M]`` fix times, s, strictly increasing.
      xy: ``[M, 2]`` positions, m east and north.
      usable: ``[M]`` bool, the fixes to use (available, finite position).
      gyro_t, gyro_z: ``[K]`` the gyro's times (s, increasing) and yaw rate (rad/s,
        about vehicle z, no NaN), to carry the fit's course from the window's mean time
        to the fix's.
      window_s: seconds of fixes per fit, widened to hold :data:`MIN_FIXES` at the
        receiver's median period.
      min_path_m, max_residual_fraction: see the module docstring.

    Returns:
      ``[M]`` ENU yaw of the direction of travel, rad in (-pi, pi]; NaN where there is
      none (the fix unusable, too few fixes, too short or too scattered a track).
    """
    t = np.asarray(t, np.float64)
    xy = np.asarray(xy, np.float64)
    usable = np.asarray(usable, bool) & np.all(np.isfinite(xy), axis=1)
    course = np.full(t.size, np.nan)
    index = np.flatnonzero(usable)
    if index.size < MIN_FIXES:
        return course
    ts, ps = t[index], xy[index]
    window = max(window_s, (MIN_FIXES - 0.5) * float(np.median(np.diff(ts))))
    # A fix exactly one window back is out, whatever the float noise of the stamps.
    first = np.searchsorted(ts, ts - window + 1e-6, side="right")
    rows = np.arange(ts.size)
    span = int(np.max(rows - first)) + 1
    # Sums over each fix's window, centred on that fix so that clock and map origins
    # cost no precision; the window is at most `span` fixes, added by shifted slices.
    sums = np.zeros((7, ts.size))  # n, t, tt, x, tx, y, ty
    squares = np.zeros((2, ts.size))  # xx, yy
    for k in range(span):
        inside = rows - k >= first
        j = np.maximum(rows - k, 0)
        dt, dp = ts[j] - ts, ps[j] - ps
        terms = np.stack([np.ones_like(dt), dt, dt * dt, dp[:, 0], dt * dp[:, 0],
                          dp[:, 1], dt * dp[:, 1]])
        sums += np.where(inside, terms, 0.0)
        squares += np.where(inside, dp.T**2, 0.0)
    n, st, stt, sx, stx, sy, sty = sums
    n_safe = np.maximum(n, 1.0)
    ctt = stt - st * st / n_safe
    ok = (n >= MIN_FIXES) & (ctt > 0)
    ctt_safe = np.where(ok, ctt, 1.0)
    vx = (stx - st * sx / n_safe) / ctt_safe
    vy = (sty - st * sy / n_safe) / ctt_safe
    residual = (squares[0] - sx * sx / n_safe - vx * (stx - st * sx / n_safe)
                + squares[1] - sy * sy / n_safe - vy * (sty - st * sy / n_safe))
    residual_rms = np.sqrt(np.maximum(residual, 0.0) / n_safe)
    path = np.hypot(vx, vy) * (ts - ts[first])
    ok &= (path >= min_path_m) & (residual_rms <= max_residual_fraction * path)
    yaw = _yaw_integral(gyro_t, gyro_z)
    mean_t = ts + st / n_safe
    turned = np.interp(ts, gyro_t, yaw) - np.interp(mean_t, gyro_t, yaw)
    fitted = np.angle(np.exp(1j * (np.arctan2(vy, vx) + turned)))
    course[index] = np.where(ok, fitted, np.nan)
    return course


def _yaw_integral(t: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """``[K]`` the trapezoid integral of ``rate`` from ``t[0]``."""
    steps = np.diff(t) * 0.5 * (rate[1:] + rate[:-1])
    return np.concatenate([[0.0], np.cumsum(steps)])
