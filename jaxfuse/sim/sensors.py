"""IMU and chassis sensor models on the 100 Hz grid.

Specific force in the vehicle frame on a road of grade gamma (nose up) and bank phi (left
up), with in-plane kinematic accelerations a_x = dv/dt and a_y = v * yaw_rate:
f = [a_x + g sin(gamma), a_y + g cos(gamma) sin(phi), g cos(gamma) cos(phi)].
Angular rate: the yaw rate about the vertical projected on the tilted axes plus the roll
and pitch rates of the road, w = [phi' + r sin(gamma), -gamma' + r cos(gamma) sin(phi),
r cos(gamma) cos(phi)]. Sensor errors are applied in this order: mounting misalignment,
scale factor, turn-on bias, bias random walk, white noise, road and engine vibration
(:func:`vibration_level` x a white part plus :func:`resonant_noise` parts).

Per-route cars (:class:`jaxfuse.sim.vehicle.Car`) add a mounting tilt and scale the IMU's
turn-on biases and scale factors, set the wheelbase, steering ratio and CAN speed scale,
and may lack chassis channels, which :func:`derive_absent` fills as the readers do.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.io.logformat import derive_missing_chassis
from jaxfuse.sim import processes
from jaxfuse.sim.vehicle import Car, Trajectory, nominal_car


def true_specific_force(traj: Trajectory) -> np.ndarray:
    """Specific force in the vehicle frame, ``[B, T, 3]`` m/s^2 (gravity included)."""
    cg, sg = np.cos(traj.grade), np.sin(traj.grade)
    return np.stack(
        [
            traj.accel + schema.GRAVITY * sg,
            traj.v * traj.yaw_rate + schema.GRAVITY * cg * np.sin(traj.bank),
            schema.GRAVITY * cg * np.cos(traj.bank),
        ],
        axis=-1,
    )


def true_angular_rate(traj: Trajectory) -> np.ndarray:
    """Angular rate in the vehicle frame, ``[B, T, 3]`` rad/s."""
    cg, sg = np.cos(traj.grade), np.sin(traj.grade)
    r = traj.yaw_rate
    return np.stack(
        [
            traj.bank_rate + r * sg,
            -traj.grade_rate + r * cg * np.sin(traj.bank),
            r * cg * np.cos(traj.bank),
        ],
        axis=-1,
    )


def _rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[B, 3, 3]`` from small roll, pitch, yaw ``[B, 3]`` (Rz Ry Rx)."""
    cx, cy, cz = np.cos(angles).T
    sx, sy, sz = np.sin(angles).T
    return np.stack(
        [
            np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
            np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
            np.stack([-sy, cy * sx, cy * cx], -1),
        ],
        axis=-2,
    )


def _to_sensor(rot: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """rot^T @ vec per route for ``vec [B, T, 3]``, summed in a fixed order (no BLAS)."""
    r = rot[:, None]
    return np.stack(
        [
            r[..., 0, i] * vec[..., 0] + r[..., 1, i] * vec[..., 1] + r[..., 2, i] * vec[..., 2]
            for i in range(3)
        ],
        axis=-1,
    )


def imu(
    traj: Trajectory,
    rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
    rate_hz: float,
    car: Car | None = None,
) -> np.ndarray:
    """IMU samples ``[B, T, 6]`` (ax, ay, az m/s^2, gx, gy, gz rad/s) as the sensor reads them.

    Args:
      traj: true motion.
      rngs: one generator per route for the IMU.
      cfg: ``config.imu``.
      rate_hz: nominal sample rate (sets the white-noise std from the noise density).
      car: per-route cars: mounting tilt, bias and scale-factor multipliers (default none).
    """
    b, t = traj.v.shape
    angles = cfg.misalignment_rad * processes.normal(rngs, (3,))
    bias_mult = scale_mult = np.ones((b, 1))
    if car is not None:
        tilt = [car.mount_roll_rad, car.mount_pitch_rad, np.zeros(b)]
        angles = angles + np.stack([np.broadcast_to(a, (b,)) for a in tilt], axis=-1)
        bias_mult = np.broadcast_to(np.asarray(car.imu_bias_mult, np.float64), (b,))[:, None]
        scale_mult = np.broadcast_to(np.asarray(car.imu_scale_mult, np.float64), (b,))[:, None]
    rot = _rotation(angles)
    sf = processes.normal(rngs, (6,))
    sf *= np.array([cfg.accel_scale_factor] * 3 + [cfg.gyro_scale_factor] * 3) * scale_mult
    turn_on = processes.normal(rngs, (6,))
    turn_on *= np.array([cfg.accel_turn_on_bias] * 3 + [cfg.gyro_turn_on_bias] * 3) * bias_mult
    walk = np.cumsum(processes.normal(rngs, (t, 6), np.float32), axis=1)
    rw = np.array([cfg.accel_bias_rw] * 3 + [cfg.gyro_bias_rw] * 3)
    bias = turn_on[:, None] + walk * rw * np.sqrt(traj.dt)[..., None]
    white = processes.normal(rngs, (t, 6), np.float32)
    # Vibration: per-axis level x the route's factor x the speed profile, split into white
    # noise (folded into the white-noise std) and two resonant band-pass components.
    if car is None:
        mult, mount_hz, body_hz = 1.0, cfg.vibration_mount_hz, cfg.vibration_body_hz
    else:
        mult, mount_hz, body_hz = car.vibration_mult, car.vibration_mount_hz, car.vibration_body_hz
    level = vibration_level(traj.v, cfg)[..., None] * (
        _per_route(mult, traj.v)[..., None]
        * np.array([cfg[f"vibration_{k}"] for k in ("ax", "ay", "az", "gx", "gy", "gz")])
    )
    shares = np.array(
        [[cfg[f"vibration_{s}_{c}"]] * 3 for s in ("accel", "gyro") for c in
         ("white", "mount", "body")]
    ).reshape(2, 3, 3).transpose(1, 0, 2).reshape(3, 6)  # [component, channel]
    mount = resonant_noise(rngs, t, mount_hz, cfg.vibration_mount_damping, rate_hz)
    body = resonant_noise(rngs, t, body_hz, cfg.vibration_body_damping, rate_hz)
    level = level * road_roughness(rngs, t, cfg, rate_hz)[..., None]
    vibration = level * (np.sqrt(shares[1]) * mount + np.sqrt(shares[2]) * body)
    noise = np.array(
        [cfg.accel_noise_density * np.sqrt(rate_hz)] * 3
        + [cfg.gyro_noise_density * np.sqrt(rate_hz)] * 3
    )
    std = np.sqrt(noise**2 + shares[0] * level**2)
    true = np.concatenate(
        [_to_sensor(rot, true_specific_force(traj)), _to_sensor(rot, true_angular_rate(traj))],
        axis=-1,
    )
    return (1.0 + sf[:, None]) * true + bias + std * white + vibration


def vibration_level(v: np.ndarray, cfg: ml_collections.ConfigDict) -> np.ndarray:
    """The vibration's speed profile ``[B, T]``: 1 at ``vibration_ref_speed``, the idle
    share at standstill, ~ |v|^exponent in between (``cfg``: ``config.imu``)."""
    ref = max(cfg.vibration_ref_speed, 1e-6)
    road = (np.abs(v) / ref) ** cfg.vibration_speed_exponent
    return cfg.vibration_idle + (1.0 - cfg.vibration_idle) * road


def road_roughness(
    rngs: Sequence[np.random.Generator], t: int, cfg: ml_collections.ConfigDict, rate_hz: float
) -> np.ndarray:
    """Log-normal factor ``[B, T]`` on the vibration level (patches, joints, potholes): exp of
    a stationary Gauss-Markov process of log-std ``vibration_roughness_log_std`` and time
    constant ``vibration_roughness_tau_s``, mean square 1 (so the level stays the rms)."""
    sigma = cfg.vibration_roughness_log_std
    a = np.exp(-1.0 / (max(cfg.vibration_roughness_tau_s, 1e-6) * rate_hz))
    drive = processes.normal(rngs, (t,), np.float32) * np.sqrt(1.0 - a * a)
    drive[:, 0] /= np.sqrt(1.0 - a * a) if a < 1.0 else 1.0
    x = processes.linear_recursion(drive, np.full(t, a))
    return np.exp(sigma * x - sigma**2)


def resonant_noise(
    rngs: Sequence[np.random.Generator], t: int, f0, damping: float, rate_hz: float
) -> np.ndarray:
    """Unit-variance noise ``[B, T, 6]`` float32 band-passed around ``f0`` Hz (per route
    ``[B]`` or scalar) by a second-order resonator of damping ratio ``damping`` (unit gain
    at f0), shaped in the frequency domain: one normal draw per sample and channel."""
    drive = processes.normal(rngs, (t, 6), np.float32)
    f = np.fft.rfftfreq(t, 1.0 / rate_hz)
    f0 = np.maximum(np.broadcast_to(np.asarray(f0, np.float64), (drive.shape[0],)), 1e-3)
    cross = (2.0 * max(damping, 1e-3) * f * f0[:, None]) ** 2
    gain2 = cross / ((f0[:, None] ** 2 - f**2) ** 2 + cross)  # [B, F]
    weight = np.full(f.shape, 2.0)
    weight[0] = 1.0
    if t % 2 == 0:
        weight[-1] = 1.0
    gain2 /= np.maximum((gain2 * weight).sum(-1, keepdims=True) / t, 1e-30)
    spectrum = np.fft.rfft(drive, axis=1) * np.sqrt(gain2)[..., None]
    return np.fft.irfft(spectrum, n=t, axis=1).astype(np.float32)


def wheel_ground_speeds(
    traj: Trajectory, vehicle: ml_collections.ConfigDict, wheelbase=None
) -> np.ndarray:
    """Signed ground speed of each wheel centre ``[B, T, 4]`` (fl, fr, rl, rr), m/s.

    Rear wheels move at v -+ r w/2; a front wheel at lateral offset y moves with velocity
    (v - r y, r L), signed like v. ``wheelbase``: per-route ``[B]`` (default the config's).
    """
    half = 0.5 * vehicle.track_width_m
    r, v = traj.yaw_rate, traj.v
    length = vehicle.wheelbase_m if wheelbase is None else _per_route(wheelbase, v)
    lateral = (r * length) ** 2
    sign = np.where(v < 0, -1.0, 1.0)
    return np.stack(
        [
            sign * np.sqrt((v - r * half) ** 2 + lateral),
            sign * np.sqrt((v + r * half) ** 2 + lateral),
            v - r * half,
            v + r * half,
        ],
        axis=-1,
    )


def _per_route(value, like: np.ndarray) -> np.ndarray:
    """A per-route value ``[B]`` (or scalar) as ``[B, 1]`` against ``like [B, T]``."""
    return np.broadcast_to(np.asarray(value, np.float64), like.shape[:1])[:, None]


def chassis(
    traj: Trajectory,
    rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
    car: Car | None = None,
) -> np.ndarray:
    """Chassis samples ``[B, T, 10]`` in :data:`jaxfuse.schema.CHASSIS_CHANNELS` order.

    Args:
      traj: true motion.
      rngs: one generator per route for the chassis.
      cfg: the data config (``chassis``, ``vehicle``).
      car: per-route cars: wheelbase, steering ratio, CAN speed scale (default the
        config's car). Absent channels are removed by :func:`derive_absent`.
    """
    c = cfg.chassis
    car = nominal_car(cfg) if car is None else car
    t = traj.v.shape[1]
    common = c.tyre_common_scale_std * processes.normal(rngs, (1,))
    scale = 1.0 + common + c.tyre_wheel_scale_std * processes.normal(rngs, (4,))
    # Slip ratio: driven (front) wheels spin up under traction, all wheels lock up a little
    # under braking; "speeding up" is acceleration along the direction of travel.
    speeding_up = traj.accel * np.where(traj.v < 0, -1.0, 1.0) / schema.GRAVITY
    traction = c.slip_per_g * np.maximum(speeding_up, 0.0)
    braking = c.slip_per_g * np.minimum(speeding_up, 0.0)
    slip = np.stack([traction + braking] * 2 + [braking] * 2, axis=-1)
    ground = wheel_ground_speeds(traj, cfg.vehicle, car.wheelbase_m)
    wheels = np.abs(ground) * scale[:, None] * (1.0 + slip)
    wheels = np.where(wheels < c.wheel_speed_min, 0.0, wheels)
    wheels = processes.quantise(wheels, c.wheel_speed_quantum)
    gear = np.where(traj.v < 0, -1.0, 1.0)
    speed_scale = 1.0 + _per_route(car.speed_scale, traj.v)
    speed = processes.quantise(gear * wheels.mean(axis=-1) * speed_scale, c.wheel_speed_quantum)
    offset = c.steering_offset_std * processes.normal(rngs, ())
    steering = processes.quantise(
        traj.steer * _per_route(car.steering_ratio, traj.v) + offset[:, None],
        c.steering_quantum,
    )
    stationary = (np.abs(traj.v) < c.stationary_speed).astype(np.float64)
    esc_bias = processes.normal(rngs, (3,)) * np.array(
        [c.esc_accel_bias, c.esc_accel_bias, c.esc_yaw_bias]
    )
    esc_noise = processes.normal(rngs, (t, 3), np.float32) * np.array(
        [c.esc_accel_noise, c.esc_accel_noise, c.esc_yaw_noise]
    )
    esc_true = np.concatenate(
        [true_specific_force(traj)[..., :2], true_angular_rate(traj)[..., 2:]], axis=-1
    )
    esc = esc_true + esc_bias[:, None] + esc_noise
    esc = np.stack(
        [
            processes.quantise(esc[..., 0], c.esc_accel_quantum),
            processes.quantise(esc[..., 1], c.esc_accel_quantum),
            processes.quantise(esc[..., 2], c.esc_yaw_quantum),
        ],
        axis=-1,
    )
    out = np.concatenate(
        [speed[..., None], wheels, steering[..., None], stationary[..., None], esc], axis=-1
    )
    assert out.shape[-1] == schema.CHASSIS_DIM
    return processes.delay(out, c.delay_steps)


def absent_channels(car: Car, batch: int) -> np.ndarray:
    """``[B, 10]`` bool: the chassis channels each route's car does not report."""
    absent = np.zeros((batch, schema.CHASSIS_DIM), bool)
    groups = (
        (car.has_wheels, list(range(schema.CHASSIS_WHEELS.start, schema.CHASSIS_WHEELS.stop))),
        (car.has_steering, [schema.CHASSIS_STEERING]),
        (car.has_esc, [schema.CHASSIS_ACCEL_FORWARD, schema.CHASSIS_ACCEL_LATERAL,
                       schema.CHASSIS_YAW_RATE]),
        (car.has_stationary, [schema.CHASSIS_STATIONARY]),
    )
    for present, channels in groups:
        absent[:, channels] = ~np.broadcast_to(np.asarray(present, bool), (batch,))[:, None]
    return absent


def derive_absent(imu: np.ndarray, chassis: np.ndarray, car: Car) -> np.ndarray:
    """Replace the channels each car lacks by what a reader derives for them.

    Each route with an absent channel gets NaN columns there and goes through
    :func:`jaxfuse.io.logformat.derive_missing_chassis` (its warning suppressed), on
    float32-rounded inputs so that a float32 segment cut from it derives identically.

    Args:
      imu: ``[B, T, 6]``.
      chassis: ``[B, T, 10]``.
      car: the routes' cars.

    Returns:
      ``[B, T, 10]`` float64.
    """
    absent = absent_channels(car, chassis.shape[0])
    if not absent.any():
        return chassis
    out = np.array(chassis, np.float64)
    for b in np.flatnonzero(absent.any(axis=-1)):
        lacking = chassis[b].astype(np.float32)
        lacking[:, absent[b]] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", schema.InputWarning)
            out[b] = derive_missing_chassis(imu[b].astype(np.float32), lacking, "simulated car")
    return out
