"""The data schema: sensor frames, GNSS epochs, drives and filter cycles.

Every array in jaxfuse is SI and float32 unless a docstring says otherwise.

Frames
------
* Vehicle frame: x forward, y left, z up (ISO 8855).
* World frame: local ENU in metres around a per-drive origin. Heading ``psi`` is the
  ENU yaw, counter-clockwise from east, wrapped to [-pi, pi); so x' = v cos(psi) and
  y' = v sin(psi). Speed ``v`` is signed: negative while reversing.

Timing
------
A drive is a sequence of ``T`` prediction steps (100 Hz nominal, but the per-step ``dt`` is
data: the filter never assumes 10 ms) and ``N`` GNSS epochs. Epochs are aligned to the
prediction grid: epoch ``n`` belongs to step ``(n + 1) * R - 1`` where ``R = T // N`` is the
number of predictions per update (20 for 100 Hz / 5 Hz). A reader of asynchronous logs
resamples onto this grid. ``initial_state`` is the truth one step before step 0, i.e. the
state the filter starts from.

A receiver's fix may describe the vehicle some time before its epoch's step (its
latency). The latency is data, per epoch (``GnssEpochs.latency``, seconds): receivers
differ (0 to 200 ms is common), so no model or filter holds one fixed value. Filters
compare the fix with their prediction at that earlier time (:func:`state_at_fix`,
interpolated between prediction steps) and correct the current prediction with the
innovation; a reader that already moved fixes to their measurement times (comma2k19)
gives a latency of 0. Latencies beyond one cycle are clipped to the cycle's start.

No geometry
-----------
Receivers keep emitting fixes they cannot measure: in tunnels they repeat the last fix
or extrapolate it, flagged only by a DOP of 99.99 or by fewer than four satellites, while
the solution type and std may still say "RTK fixed, 1 cm". :func:`has_geometry` is the
one rule every filter applies: a fix whose own flags say there is no geometry is not a
measurement (an unreported DOP or satellite count does not count against it).

Absent data
-----------
A quality field the receiver does not report (DOP on a u-blox fix, say) is NaN, and an
unreported solution type is ``SolutionType.UNKNOWN`` (-1). A component of ``z`` that is not
measured (no dual-antenna heading) is NaN: every filter treats that component as
unobserved on that epoch (no correction of it), and the networks see a presence flag
beside a zeroed value instead of the NaN.

Validation
----------
Inside ``jit`` nothing can be raised on values, so the filters are written to stay
finite on anything a receiver sends (garbage fixes, NaN or inf fields, negative std).
Before that, :func:`validate_inputs` checks concrete inputs on the host at the public
entry points (``filter.make_run`` / ``make_step``, evaluation, training): non-finite or
out-of-range frames and unit errors raise a ValueError naming the field, the index, the
expected range and the value; an available epoch whose position is NaN is usable as a
missing epoch, and is turned into one with an :class:`InputWarning`. Readers repair what
can be repaired (NaN IMU or chassis samples are interpolated, counted and warned about,
see :mod:`jaxfuse.io.resample`) before they build a drive.

The control vector
------------------
u = [v, a, omega] is read from the frames in exactly one place, :func:`control_from_frames`:
v is the chassis' nominal speed, a is the chassis' forward acceleration, omega is the IMU's
yaw rate gz.
"""

from __future__ import annotations

import enum
import warnings
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

STATE_DIM = 4  # [x, y, v, psi]
STATE_NAMES = ("x", "y", "v", "psi")
CONTROL_DIM = 3  # [v, a, omega]

# IMU channels, 100 Hz, vehicle frame.
IMU_CHANNELS = ("ax", "ay", "az", "gx", "gy", "gz")  # specific force m/s^2, rate rad/s
GRAVITY = 9.81  # m/s^2: what az reads at rest (z up)
IMU_DIM = len(IMU_CHANNELS)
IMU_GZ = IMU_CHANNELS.index("gz")

# Chassis channels, 100 Hz: exactly the paper's list (Section III-B).
CHASSIS_CHANNELS = (
    "speed",  # nominal vehicle speed, m/s, negative when reversing
    "wheel_fl",  # wheel speeds, m/s (unsigned, as tone wheels read them)
    "wheel_fr",
    "wheel_rl",
    "wheel_rr",
    "steering_wheel_angle",  # rad, positive turning left
    "stationary",  # 0/1 flag
    "accel_forward",  # m/s^2, vehicle x
    "accel_lateral",  # m/s^2, vehicle y
    "yaw_rate",  # rad/s, about vehicle z
)
CHASSIS_DIM = len(CHASSIS_CHANNELS)
CHASSIS_SPEED = CHASSIS_CHANNELS.index("speed")
CHASSIS_WHEELS = slice(1, 5)
CHASSIS_STEERING = CHASSIS_CHANNELS.index("steering_wheel_angle")
CHASSIS_STATIONARY = CHASSIS_CHANNELS.index("stationary")
CHASSIS_ACCEL_FORWARD = CHASSIS_CHANNELS.index("accel_forward")
CHASSIS_ACCEL_LATERAL = CHASSIS_CHANNELS.index("accel_lateral")
CHASSIS_YAW_RATE = CHASSIS_CHANNELS.index("yaw_rate")

# Physical limits on |value|: beyond them a value is a unit error (km/h, degrees, deg/s,
# mm/s^2), not a measurement. Readers and :func:`validate_inputs` refuse it.
MAX_SPEED = 100.0  # m/s
MAX_ANGLE = 2.0 * np.pi  # rad
MAX_STEERING = 4.0 * np.pi  # rad; two turns of the wheel either way
MAX_RATE = 10.0  # rad/s
MAX_ACCEL = 100.0  # m/s^2
STATIONARY_SPEED = 0.1  # m/s, below which a car with no stationary flag counts as standing
MAX_DT = 1.0  # s between prediction steps; a longer gap is a break in the log
MAX_LATENCY = 1.0  # s; an older fix is a clock error (ms or a wrong time base), not a lag


class SolutionType(enum.IntEnum):
    """GNSS solution type as receivers report it (u-blox / NMEA fix quality order)."""

    UNKNOWN = -1
    NONE = 0
    SINGLE = 1
    DGNSS = 2
    RTK_FLOAT = 3
    RTK_FIXED = 4


NUM_SOLUTION_TYPES = 5  # NONE .. RTK_FIXED; UNKNOWN is encoded as no type


class Environment(enum.IntEnum):
    """GNSS environment label of an epoch (simulated drives; real logs use UNKNOWN)."""

    UNKNOWN = -1
    OPEN_SKY = 0
    URBAN_CANYON = 1
    DENSE_CANOPY = 2
    TUNNEL = 3
    OVERPASS = 4
    REACQUISITION = 5


class SensorFrames(NamedTuple):
    """IMU and chassis samples on the prediction grid.

    Attributes:
      imu: ``[..., T, 6]`` specific force ax, ay, az (m/s^2) and angular rate gx, gy, gz
        (rad/s), vehicle frame.
      chassis: ``[..., T, 10]`` channels in :data:`CHASSIS_CHANNELS` order.
      dt: ``[..., T]`` seconds since the previous step (> 0).
    """

    imu: chex.Array
    chassis: chex.Array
    dt: chex.Array


class GnssEpochs(NamedTuple):
    """GNSS receiver output at the update rate.

    Attributes:
      z: ``[..., N, 4]`` measurement [x, y, v, psi] in the world frame (m, m, m/s, rad); the
        full state, so H = I. Any value (NaN allowed) where ``available`` is False; NaN in a
        component that the receiver does not measure.
      std: ``[..., N, 4]`` the receiver's reported standard deviations of z (m, m, m/s, rad),
        NaN where not reported.
      num_satellites: ``[..., N]`` satellites tracked (float, >= 0; NaN if not reported).
      dop: ``[..., N]`` (horizontal) dilution of precision (dimensionless; NaN if not
        reported).
      solution_type: ``[..., N]`` int32, a :class:`SolutionType`.
      available: ``[..., N]`` bool, False for epochs with no message: the filter skips them.
      latency: ``[..., N]`` float, seconds (>= 0): how old the fix is at its epoch's step,
        i.e. z describes the vehicle ``latency`` s before it. 0 where a reader already
        moved the fix to its measurement time.
    """

    z: chex.Array
    std: chex.Array
    num_satellites: chex.Array
    dop: chex.Array
    solution_type: chex.Array
    available: chex.Array
    latency: chex.Array


class Drive(NamedTuple):
    """One drive or segment: what sensors saw, and the truth.

    Attributes:
      frames: :class:`SensorFrames` with ``T`` steps.
      gnss: :class:`GnssEpochs` with ``N`` epochs, ``T % N == 0``.
      truth: ``[..., T, 4]`` true [x, y, v, psi] at every step.
      initial_state: ``[..., 4]`` true state one step before step 0.
      environment: ``[..., N]`` int32 :class:`Environment` label per epoch.
    """

    frames: SensorFrames
    gnss: GnssEpochs
    truth: chex.Array
    initial_state: chex.Array
    environment: chex.Array


class Estimates(NamedTuple):
    """What every method (the learned filter and each baseline) returns from ``run``.

    Attributes:
      predicted: ``[..., N, R, 4]`` state after each prediction step.
      updated: ``[..., N, 4]`` state after each cycle's update (= the last prediction where
        the epoch had no message).
    """

    predicted: chex.Array
    updated: chex.Array


class Cycles(NamedTuple):
    """A drive cut into filter cycles of R predictions and one update (the filter's input).

    Attributes:
      frames: :class:`SensorFrames` with arrays ``[..., N, R, C]`` (dt ``[..., N, R]``).
      gnss: :class:`GnssEpochs` with arrays ``[..., N, ...]``; epoch n is read after the
        R-th prediction of cycle n.
    """

    frames: SensorFrames
    gnss: GnssEpochs


def _expect_shape(name: str, array, expected: tuple[int | None, ...]) -> None:
    """Raise a ValueError naming ``name`` unless ``array``'s trailing dims match."""
    shape = tuple(np.shape(array))
    tail = shape[len(shape) - len(expected) :] if len(shape) >= len(expected) else None
    if tail is None or any(e is not None and e != a for e, a in zip(expected, tail, strict=True)):
        want = "[..., " + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(shape)}")


def check_cycles(cycles: Cycles) -> tuple[int, int]:
    """Check the shapes of a filter input; returns (N, R).

    Works on traced values too (shapes are static), so filters call it at trace time.

    Raises:
      ValueError: naming the first field whose shape or dtype is wrong.
    """
    frames, gnss = cycles.frames, cycles.gnss
    _expect_shape("frames.dt", frames.dt, (None, None))
    n, r = np.shape(frames.dt)[-2:]
    _expect_shape("frames.imu", frames.imu, (n, r, IMU_DIM))
    _expect_shape("frames.chassis", frames.chassis, (n, r, CHASSIS_DIM))
    _expect_shape("gnss.z", gnss.z, (n, STATE_DIM))
    _expect_shape("gnss.std", gnss.std, (n, STATE_DIM))
    for name in ("num_satellites", "dop", "solution_type", "available", "latency"):
        _expect_shape(f"gnss.{name}", getattr(gnss, name), (n,))
    for name, array in (("frames.imu", frames.imu), ("frames.chassis", frames.chassis),
                        ("frames.dt", frames.dt), ("gnss.z", gnss.z), ("gnss.std", gnss.std),
                        ("gnss.latency", gnss.latency)):
        if not jnp.issubdtype(jnp.result_type(array), jnp.floating):
            raise ValueError(f"{name}: expected a float array, got {jnp.result_type(array)}")
    if not jnp.issubdtype(jnp.result_type(gnss.solution_type), jnp.integer):
        raise ValueError(
            f"gnss.solution_type: expected an integer array, got "
            f"{jnp.result_type(gnss.solution_type)}"
        )
    if jnp.result_type(gnss.available) != jnp.bool_:
        raise ValueError(f"gnss.available: expected a bool array, got "
                         f"{jnp.result_type(gnss.available)}")
    return n, r


def state_ages(dt: chex.Array) -> chex.Array:
    """``[..., R + 1]`` how old each of a cycle's states is at its epoch (s): the state it
    started from, then the state after each of its R steps ``dt`` ``[..., R]``; decreasing
    to 0."""
    later = jnp.cumsum(dt[..., ::-1], axis=-1)[..., ::-1]
    return jnp.concatenate([later, jnp.zeros_like(later[..., :1])], axis=-1)


def state_at_fix(
    start: chex.Array, predicted: chex.Array, dt: chex.Array, latency: chex.Array
) -> chex.Array:
    """The predicted state when a delayed fix was measured, ``latency`` s before the epoch.

    Linear interpolation between the cycle's states (heading along the short arc);
    latencies beyond the cycle are clipped to its start. Differentiable in the states.

    Args:
      start: ``[..., 4]`` the state the cycle's predictions started from.
      predicted: ``[..., R, 4]`` the cycle's predictions; the last is at the epoch.
      dt: ``[..., R]`` the steps' lengths, s.
      latency: ``[...]`` the fix's age at the epoch, s (NaN or negative: 0).

    Returns:
      ``[..., 4]``.
    """
    states = jnp.concatenate([start[..., None, :], predicted], axis=-2)  # [..., R + 1, 4]
    age = state_ages(dt)
    wanted = jnp.clip(jnp.nan_to_num(latency, nan=0.0), 0.0, age[..., 0])
    # Index i with age[i] >= wanted >= age[i + 1].
    upper = jnp.sum(age[..., 1:] >= wanted[..., None], axis=-1)
    i = jnp.clip(upper, 0, age.shape[-1] - 2)
    take = lambda a, j: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]
    span = take(age, i) - take(age, i + 1)
    frac = jnp.where(span > 0, (take(age, i) - wanted) / jnp.where(span > 0, span, 1.0), 0.0)
    older = jnp.take_along_axis(states, i[..., None, None], axis=-2)[..., 0, :]
    newer = jnp.take_along_axis(states, (i + 1)[..., None, None], axis=-2)[..., 0, :]
    step = newer - older
    step = step.at[..., 3].set(jnp.mod(step[..., 3] + jnp.pi, 2.0 * jnp.pi) - jnp.pi)
    out = older + frac[..., None] * step
    return out.at[..., 3].set(jnp.mod(out[..., 3] + jnp.pi, 2.0 * jnp.pi) - jnp.pi)


NO_GEOMETRY_DOP = 99.0  # receivers flag stale and extrapolated fixes with DOP 99.99
MIN_FIX_SATELLITES = 4  # no position solution from fewer


def has_geometry(gnss: GnssEpochs) -> chex.Array:
    """False where the fix's own flags say it was not measured: DOP >= 99 or fewer than 4
    satellites (whatever std and solution type it reports); an unreported (NaN) DOP or
    satellite count does not count against it. ``[...]`` bool."""
    return ~(gnss.dop >= NO_GEOMETRY_DOP) & ~(gnss.num_satellites < MIN_FIX_SATELLITES)


# A GNSS speed counts as one only if it agrees with the chassis' speed within (absolute
# m/s, fraction of the speed): wheel-speed scale errors are 1-2 %, a fix latency of 0.1 s
# at 3 m/s^2 is 0.3 m/s (a harder brake only hands the speed to the chassis); a stale fix
# repeats a speed the car left long ago, and a single antenna's unsigned speed reads
# +|v| while the car reverses.
SPEED_AGREEMENT = (0.75, 0.05)


def speed_agrees(gnss: GnssEpochs, chassis_speed: chex.Array) -> chex.Array:
    """``[...]`` bool: the fix's speed is within :data:`SPEED_AGREEMENT` of
    ``chassis_speed`` (m/s) and physical (False where it is NaN)."""
    z_v = jnp.where(jnp.isfinite(gnss.z[..., 2]), gnss.z[..., 2], jnp.inf)
    tolerance = SPEED_AGREEMENT[0] + SPEED_AGREEMENT[1] * jnp.abs(chassis_speed)
    return (jnp.abs(z_v - chassis_speed) <= tolerance) & (jnp.abs(z_v) <= MAX_SPEED)


def without_contradicted_speed(gnss: GnssEpochs, chassis_speed: chex.Array) -> GnssEpochs:
    """``gnss`` with NaN for each finite speed that disagrees with ``chassis_speed``
    ``[...]`` (m/s, one per epoch; :func:`speed_agrees`)."""
    z = jnp.asarray(gnss.z)
    contradicted = jnp.isfinite(z[..., 2]) & ~speed_agrees(gnss, chassis_speed)
    return gnss._replace(z=z.at[..., 2].set(jnp.where(contradicted, jnp.nan, z[..., 2])))


# A heading fix worth less than this (rad, 1 sigma) is no measurement. A single antenna's
# course is the direction of its Doppler velocity, so its error is the Doppler noise over
# the speed: at walking pace tenths of a radian. The tuned EKF weighs courses by their
# std; the learned gain, trained on courses from 1.5 m/s at most (the SPP and phone
# receivers), took 0.3 to 0.5 of courses 0.05 to 0.15 rad off below 2 m/s on drives from
# outside the simulator, and held their error through the stop that followed. A fix
# counts as vague only where both its reported std (if any) and the std of a Doppler
# course at the chassis' speed (COURSE_DOPPLER_STD over it) exceed this: a dual antenna's
# heading stays at any speed, and a receiver that states a 95 % figure loses no more
# courses than one that states none (below 2 m/s).
MAX_HEADING_STD = 0.05
COURSE_DOPPLER_STD = 0.1  # m/s: Doppler speed noise, 0.03 open sky to 0.1-0.5 in canyons


def heading_std(gnss: GnssEpochs, chassis_speed: chex.Array) -> chex.Array:
    """``[...]`` the heading fix's std as :func:`without_vague_heading` reads it (rad): the
    smaller of the reported one and that of a Doppler course at ``chassis_speed`` (m/s),
    :data:`COURSE_DOPPLER_STD` over the speed; the latter alone where none is reported."""
    reported = jnp.asarray(gnss.std)[..., 3]
    implied = COURSE_DOPPLER_STD / jnp.maximum(jnp.abs(chassis_speed), 1e-3)
    return jnp.where(jnp.isfinite(reported) & (reported > 0),
                     jnp.minimum(reported, implied), implied)


def without_vague_heading(gnss: GnssEpochs, chassis_speed: chex.Array) -> GnssEpochs:
    """``gnss`` with NaN for each heading fix whose std (:func:`heading_std`) exceeds
    :data:`MAX_HEADING_STD`; ``chassis_speed`` ``[...]`` m/s, one per epoch."""
    z = jnp.asarray(gnss.z)
    vague = heading_std(gnss, chassis_speed) > MAX_HEADING_STD
    return gnss._replace(z=z.at[..., 3].set(jnp.where(vague, jnp.nan, z[..., 3])))


def screened(gnss: GnssEpochs, chassis_speed: chex.Array) -> GnssEpochs:
    """``gnss`` as the learned filter reads it: without the speeds the chassis' speed
    ``[...]`` (m/s, one per epoch) contradicts and without vague headings
    (:func:`without_contradicted_speed`, :func:`without_vague_heading`)."""
    return without_vague_heading(without_contradicted_speed(gnss, chassis_speed),
                                 chassis_speed)


def usable(gnss: GnssEpochs) -> chex.Array:
    """Epochs a filter updates with: a message whose flags do not deny its geometry."""
    return gnss.available & has_geometry(gnss)


def trim_epochs(drive: Drive, multiple: int) -> Drive:
    """Drop trailing cycles so the epoch count is a multiple of ``multiple`` (so that
    :func:`decimate_gnss` by any divisor of it applies); works with a batch axis too."""
    r = predictions_per_update(drive)
    keep = drive.gnss.available.shape[-1] // multiple * multiple
    if keep == 0:
        raise ValueError(f"multiple: the drive has fewer than {multiple} epochs")
    g, f, steps = drive.gnss, drive.frames, keep * r
    return Drive(
        frames=SensorFrames(f.imu[..., :steps, :], f.chassis[..., :steps, :], f.dt[..., :steps]),
        gnss=GnssEpochs(*(a[..., :keep, :] if a.ndim > g.available.ndim else a[..., :keep]
                          for a in map(np.asarray, g))),
        truth=drive.truth[..., :steps, :],
        initial_state=drive.initial_state,
        environment=drive.environment[..., :keep],
    )


def split_windows(drive: Drive, num_steps: int) -> Drive:
    """Cut one drive (no batch axis) into consecutive windows of ``num_steps`` steps, each
    initialised from the truth one step before it; returns a batch ``[W, ...]`` (the tail
    shorter than a window is dropped). ``num_steps`` must be a multiple of R."""
    r = predictions_per_update(drive)
    if num_steps % r or num_steps <= 0:
        raise ValueError(f"num_steps: expected a positive multiple of R = {r}, got {num_steps}")
    count = drive.truth.shape[0] // num_steps
    if count == 0:
        raise ValueError(
            f"num_steps: the drive has {drive.truth.shape[0]} steps, fewer than {num_steps}"
        )
    per_epoch = num_steps // r

    def cut(a, per):
        return np.asarray(a)[: count * per].reshape(count, per, *np.shape(a)[1:])

    starts = np.concatenate(
        [np.asarray(drive.initial_state)[None],
         np.asarray(drive.truth)[num_steps - 1 : (count - 1) * num_steps : num_steps]]
    )
    return Drive(
        frames=SensorFrames(*(cut(a, num_steps) for a in drive.frames)),
        gnss=GnssEpochs(*(cut(a, per_epoch) for a in drive.gnss)),
        truth=cut(drive.truth, num_steps),
        initial_state=starts,
        environment=cut(drive.environment, per_epoch),
    )


def _from_cycle(drive: Drive, n: int, initial_state: np.ndarray) -> Drive:
    """One drive (no batch axis) from its cycle ``n`` on, started at ``initial_state``."""
    r = predictions_per_update(drive)
    return Drive(
        frames=SensorFrames(*(np.asarray(a)[n * r :] for a in drive.frames)),
        gnss=GnssEpochs(*(np.asarray(a)[n:] for a in drive.gnss)),
        truth=np.asarray(drive.truth)[n * r :],
        initial_state=initial_state,
        environment=np.asarray(drive.environment)[n:],
    )


def from_first_truth(drive: Drive) -> Drive:
    """A drive (no batch axis) whose truth starts late (a log's reference still
    initialising) from the first cycle whose preceding step has a finite truth, started
    there; unchanged if its initial state is finite.

    Raises:
      ValueError: no cycle boundary has a finite truth.
    """
    if np.isfinite(drive.initial_state).all():
        return drive
    r = predictions_per_update(drive)
    boundaries = np.isfinite(np.asarray(drive.truth)[r - 1 :: r]).all(axis=-1)
    if not boundaries[:-1].any():
        raise ValueError("truth: expected a finite truth at a cycle boundary to start the "
                         "filters from, got none")
    n = int(np.argmax(boundaries)) + 1
    return _from_cycle(drive, n, np.asarray(drive.truth)[n * r - 1])


# How far apart two fixes must lie for their direction to stand in for the start's heading
# where the receiver reports none: two metre-level fixes' errors then turn it by ~3 deg.
START_BASELINE_M = 30.0


def start_from_fixes(drive: Drive) -> tuple[Drive, int]:
    """A drive with no truth (no batch axis) started from its own first usable fix that
    gives a heading: (the drive from that fix on, the fix's epoch index in ``drive``).

    The initial state is the fix's position moved on by its latency at its speed, its
    speed (the chassis' where it gives none) and its heading: the fix's ``psi``, else the
    direction to the first later usable fix at least :data:`START_BASELINE_M` away, less
    the direction of that stretch in the car's frame by the gyro and the chassis speed
    (so turns and reversing are taken out). The cycles up to and including that
    fix are dropped, so the filters start at its epoch.

    Raises:
      ValueError: no usable fix with a position and a heading to start from.
    """
    r = predictions_per_update(drive)
    gnss = GnssEpochs(*map(np.asarray, drive.gnss))
    z = np.where(np.asarray(usable(gnss))[:, None], gnss.z, np.nan)
    fixes = np.flatnonzero(np.isfinite(z[:, :2]).all(axis=1))
    speed = np.asarray(drive.frames.chassis)[r - 1 :: r, CHASSIS_SPEED]
    for i, n in enumerate(fixes):
        if n + 1 == z.shape[0]:
            break  # the fix ends the drive: nothing is left to run
        psi = z[n, 3]
        if not np.isfinite(psi):
            away = np.linalg.norm(z[fixes[i + 1 :], :2] - z[n, :2], axis=1) >= START_BASELINE_M
            if not away.any():
                continue
            later = fixes[i + 1 :][np.argmax(away)]
            east, north = z[later, :2] - z[n, :2]
            # The chord's direction, less the direction the gyro and the wheels give the same
            # stretch in the car's frame at the first fix, is the heading there.
            steps = slice((n + 1) * r, (later + 1) * r)
            dt = np.asarray(drive.frames.dt, np.float64)[steps]
            turned = np.cumsum(np.asarray(drive.frames.imu, np.float64)[steps, IMU_GZ] * dt)
            ahead = np.asarray(drive.frames.chassis, np.float64)[steps, CHASSIS_SPEED] * dt
            psi = np.arctan2(north, east) - np.arctan2(np.sum(ahead * np.sin(turned)),
                                                       np.sum(ahead * np.cos(turned)))
        v = z[n, 2] if np.isfinite(z[n, 2]) else speed[n]
        travelled = v * gnss.latency[n]
        state = np.array([z[n, 0] + travelled * np.cos(psi), z[n, 1] + travelled * np.sin(psi),
                          v, np.angle(np.exp(1j * psi))], np.float32)
        return _from_cycle(drive, int(n) + 1, state), int(n)
    raise ValueError(
        f"gnss: expected a usable fix with a position and a heading (its psi, or a later fix "
        f"at least {START_BASELINE_M:.0f} m away) to start from, as the drive has no truth; "
        f"found {fixes.size} usable fixes and none that gives a heading")


def predictions_per_update(drive: Drive) -> int:
    """R = T // N for a drive (static: from shapes)."""
    num_steps = drive.truth.shape[-2]
    num_epochs = drive.gnss.available.shape[-1]
    if num_epochs == 0 or num_steps % num_epochs:
        raise ValueError(
            f"drive: steps T={num_steps} must be a positive multiple of epochs N={num_epochs}"
        )
    return num_steps // num_epochs


def median_cycle_s(drive: Drive) -> float:
    """The median length of one unbatched drive's cycles, s (R steps of data dt each)."""
    r = predictions_per_update(drive)
    return float(np.median(np.asarray(drive.frames.dt, np.float64).reshape(-1, r).sum(-1)))


def to_cycles(frames: SensorFrames, gnss: GnssEpochs) -> Cycles:
    """Reshape frames ``[..., T, C]`` into cycles ``[..., N, R, C]`` with R = T // N.

    Args:
      frames: frames with ``T`` steps.
      gnss: epochs with ``N`` epochs, ``T % N == 0``.

    Returns:
      :class:`Cycles`.
    """
    num_steps = frames.dt.shape[-1]
    num_epochs = gnss.available.shape[-1]
    if num_epochs == 0 or num_steps % num_epochs:
        raise ValueError(
            f"frames.dt: T={num_steps} steps must be a positive multiple of "
            f"gnss.available's N={num_epochs} epochs"
        )
    r = num_steps // num_epochs
    lead = frames.dt.shape[:-1]

    def cut(a):
        return a.reshape(*lead, num_epochs, r, *a.shape[len(lead) + 1 :])

    return Cycles(frames=SensorFrames(*(cut(a) for a in frames)), gnss=gnss)


def drive_cycles(drive: Drive) -> Cycles:
    """The filter input of a drive (see :func:`to_cycles`)."""
    return to_cycles(drive.frames, drive.gnss)


def epoch_truth(drive: Drive) -> chex.Array:
    """True state at each GNSS epoch's step, ``[..., N, 4]``."""
    r = predictions_per_update(drive)
    return drive.truth[..., r - 1 :: r, :]


def fix_truth(drive: Drive) -> chex.Array:
    """True state when each epoch's fix was measured (``gnss.latency`` before the epoch's
    step, interpolated like :func:`state_at_fix`), ``[..., N, 4]``: what a fix is to be
    compared with. With latency 0 this is :func:`epoch_truth`."""
    r = predictions_per_update(drive)
    n = drive.gnss.available.shape[-1]
    lead = drive.truth.shape[:-2]
    truth = drive.truth.reshape(*lead, n, r, STATE_DIM)
    starts = jnp.concatenate([jnp.asarray(drive.initial_state)[..., None, :],
                              truth[..., :-1, -1, :]], axis=-2)
    dt = jnp.asarray(drive.frames.dt).reshape(*lead, n, r)
    return state_at_fix(starts, truth, dt, jnp.asarray(drive.gnss.latency))


def decimate_gnss(drive: Drive, factor: int) -> Drive:
    """Keep every ``factor``-th epoch so the update rate drops by ``factor``.

    The kept epochs are those ending each new, longer cycle (epochs factor-1, 2 factor-1,
    ...), so they stay on the grid convention above and R grows by ``factor``.
    """
    num_epochs = drive.gnss.available.shape[-1]
    if factor < 1 or num_epochs % factor:
        raise ValueError(f"factor: expected a divisor of the {num_epochs} epochs, got {factor}")
    keep = slice(factor - 1, None, factor)
    g = drive.gnss
    gnss = GnssEpochs(*(a[..., keep, :] if a.ndim > g.available.ndim else a[..., keep]
                        for a in map(np.asarray, g)))
    return drive._replace(gnss=gnss, environment=drive.environment[..., keep])


def expand_epochs(drive: Drive, factor: int) -> Drive:
    """Split every cycle into ``factor`` cycles, so the update rate rises by ``factor``
    and R falls by it: each fix ends the last of its cycles, the others carry no message,
    as the simulator writes its 1 Hz phone at 5 Hz. Exact: the frames are unchanged.

    Empty epochs have NaN z, std, satellites and DOP, solution type NONE (UNKNOWN where
    the fix reports none), the fix's latency and environment.
    """
    r = predictions_per_update(drive)
    if factor < 1 or r % factor:
        raise ValueError(f"factor: expected a divisor of R = {r}, got {factor}")
    g = drive.gnss
    epoch_axis = g.available.ndim - 1

    def spread(a, empty=None):
        """Each epoch of ``a`` repeated ``factor`` times, the first ``factor - 1`` copies
        replaced by ``empty`` (a value, or an array shaped like ``a``) where given."""
        a = np.asarray(a)
        out = np.repeat(np.expand_dims(a, epoch_axis + 1), factor, axis=epoch_axis + 1)
        if empty is not None:
            out[(slice(None),) * (epoch_axis + 1) + (slice(0, factor - 1),)] = (
                np.expand_dims(empty, epoch_axis + 1) if np.ndim(empty) else empty)
        return out.reshape(*a.shape[:epoch_axis], a.shape[epoch_axis] * factor,
                           *a.shape[epoch_axis + 1:])

    solution = np.asarray(g.solution_type)
    no_message = np.where(solution == SolutionType.UNKNOWN, SolutionType.UNKNOWN,
                          SolutionType.NONE).astype(solution.dtype)
    gnss = GnssEpochs(
        z=spread(g.z, np.nan), std=spread(g.std, np.nan),
        num_satellites=spread(g.num_satellites, np.nan), dop=spread(g.dop, np.nan),
        solution_type=spread(solution, no_message), available=spread(g.available, False),
        latency=spread(g.latency))
    return drive._replace(gnss=gnss, environment=spread(drive.environment))


def control_from_frames(frames: SensorFrames) -> chex.Array:
    """The control u = [v, a, omega], ``[..., T, 3]``: chassis speed, chassis forward
    acceleration, IMU yaw rate."""
    return jnp.stack(
        [
            frames.chassis[..., CHASSIS_SPEED],
            frames.chassis[..., CHASSIS_ACCEL_FORWARD],
            frames.imu[..., IMU_GZ],
        ],
        axis=-1,
    )


def stack_drives(drives: list[Drive]) -> Drive:
    """Stack same-shaped drives into one batched drive (numpy, leading axis)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *drives)


def drive_arrays(drive: Drive) -> dict[str, np.ndarray]:
    """A drive's arrays by dotted name (``frames.imu``, ``gnss.z``, ``truth``, ...), for
    files that store a drive; :func:`drive_from_arrays` inverts it."""
    out = {}
    for name, value in drive._asdict().items():
        if isinstance(value, tuple):
            out.update({f"{name}.{k}": v for k, v in value._asdict().items()})
        else:
            out[name] = value
    return out


def drive_from_arrays(arrays) -> Drive:
    """The drive whose :func:`drive_arrays` are ``arrays`` (a mapping by dotted name)."""
    def group(cls, prefix):
        return cls(**{k: arrays[f"{prefix}.{k}"] for k in cls._fields})

    return Drive(frames=group(SensorFrames, "frames"), gnss=group(GnssEpochs, "gnss"),
                 truth=arrays["truth"], initial_state=arrays["initial_state"],
                 environment=arrays["environment"])


class InputWarning(UserWarning):
    """Input data that was usable after a documented repair (see "Validation")."""


# Per channel: (limit on |value|, unit, what exceeding it suggests); None: no limit.
_ACCEL_LIMIT = (MAX_ACCEL, "m/s^2", "not m/s^2")
_RATE_LIMIT = (MAX_RATE, "rad/s", "deg/s")
_SPEED_LIMIT = (MAX_SPEED, "m/s", "km/h")
_IMU_LIMITS = (_ACCEL_LIMIT,) * 3 + (_RATE_LIMIT,) * 3
_CHASSIS_LIMITS = (_SPEED_LIMIT,) * 5 + (
    (MAX_STEERING, "rad", "degrees"), None, _ACCEL_LIMIT, _ACCEL_LIMIT, _RATE_LIMIT
)
# z: x and y have no physical limit (a garbage fix is a measurement), only finiteness.
_Z_LIMITS = (None, None, (MAX_SPEED, "m/s", "km/h"), (MAX_ANGLE, "rad", "degrees"))


def _bounds(limits) -> np.ndarray:
    """|value| bounds per channel; NaN compares False, so finiteness is checked too."""
    return np.array([np.finfo(np.float32).max if lim is None else lim[0] for lim in limits])


_IMU_BOUNDS, _CHASSIS_BOUNDS, _Z_BOUNDS = map(_bounds, (_IMU_LIMITS, _CHASSIS_LIMITS, _Z_LIMITS))


def _is_traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


def refuse_first(field: str, mask: np.ndarray, values: np.ndarray, expected: str,
                 hint: str = "") -> None:
    """Raise a ValueError naming ``field``, the first index where ``mask`` holds, what was
    ``expected`` and the value there (then ``hint``); nothing where ``mask`` is all False."""
    if np.any(mask):
        index = tuple(int(i) for i in np.argwhere(mask)[0])
        value = values[index].item()
        shown = f"{value:.6g}" if isinstance(value, float) else value
        raise ValueError(f"{field}: expected {expected}, got {shown} at index {list(index)}"
                         f"{hint}")


def _refuse_channels(field: str, values: np.ndarray, names, limits, allow_nan: bool) -> None:
    for channel, (name, limit) in enumerate(zip(names, limits, strict=True)):
        column = values[..., channel]
        label = f"{field}[..., {channel}] ({name})"
        bad = np.isinf(column) if allow_nan else ~np.isfinite(column)
        if allow_nan:
            refuse_first(label, bad, column, "finite values or NaN (missing)")
        else:
            refuse_first(label, bad, column, "finite values",
                    " (the readers interpolate missing samples; see jaxfuse.io)")
        if limit is not None:
            bound, unit, hint = limit
            refuse_first(label, np.abs(column) > bound, column, f"|value| <= {bound:.4g} {unit}",
                    f" (are the units {hint}?)")


def _quality(values: np.ndarray) -> np.ndarray:
    """NaN (not reported) as 0, inf as -1: valid quality values are then exactly >= 0."""
    return np.nan_to_num(values, nan=0.0, posinf=-1.0, neginf=-1.0)


def validate_inputs(frames: SensorFrames, gnss: GnssEpochs) -> tuple[SensorFrames, GnssEpochs]:
    """Check concrete filter inputs on the host; returns them, repaired where documented.

    Works on any leading shape (frames ``[..., T, C]`` or ``[..., N, R, C]``). Traced
    values (inside a caller's ``jit``) are returned unchecked: shapes are checked at trace
    time by :func:`check_cycles`, and the filters stay finite on any GNSS values. A few
    vectorised comparisons decide that good input is good; only bad input is searched
    for its first offending element.

    Raises:
      ValueError: naming the field and channel, the index, what was expected and the
        value: non-finite frames, dt outside (0, MAX_DT], values beyond the physical
        limits (unit errors), infinite GNSS values, negative std, satellite counts or DOP,
        solution types outside :class:`SolutionType`, |v| or |psi| of z beyond MAX_SPEED
        or MAX_ANGLE.

    Warns:
      InputWarning: available epochs whose x or y is NaN; they become missing epochs.
    """
    if _is_traced((frames, gnss)):
        return frames, gnss
    imu, chassis, dt = (np.asarray(a) for a in frames)
    z, std, sats, dop, solution_type, available, latency = (np.asarray(a) for a in gnss)
    quality = (std, sats, dop)
    good = (
        np.all(np.abs(imu) <= _IMU_BOUNDS)
        and np.all(np.abs(chassis) <= _CHASSIS_BOUNDS)
        and np.all((dt > 0) & (dt <= MAX_DT))
        and np.all(np.abs(np.where(np.isnan(z), 0.0, z)) <= _Z_BOUNDS)
        and all(np.all(_quality(q) >= 0) for q in quality)
        and np.all((solution_type >= min(SolutionType)) & (solution_type <= max(SolutionType)))
        and np.all((latency >= 0) & (latency <= MAX_LATENCY))
    )
    if not good:
        refuse_first("frames.dt", ~(np.isfinite(dt) & (dt > 0) & (dt <= MAX_DT)), dt,
                f"finite step lengths in (0, {MAX_DT}] s")
        _refuse_channels("frames.imu", imu, IMU_CHANNELS, _IMU_LIMITS, allow_nan=False)
        _refuse_channels("frames.chassis", chassis, CHASSIS_CHANNELS, _CHASSIS_LIMITS,
                         allow_nan=False)
        _refuse_channels("gnss.z", z, STATE_NAMES, _Z_LIMITS, allow_nan=True)
        for field, values in zip(("gnss.std", "gnss.num_satellites", "gnss.dop"), quality,
                                 strict=True):
            refuse_first(field, np.isinf(values), values, "finite values or NaN (not reported)")
            refuse_first(field, values < 0, values, ">= 0 or NaN (not reported)")
        refuse_first("gnss.solution_type", ~np.isin(solution_type, [int(s) for s in SolutionType]),
                solution_type, f"one of {[int(s) for s in SolutionType]}")
        refuse_first("gnss.latency", ~((latency >= 0) & (latency <= MAX_LATENCY)), latency,
                     f"a fix age in [0, {MAX_LATENCY}] s", " (milliseconds, or a clock offset?)")

    lost = available & ~np.isfinite(z[..., :2]).all(-1)
    if np.any(lost):
        warnings.warn(
            f"gnss.z: {int(lost.sum())} available epoch(s) have no finite position; they "
            f"are treated as missing epochs (first at index {np.argwhere(lost)[0].tolist()})",
            InputWarning, stacklevel=2,
        )
        gnss = gnss._replace(available=available & ~lost)
    return frames, gnss


def validate_drive(drive: Drive) -> Drive:
    """:func:`validate_inputs` on a drive's frames and epochs; returns the drive, repaired."""
    frames, gnss = validate_inputs(drive.frames, drive.gnss)
    return drive._replace(frames=frames, gnss=gnss)


def validate_cycles(cycles: Cycles) -> Cycles:
    """:func:`check_cycles`, then :func:`validate_inputs`; returns the cycles, repaired."""
    check_cycles(cycles)
    return Cycles(*validate_inputs(cycles.frames, cycles.gnss))
