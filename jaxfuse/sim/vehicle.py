"""Kinematic bicycle model, jerk-limited speed profiles, and road grade and bank.

Speed: a block's speed change from v0 to v1 is the cycloidal S-curve
v(tau) = v0 + dv (u - sin(2 pi u) / (2 pi)), u = tau / T, whose acceleration
dv/T (1 - cos 2 pi u) peaks at 2 dv / T and whose jerk peaks at 2 pi dv / T^2; T is the
shortest duration meeting both limits. Closed form, so a whole batch of routes is evaluated
at once with no loop over samples.

Heading: in a block's hold phase the path curvature (rad per metre driven) follows the
block's shape; the road-wheel angle is delta = atan(L kappa sign(v)) clipped at the lock,
and the yaw rate is the bicycle's v tan(delta) / L. Heading and position are trapezoidal
integrals of yaw rate and velocity at the sample times, so any dt grid (jittered or not)
is exact to second order.

Road: grade and bank are smooth functions of distance (sum of sinusoids plus a crown
offset for bank); the 2D state ignores them, the accelerometers and gyros do not.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import ml_collections
import numpy as np

from jaxfuse.sim import processes
from jaxfuse.sim.scenarios import TURN_RAMP, Blocks, Shape

_NUM_WAVES = 3  # sinusoids per road profile


class Trajectory(NamedTuple):
    """True motion of a batch of routes, every field ``[B, T]`` float64.

    Attributes:
      t: sample times, s (t_k = t_{k-1} + dt_k).
      dt: sample spacing, s.
      x, y: rear-axle position in the route's ENU frame, m.
      v: signed speed, m/s.
      psi: heading, rad, unwrapped (continuous).
      accel: dv/dt, m/s^2.
      yaw_rate: dpsi/dt, rad/s.
      steer: road-wheel angle, rad, positive left.
      distance: distance driven |v| integrated, m.
      grade: road pitch, rad, nose up positive.
      bank: road roll, rad, left side up positive.
      grade_rate, bank_rate: their time derivatives, rad/s.
    """

    t: np.ndarray
    dt: np.ndarray
    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    steer: np.ndarray
    distance: np.ndarray
    grade: np.ndarray
    bank: np.ndarray
    grade_rate: np.ndarray
    bank_rate: np.ndarray


class Car(NamedTuple):
    """Per-route vehicle and sensor parameters, ``[B]`` each (scalars for one route).

    Attributes:
      wheelbase_m: wheelbase, m.
      steering_ratio: steering wheel angle / road-wheel angle.
      speed_scale: relative scale error of the CAN speed (0: none).
      imu_bias_mult, imu_scale_mult: factors on the IMU turn-on biases and scale factors.
      mount_roll_rad, mount_pitch_rad: IMU mounting tilt on top of the misalignment.
      has_wheels, has_steering, has_esc, has_stationary: bool, the car reports those
        chassis channels (ESC: accelerations and yaw rate); absent ones are derived
        from the others as readers do (:func:`jaxfuse.io.logformat.derive_missing_chassis`).
      vibration_mult: factor on the IMU's road and engine vibration.
      vibration_mount_hz, vibration_body_hz: its mount and body-mode resonances, Hz.
    """

    wheelbase_m: np.ndarray
    steering_ratio: np.ndarray
    speed_scale: np.ndarray
    imu_bias_mult: np.ndarray
    imu_scale_mult: np.ndarray
    mount_roll_rad: np.ndarray
    mount_pitch_rad: np.ndarray
    has_wheels: np.ndarray
    has_steering: np.ndarray
    has_esc: np.ndarray
    has_stationary: np.ndarray
    vibration_mult: np.ndarray
    vibration_mount_hz: np.ndarray
    vibration_body_hz: np.ndarray


def nominal_car(cfg: ml_collections.ConfigDict) -> Car:
    """The config's one car (``cfg.vehicle``): every chassis channel, no extra errors."""
    v = cfg.vehicle
    return Car(v.wheelbase_m, v.steering_ratio, 0.0, 1.0, 1.0, 0.0, 0.0, True, True, True, True,
               1.0, cfg.imu.vibration_mount_hz, cfg.imu.vibration_body_hz)


def sample_car(rng: np.random.Generator, cfg: ml_collections.ConfigDict) -> Car:
    """One route's car drawn from ``cfg.variety`` (a fixed sequence of draws)."""
    var = cfg.variety

    def log_uniform(bounds):
        lo, hi = np.log(bounds)
        return float(np.exp(lo + (hi - lo) * rng.random()))

    wheelbase = float(rng.uniform(*var.wheelbase_m))
    ratio = float(rng.uniform(*var.steering_ratio))
    speed_scale = float(rng.uniform(-var.speed_scale, var.speed_scale))
    bias = log_uniform(var.imu_bias_mult)
    scale = log_uniform(var.imu_scale_mult)
    roll = float(rng.uniform(*var.mount_roll_rad))
    pitch = float(rng.uniform(*var.mount_pitch_rad))
    absent = rng.random(4) < np.array(
        [var.p_no_wheels, var.p_no_steering, var.p_no_esc, var.p_no_stationary]
    )
    # Drawn after the others, so adding them left the other fields' draws unchanged.
    vibration = log_uniform(var.vibration_mult)
    mount_hz = float(rng.uniform(*var.vibration_mount_hz))
    body_hz = float(rng.uniform(*var.vibration_body_hz))
    return Car(wheelbase, ratio, speed_scale, bias, scale, roll, pitch, *(~absent).tolist(),
               vibration, mount_hz, body_hz)


def stack_cars(cars: Sequence[Car]) -> Car:
    """Stack per-route cars to ``[B]`` arrays."""
    return Car(*(np.asarray(f) for f in zip(*cars, strict=True)))


def stack_blocks(blocks: Sequence[Blocks]) -> Blocks:
    """Stack equally long per-route blocks to ``[B, NB]``."""
    return Blocks(*(np.stack(f) for f in zip(*blocks, strict=True)))


def _forward_fill(speed: np.ndarray) -> np.ndarray:
    """Replace NaN targets ("keep the previous speed") by the last defined one."""
    idx = np.where(np.isnan(speed), 0, np.arange(speed.shape[-1]))
    idx = np.maximum.accumulate(idx, axis=-1)
    return np.take_along_axis(speed, idx, axis=-1)


def block_timing(blocks: Blocks, driving: ml_collections.ConfigDict):
    """Per-block start speed, target, speed-change duration and start time, ``[B, NB]``.

    Returns:
      (v_from, v_to, t_change, t_start, t_end).
    """
    v_to = _forward_fill(blocks.speed)
    v_from = np.concatenate([v_to[:, :1], v_to[:, :-1]], axis=-1)
    dv = np.abs(v_to - v_from)
    faster = np.abs(v_to) > np.abs(v_from)
    a_lim = np.where(
        faster,
        np.where(blocks.hard, driving.accel_hard, driving.accel_max),
        np.where(blocks.hard, driving.decel_hard, driving.decel_max),
    )
    j_lim = np.where(blocks.hard, driving.jerk_hard, driving.jerk_max)
    a_lim, j_lim = a_lim * blocks.effort, j_lim * blocks.effort
    t_change = np.maximum(2.0 * dv / a_lim, np.sqrt(2.0 * np.pi * dv / j_lim))
    t_end = np.cumsum(t_change + blocks.hold, axis=-1)
    t_start = t_end - t_change - blocks.hold
    return v_from, v_to, t_change, t_start, t_end


def shape_curvature(shape: np.ndarray, u: np.ndarray) -> np.ndarray:
    """d(heading / amplitude)/du of each shape at hold progress ``u`` in [0, 1].

    TURN integrates to 1 (a Tukey window: curvature ramps over the first and last
    ``TURN_RAMP``); LANE_CHANGE is 2 pi sin(2 pi u) (heading 1 - cos 2 pi u, lateral offset
    amplitude * S); NUDGE is the derivative of 4 pi sin^3(pi u) cos(pi u) (offset
    amplitude * S sin^4(pi u), out and back). All start and end with zero curvature.
    """
    r = TURN_RAMP
    ramp_in = 0.5 * (1.0 - np.cos(np.pi * np.clip(u / r, 0.0, 1.0)))
    ramp_out = 0.5 * (1.0 - np.cos(np.pi * np.clip((1.0 - u) / r, 0.0, 1.0)))
    turn = np.minimum(ramp_in, ramp_out) / (1.0 - r)
    lane = 2.0 * np.pi * np.sin(2.0 * np.pi * u)
    s2, c2 = np.sin(np.pi * u) ** 2, np.cos(np.pi * u) ** 2
    nudge = 4.0 * np.pi**2 * s2 * (3.0 * c2 - s2)
    return np.select(
        [shape == Shape.TURN, shape == Shape.LANE_CHANGE, shape == Shape.NUDGE],
        [turn, lane, nudge],
        0.0,
    )


def _gather(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.take_along_axis(values, index, axis=-1)


def speed_and_curvature(blocks: Blocks, t: np.ndarray, driving: ml_collections.ConfigDict):
    """Speed, acceleration and path curvature at sample times ``t`` ``[B, T]``.

    Returns:
      (v, accel, kappa), each ``[B, T]``; kappa in rad per metre driven.

    Raises:
      ValueError: if the blocks end before the last sample.
    """
    v_from, v_to, t_change, t_start, t_end = block_timing(blocks, driving)
    if np.any(t_end[:, -1] < t[:, -1]):
        raise ValueError("blocks: the manoeuvres end before the route does")
    k = np.stack(
        [np.searchsorted(s, ti, side="right") - 1 for s, ti in zip(t_start, t, strict=True)]
    )
    k = np.clip(k, 0, t_start.shape[-1] - 1)
    tau = t - _gather(t_start, k)
    tc = _gather(t_change, k)
    u = np.clip(tau / np.where(tc > 0, tc, 1.0), 0.0, 1.0)
    u = np.where(tc > 0, u, 1.0)
    dv = _gather(v_to - v_from, k)
    v = _gather(v_from, k) + dv * (u - np.sin(2.0 * np.pi * u) / (2.0 * np.pi))
    accel = np.where(tc > 0, dv / np.where(tc > 0, tc, 1.0), 0.0) * (1.0 - np.cos(2.0 * np.pi * u))
    hold = _gather(blocks.hold, k)
    uh = np.clip((tau - tc) / np.where(hold > 0, hold, 1.0), 0.0, 1.0)
    span = np.abs(_gather(v_to, k)) * hold
    in_hold = (tau >= tc) & (span > 0)
    shape_rate = shape_curvature(_gather(blocks.shape, k), uh)
    kappa = np.where(
        in_hold, _gather(blocks.amplitude, k) * shape_rate / np.where(span > 0, span, 1.0), 0.0
    )
    return v, accel, kappa


def road_profile(
    rngs: Sequence[np.random.Generator], distance: np.ndarray, road: ml_collections.ConfigDict
):
    """Grade and bank ``[B, T]`` along the driven distance, with their d/ds.

    Returns:
      (grade, bank, dgrade_ds, dbank_ds).
    """

    def waves(rng, std):
        lam = rng.uniform(*road.wavelength_m, size=_NUM_WAVES)
        phase = rng.uniform(0.0, 2.0 * np.pi, size=_NUM_WAVES)
        amp = std * np.sqrt(2.0 / _NUM_WAVES) * rng.uniform(0.5, 1.5, size=_NUM_WAVES)
        return np.stack([lam, phase, amp])

    def evaluate(params, offset, limit):
        lam, phase, amp = (params[:, i, :, None] for i in range(3))
        arg = 2.0 * np.pi * distance[:, None, :] / lam + phase
        value = offset[:, None] + np.sum(amp * np.sin(arg), axis=1)
        slope = np.sum(amp * 2.0 * np.pi / lam * np.cos(arg), axis=1)
        inside = np.abs(value) < limit
        return np.clip(value, -limit, limit), np.where(inside, slope, 0.0)

    grade_p = processes.per_route(rngs, lambda r: waves(r, road.grade_std))
    bank_p = processes.per_route(rngs, lambda r: waves(r, road.bank_std))
    crown = processes.per_route(rngs, lambda r: road.crown_std * r.standard_normal())
    grade, dgrade = evaluate(grade_p, np.zeros(len(rngs)), road.grade_max)
    bank, dbank = evaluate(bank_p, crown, road.bank_max)
    return grade, bank, dgrade, dbank


def _column(value, like: np.ndarray) -> np.ndarray:
    """A per-route value ``[B]`` (or scalar) as ``[B, 1]`` against ``like [B, T]``."""
    return np.broadcast_to(np.asarray(value, np.float64), like.shape[:1])[:, None]


def simulate(
    blocks: Blocks,
    dt: np.ndarray,
    psi0: np.ndarray,
    road_rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
    car: Car | None = None,
) -> Trajectory:
    """Drive a batch of routes through their blocks.

    Args:
      blocks: stacked :class:`Blocks` ``[B, NB]``.
      dt: ``[B, T]`` sample spacing, s.
      psi0: ``[B]`` initial heading, rad.
      road_rngs: one generator per route for the road profile.
      cfg: the data config (``vehicle``, ``driving``, ``road``).
      car: per-route cars (:func:`stack_cars`) for their wheelbases; default the config's.

    Returns:
      :class:`Trajectory` starting at the origin.
    """
    t = np.cumsum(dt, axis=-1)
    v, accel, kappa = speed_and_curvature(blocks, t, cfg.driving)
    lock = cfg.vehicle.max_road_wheel_angle_rad
    wheelbase = cfg.vehicle.wheelbase_m if car is None else _column(car.wheelbase_m, v)
    steer = np.clip(np.arctan(wheelbase * kappa * np.sign(v)), -lock, lock)
    yaw_rate = v * np.tan(steer) / wheelbase
    psi = processes.cumtrapz(yaw_rate, dt, psi0)
    x = processes.cumtrapz(v * np.cos(psi), dt)
    y = processes.cumtrapz(v * np.sin(psi), dt)
    distance = processes.cumtrapz(np.abs(v), dt)
    grade, bank, dgrade, dbank = road_profile(road_rngs, distance, cfg.road)
    speed = np.abs(v)
    return Trajectory(
        t=t,
        dt=dt,
        x=x,
        y=y,
        v=v,
        psi=psi,
        accel=accel,
        yaw_rate=yaw_rate,
        steer=steer,
        distance=distance,
        grade=grade,
        bank=bank,
        grade_rate=dgrade * speed,
        bank_rate=dbank * speed,
    )
