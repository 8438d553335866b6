"""IMU and chassis sensor models on the 100 Hz grid.

Specific force in the vehicle frame on a road of grade gamma (nose up) and bank phi (left
up), with in-plane kinematic accelerations a_x = dv/dt and a_y = v * yaw_rate:
f = [a_x + g sin(gamma), a_y + g cos(gamma) sin(phi), g cos(gamma) cos(phi)].
Angular rate: the yaw rate about the vertical projected on the tilted axes plus the roll
and pitch rates of the road, w = [phi' + r sin(gamma), -gamma' + r cos(gamma) sin(phi),
r cos(gamma) cos(phi)]. Sensor errors are applied in this order: mounting misalignment,
scale factor, turn-on bias, bias random walk, white noise (plus road vibration).
"""

from __future__ import annotations

from collections.abc import Sequence

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.sim import processes
from jaxfuse.sim.vehicle import Trajectory

GRAVITY = 9.81  # m/s^2


def true_specific_force(traj: Trajectory) -> np.ndarray:
    """Specific force in the vehicle frame, ``[B, T, 3]`` m/s^2 (gravity included)."""
    cg, sg = np.cos(traj.grade), np.sin(traj.grade)
    return np.stack(
        [
            traj.accel + GRAVITY * sg,
            traj.v * traj.yaw_rate + GRAVITY * cg * np.sin(traj.bank),
            GRAVITY * cg * np.cos(traj.bank),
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
) -> np.ndarray:
    """IMU samples ``[B, T, 6]`` (ax, ay, az m/s^2, gx, gy, gz rad/s) as the sensor reads them.

    Args:
      traj: true motion.
      rngs: one generator per route for the IMU.
      cfg: ``config.imu``.
      rate_hz: nominal sample rate (sets the white-noise std from the noise density).
    """
    t = traj.v.shape[1]
    rot = _rotation(cfg.misalignment_rad * processes.normal(rngs, (3,)))
    sf = processes.normal(rngs, (6,))
    sf *= np.array([cfg.accel_scale_factor] * 3 + [cfg.gyro_scale_factor] * 3)
    turn_on = processes.normal(rngs, (6,))
    turn_on *= np.array([cfg.accel_turn_on_bias] * 3 + [cfg.gyro_turn_on_bias] * 3)
    walk = np.cumsum(processes.normal(rngs, (t, 6), np.float32), axis=1)
    rw = np.array([cfg.accel_bias_rw] * 3 + [cfg.gyro_bias_rw] * 3)
    bias = turn_on[:, None] + walk * rw * np.sqrt(traj.dt)[..., None]
    white = processes.normal(rngs, (t, 6), np.float32)
    accel_std = np.sqrt(
        cfg.accel_noise_density**2 * rate_hz + (cfg.accel_vibration_per_speed * traj.v) ** 2
    )
    gyro_std = np.full_like(accel_std, cfg.gyro_noise_density * np.sqrt(rate_hz))
    std = np.stack([accel_std] * 3 + [gyro_std] * 3, axis=-1)
    true = np.concatenate(
        [_to_sensor(rot, true_specific_force(traj)), _to_sensor(rot, true_angular_rate(traj))],
        axis=-1,
    )
    return (1.0 + sf[:, None]) * true + bias + std * white


def wheel_ground_speeds(traj: Trajectory, vehicle: ml_collections.ConfigDict) -> np.ndarray:
    """Signed ground speed of each wheel centre ``[B, T, 4]`` (fl, fr, rl, rr), m/s.

    Rear wheels move at v -+ r w/2; a front wheel at lateral offset y moves with velocity
    (v - r y, r L), signed like v.
    """
    half = 0.5 * vehicle.track_width_m
    r, v = traj.yaw_rate, traj.v
    lateral = (r * vehicle.wheelbase_m) ** 2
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


def chassis(
    traj: Trajectory, rngs: Sequence[np.random.Generator], cfg: ml_collections.ConfigDict
) -> np.ndarray:
    """Chassis samples ``[B, T, 10]`` in :data:`jaxfuse.schema.CHASSIS_CHANNELS` order.

    Args:
      traj: true motion.
      rngs: one generator per route for the chassis.
      cfg: the data config (``chassis``, ``vehicle``).
    """
    c = cfg.chassis
    t = traj.v.shape[1]
    common = c.tyre_common_scale_std * processes.normal(rngs, (1,))
    scale = 1.0 + common + c.tyre_wheel_scale_std * processes.normal(rngs, (4,))
    # Slip ratio: driven (front) wheels spin up under traction, all wheels lock up a little
    # under braking; "speeding up" is acceleration along the direction of travel.
    speeding_up = traj.accel * np.where(traj.v < 0, -1.0, 1.0) / GRAVITY
    traction = c.slip_per_g * np.maximum(speeding_up, 0.0)
    braking = c.slip_per_g * np.minimum(speeding_up, 0.0)
    slip = np.stack([traction + braking] * 2 + [braking] * 2, axis=-1)
    wheels = np.abs(wheel_ground_speeds(traj, cfg.vehicle)) * scale[:, None] * (1.0 + slip)
    wheels = np.where(wheels < c.wheel_speed_min, 0.0, wheels)
    wheels = processes.quantise(wheels, c.wheel_speed_quantum)
    gear = np.where(traj.v < 0, -1.0, 1.0)
    speed = processes.quantise(gear * wheels.mean(axis=-1), c.wheel_speed_quantum)
    offset = c.steering_offset_std * processes.normal(rngs, ())
    steering = processes.quantise(
        traj.steer * cfg.vehicle.steering_ratio + offset[:, None], c.steering_quantum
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
