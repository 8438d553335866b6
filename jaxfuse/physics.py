"""The paper's model equations as pure functions (Section III).

Every function broadcasts over leading batch dimensions and is safe under ``jit``,
``vmap`` and ``grad``. States are ``[..., 4]`` = [x, y, v, psi] (m, m, m/s, rad, see
:mod:`jaxfuse.schema`); controls are ``[..., 3]`` = [v, a, omega] (m/s, m/s^2, rad/s).

Equation labels refer to ``paper.tex``:

* ``eq:pred_ctra`` -> :func:`motion_step`, and :func:`rollout` for a window of steps;
* ``eq:loss_rel``'s pi(.,.) -> :func:`state_difference`;
* ``eq:inno`` -> :func:`innovation` and :func:`normalize_innovation`; beside it
  :func:`innovation_size`, the unsaturated view FusionNet also reads (not in the paper);
* ``eq:fuse`` -> :func:`gated_update`.

Not in the paper: the tuned EKF's covariance recursion, :func:`propagate_covariance`
over :func:`motion_jacobian`.

Not in the paper: :func:`yaw_rate_bias_update`, the gyro bias estimate both the learned
filter and the tuned EKF subtract from the control's yaw rate, and
:func:`speed_scale_update`, the wheel-speed scale estimate both multiply into the control's
speed (:func:`with_speed_scale`); for the learned filter,
:func:`speed_near_chassis`, the band around the chassis' speed it keeps its speed in, and
:func:`heading_of_course`, a course fix while reversing read as a heading.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxfuse import schema

_HEADING = 3


def wrap_angle(angle: chex.Array) -> chex.Array:
    """Wrap angles (rad) to [-pi, pi); any shape."""
    return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def wrap_heading(state_like: chex.Array) -> chex.Array:
    """A state (or state difference) ``[..., 4]`` with its heading wrapped to [-pi, pi)."""
    state_like = jnp.asarray(state_like)
    return jnp.concatenate([state_like[..., :_HEADING], wrap_angle(state_like[..., _HEADING:])], -1)


def motion_step(state: chex.Array, u: chex.Array, dt: chex.Array) -> chex.Array:
    """One prediction step, ``eq:pred_ctra``: X_k = X_{k-1} + A(psi_{k-1}) u dt.

    A = [[cos psi, 0, 0], [sin psi, 0, 0], [0, 1, 0], [0, 0, 1]]: position moves with the
    control speed u_v, the state speed integrates u_a and heading integrates u_omega.

    Args:
      state: ``[..., 4]`` X_{k-1}.
      u: ``[..., 3]`` control [v, a, omega] of step k.
      dt: ``[...]`` seconds (a Python float works too).

    Returns:
      ``[..., 4]`` X_k, heading wrapped to [-pi, pi).
    """
    dt = jnp.asarray(dt)
    psi = state[..., _HEADING]
    increment = jnp.stack(
        [jnp.cos(psi) * u[..., 0], jnp.sin(psi) * u[..., 0], u[..., 1], u[..., 2]], axis=-1
    )
    return wrap_heading(state + increment * dt[..., None])


def rollout(state: chex.Array, u: chex.Array, dt: chex.Array) -> chex.Array:
    """Chain :func:`motion_step` over a window of R steps, in closed form.

    Heading and speed do not depend on position, so psi_k and v_k are cumulative sums of
    omega dt and a dt, and position is then a cumulative sum of A(psi_{k-1}) u_v dt. This
    equals R sequential motion steps (tested) but has no sequential dependency, which
    matters at batch 1 where each step of a scan is a separate loop iteration.

    Args:
      state: ``[..., 4]`` state before the window.
      u: ``[..., R, 3]`` controls.
      dt: ``[..., R]`` seconds, or one scalar step length for every step.

    Returns:
      ``[..., R, 4]`` the state after each step, heading wrapped.
    """
    dt = jnp.broadcast_to(jnp.asarray(dt), u.shape[:-1])
    speed = state[..., None, 2] + jnp.cumsum(u[..., 1] * dt, axis=-1)
    heading = state[..., None, _HEADING] + jnp.cumsum(u[..., 2] * dt, axis=-1)
    heading_before = jnp.concatenate(
        [state[..., None, _HEADING], heading[..., :-1]], axis=-1
    )
    travel = u[..., 0] * dt
    x = state[..., None, 0] + jnp.cumsum(jnp.cos(heading_before) * travel, axis=-1)
    y = state[..., None, 1] + jnp.cumsum(jnp.sin(heading_before) * travel, axis=-1)
    return jnp.stack([x, y, speed, wrap_angle(heading)], axis=-1)


def motion_jacobian(state: chex.Array, u: chex.Array, dt: chex.Array) -> chex.Array:
    """d motion_step / d state, ``[..., 4, 4]`` (for the EKF baselines); dt as in
    :func:`motion_step`."""
    dt = jnp.asarray(dt)
    psi = state[..., _HEADING]
    travel = u[..., 0] * dt
    eye = jnp.broadcast_to(jnp.eye(4, dtype=state.dtype), (*psi.shape, 4, 4))
    return eye.at[..., 0, 3].set(-jnp.sin(psi) * travel).at[..., 1, 3].set(jnp.cos(psi) * travel)


def state_difference(a: chex.Array, b: chex.Array) -> chex.Array:
    """pi(X_a, X_b) of ``eq:loss_rel``: [x_a - x_b, y_a - y_b, v_a - v_b, phi(psi_a, psi_b)].

    The paper defines phi in [0, 2 pi); we wrap to [-pi, pi) instead, because with
    [0, 2 pi) a small negative heading error would cost about 2 pi, which no loss wants.

    Args:
      a, b: ``[..., 4]`` states.

    Returns:
      ``[..., 4]``.
    """
    return wrap_heading(a - b)


def innovation(z: chex.Array, x_pred: chex.Array) -> chex.Array:
    """r = z - H x_pred with H = I, heading part wrapped (``eq:inno``), ``[..., 4]``."""
    return state_difference(z, x_pred)


def normalize_innovation(r: chex.Array, c: chex.Array) -> chex.Array:
    """tilde r = tanh(r / c), ``eq:inno``; c is ``[4]`` (or broadcastable) and > 0."""
    return jnp.tanh(r / c)


def innovation_size(r: chex.Array, c: chex.Array) -> chex.Array:
    """log(1 + |r| / c), ``[..., 4]``: the size of the innovation on a log scale.

    tanh(r / c) saturates: at c = 5 m a 20 m innovation and a 2 km one both read 1.0, so a
    network reading only tilde r cannot tell a fix 20 m off from one 2 km off, while the
    update applies the raw r. This grows without bound but slowly (2 km at c = 5 m reads
    6.0, 20 m reads 1.6), so FusionNet can learn to refuse a wild fix whatever its flags.
    """
    return jnp.log1p(jnp.abs(r) / c)


def gated_update(x_pred: chex.Array, o: chex.Array, r: chex.Array) -> chex.Array:
    """X_upd = X_pred + sigmoid(o) * r with heading wrapped, ``eq:fuse``; all ``[..., 4]``."""
    return wrap_heading(x_pred + jax.nn.sigmoid(o) * r)


def propagate_covariance(cov: chex.Array, start: chex.Array, predicted: chex.Array,
                         u: chex.Array, dt: chex.Array, process_std: chex.Array,
                         hold_at_standstill: chex.Array | bool = True) -> chex.Array:
    """The state covariance through one cycle's R motion steps (not in the paper).

    P_k = F_k P_{k-1} F_k^T + diag(q^2 dt_k) per step, F_k = :func:`motion_jacobian` at
    the state before the step, with continuous-time process noise (q in state units per
    sqrt(s), so it means the same at any rate); with ``hold_at_standstill`` the
    position's noise accrues only while the chassis says the car moves (:func:`moving_dt`).

    In closed form, not as R sequential matrix products: every F_k is I + a_k E_x + b_k E_y
    (the heading's column moves x and y; E_x = e_x e_psi^T, E_y = e_y e_psi^T), and
    E_x, E_y square to zero and multiply to zero, so the product of the steps after k is
    I + A_k E_x + B_k E_y with A_k, B_k the sums of their a and b. Each step's noise
    Q_k then reaches the end as Q_k + q_psi,k (c_k e_psi^T + e_psi c_k^T + c_k c_k^T),
    c_k = (A_k, B_k, 0, 0): a few sums over the steps.

    Args:
      cov: ``[4, 4]`` the covariance at ``start``.
      start: ``[4]`` the state before the first step.
      predicted: ``[R, 4]`` the state after each step (:func:`rollout`).
      u: ``[R, 3]`` the controls of the steps; dt: ``[R]`` their seconds.
      process_std: ``[4]`` q.

    Returns:
      ``[4, 4]``, symmetric up to float rounding (the EKF symmetrises it).
    """
    before = jnp.concatenate([start[None], predicted[:-1]], axis=0)
    jacobians = motion_jacobian(before, u, dt)
    heading_to_position = jacobians[:, :2, _HEADING]  # [R, 2]: (a_k, b_k)
    position_dt = jnp.where(hold_at_standstill, moving_dt(dt, u[:, 0]), dt)
    step_dt = jnp.stack([position_dt, position_dt, dt, dt], axis=-1)
    process = jnp.square(process_std)[None, :] * step_dt  # [R, 4]
    # The whole cycle's transition, and each step's to the end (the steps after it).
    total = jnp.sum(heading_to_position, axis=0)
    after = total[None, :] - jnp.cumsum(heading_to_position, axis=0)  # [R, 2]
    coupling = jnp.eye(4, dtype=cov.dtype).at[:2, _HEADING].set(total)
    heading_noise = process[:, _HEADING]
    cross = jnp.sum(heading_noise[:, None] * after, axis=0)  # [2]
    spread = jnp.einsum("k,ki,kj->ij", heading_noise, after, after)  # [2, 2]
    noise = jnp.diag(jnp.sum(process, axis=0))
    noise = noise.at[:2, _HEADING].add(cross).at[_HEADING, :2].add(cross)
    noise = noise.at[:2, :2].add(spread)
    return coupling @ cov @ coupling.T + noise


# The gyro's turn-on bias (0.1-0.5 deg/s on automotive and consumer MEMS) is constant over
# a drive and unobservable to a per-frame correction: MotionNet sees one frame, so it
# cannot tell a bias from the car turning. Dead-reckoned through a 3 min tunnel, 0.2 deg/s
# is 0.6 rad of heading and ~100 m of position. Both filters estimate it from what they
# already do: a steady heading correction of the same sign is the bias accumulating
# between fixes (integral action of a complementary filter), and at a standstill the
# gyro reads the bias alone (a zero-angular-rate update).
YAW_BIAS_TAU_S = 60.0  # s: averages heading noise and NLOS courses over a minute
YAW_BIAS_STANDSTILL_TAU_S = 10.0  # s: a stopped car's gyro reads the bias plus vibration
YAW_BIAS_LIMIT = 0.035  # rad/s (2 deg/s): above any MEMS turn-on bias in the notes
STANDSTILL_SPEED = 0.01  # m/s: wheel speed sensors read exactly 0 when stopped


def at_standstill(speed: chex.Array) -> chex.Array:
    """``[...]`` whether every chassis speed of a cycle ``[..., R]`` (m/s) says stopped."""
    return jnp.all(jnp.abs(speed) < STANDSTILL_SPEED, axis=-1)


def moving_dt(dt: chex.Array, speed: chex.Array) -> chex.Array:
    """``[..., R]`` each frame's seconds ``dt`` where its chassis speed ``[..., R]`` (m/s)
    says the car moves, 0 where it stands: a stopped car's position does not drift, so
    neither filter's position uncertainty (the learned filter's unaided clock, the EKF's
    process noise) may grow then."""
    return jnp.where(jnp.abs(speed) < STANDSTILL_SPEED, 0.0, dt)


def yaw_rate_bias_update(bias: chex.Array, heading_correction: chex.Array,
                         yaw_rate: chex.Array, speed: chex.Array,
                         dt: chex.Array) -> chex.Array:
    """The gyro yaw-rate bias estimate after one cycle (rad/s), ``[...]``.

    Integral action on the heading correction the update applied: with the bias b
    subtracted from the control, the heading drifts by (bias - b) dt_cycle between fixes
    and the update corrects it by -(bias - b) dt_cycle, so b <- b - correction / tau
    converges to the bias in about tau. The correction is clipped to the drift the
    largest plausible bias makes in one cycle, so a wild heading fix the gain took, a
    recovery reset or the first fix after a tunnel moves b by little. In a cycle with the
    car stopped (every chassis speed below :data:`STANDSTILL_SPEED`) the mean gyro yaw
    rate is the bias, and b moves towards it with :data:`YAW_BIAS_STANDSTILL_TAU_S`,
    unless it reads more than the limit from b (the car is turning, e.g. creeping below
    the wheel sensors' cut-off).

    Args:
      bias: ``[...]`` the estimate before the cycle.
      heading_correction: ``[...]`` rad the update added to the heading (0: none).
      yaw_rate: ``[..., R]`` the gyro's yaw rate over the cycle, uncorrected (rad/s).
      speed: ``[..., R]`` the chassis' speed over the cycle (m/s).
      dt: ``[..., R]`` step lengths (s).

    Returns:
      ``[...]`` the new estimate, within +-:data:`YAW_BIAS_LIMIT`.
    """
    cycle_s = jnp.sum(dt, axis=-1)
    most = YAW_BIAS_LIMIT * cycle_s
    bias = bias - jnp.clip(heading_correction, -most, most) / YAW_BIAS_TAU_S
    still_rate = jnp.sum(yaw_rate * dt, axis=-1) / jnp.maximum(cycle_s, 1e-6)
    stopped = at_standstill(speed) & (jnp.abs(still_rate - bias) < YAW_BIAS_LIMIT)
    blend = jnp.minimum(cycle_s / YAW_BIAS_STANDSTILL_TAU_S, 1.0)
    bias = jnp.where(stopped, bias + blend * (still_rate - bias), bias)
    return jnp.clip(bias, -YAW_BIAS_LIMIT, YAW_BIAS_LIMIT)


# The state's speed integrates the forward acceleration (eq:pred_ctra), which a road's
# grade or the IMU's mounting tilt offsets by up to ~1 m/s^2 (4 deg of pitch: 0.7 m/s^2).
# While the gain refuses the GNSS speed (as it must for a single antenna's unsigned speed
# when reversing), the speed drifts by that much every second, until every GNSS speed looks
# wild and is refused for good: on held-out drives the learned filter ended 14 m/s off a
# car creeping at 1 m/s. The chassis measures the speed itself, to a few percent.
SPEED_BAND = (1.0, 0.1)  # m/s, and share of the chassis' |speed|


def speed_near_chassis(speed: chex.Array, chassis_speed: chex.Array) -> chex.Array:
    """``speed`` ``[...]`` clipped to within ``SPEED_BAND`` of ``chassis_speed`` ``[...]``
    (m/s): the state's speed can follow the GNSS speed and the acceleration inside the
    band, but not drift out of it."""
    band = SPEED_BAND[0] + SPEED_BAND[1] * jnp.abs(chassis_speed)
    return jnp.clip(speed, chassis_speed - band, chassis_speed + band)


REVERSING_SPEED = 0.5  # m/s of the chassis' signed speed below zero: reversing


def heading_of_course(heading_fix: chex.Array, heading: chex.Array,
                      chassis_speed: chex.Array) -> chex.Array:
    """A heading fix ``[...]`` (rad) as a heading: a single antenna's course over ground
    points backwards while the car reverses, so there a fix more than pi/2 from
    ``heading`` ``[...]`` is turned by pi; a dual antenna's heading, near the car's own,
    is left as it is, and so is every fix while ``chassis_speed`` ``[...]`` (m/s, signed)
    says the car is not reversing."""
    backwards = (chassis_speed < -REVERSING_SPEED) & (
        jnp.abs(wrap_angle(heading_fix - heading)) > jnp.pi / 2)
    return jnp.where(backwards, wrap_angle(heading_fix + jnp.pi), heading_fix)


# Wheel-speed scale. Position moves with the chassis speed (eq:pred_ctra), whose scale is
# off by the tyres' loaded radius and wear and the speedometer's calibration, 1-3 % (notes):
# on a 20 s window at 10 m/s, 2 to 6 m along the track, the largest dead-reckoning error
# on the simulator's cars. MotionNet sees 0.2 s windows and cannot learn a car's scale;
# the GNSS speed (Doppler: a few cm/s in open sky) measures it. Both filters estimate it
# the way the gyro bias is estimated: an average of the ratio of the GNSS speed the update
# took to the chassis speed, over cycles at speed and with little acceleration (the fix
# is up to 0.2 s older than the chassis speed it is compared with).
SPEED_SCALE_TAU_S = 60.0  # s: past a minute of evidence the mean forgets (load, heating)
SPEED_SCALE_LIMIT = 0.1  # +-10 %: beyond any tyre and speedometer error in the notes
SPEED_SCALE_PRIOR_S = 0.5  # s of evidence that the scale is 1, so one fix does not set it
SPEED_SCALE_MIN_SPEED = 3.0  # m/s: below it the quantisation and slip dominate the ratio
SPEED_SCALE_MAX_CHANGE = 0.2  # m/s over a cycle (1 m/s^2 at 5 Hz): the fix's time is
# matched to the chassis' within a frame, but the chassis' own CAN delay is not known


def speed_scale_update(scale: chex.Array, evidence_s: chex.Array, speed_fix: chex.Array,
                       weight: chex.Array, speed: chex.Array, dt: chex.Array,
                       latency: chex.Array) -> tuple[chex.Array, chex.Array]:
    """The chassis speed's scale estimate and its evidence (s) after one cycle, ``[...]``.

    A weighted running mean of the ratio |speed_fix| / |chassis speed| over the cycles
    where the chassis speed ``speed`` ``[..., R]`` (m/s) stays above
    :data:`SPEED_SCALE_MIN_SPEED` and changes by at most :data:`SPEED_SCALE_MAX_CHANGE`
    and ``speed_fix`` ``[...]`` (m/s, the GNSS speed; NaN: none) is finite. Each such
    cycle counts ``weight`` ``[...]`` (in [0, 1]: how much of the fix the update took) x
    its seconds; once ``evidence_s`` reaches :data:`SPEED_SCALE_TAU_S` the mean forgets
    with that time constant. So a new drive learns its scale from its first fixes and a
    long one follows it. The ratio is clipped to 1 +- :data:`SPEED_SCALE_LIMIT`, so one
    wild speed moves the estimate by little."""
    cycle_s = jnp.sum(dt, axis=-1)
    wheels = jnp.abs(speed)
    steady = (jnp.min(wheels, axis=-1) > SPEED_SCALE_MIN_SPEED) & (
        jnp.max(wheels, axis=-1) - jnp.min(wheels, axis=-1) <= SPEED_SCALE_MAX_CHANGE)
    usable = steady & jnp.isfinite(speed_fix)
    # The chassis speed when the fix was measured: the frame whose age at the epoch is
    # nearest the fix's latency (frame k is read at the state after step k).
    age = schema.state_ages(dt)[..., 1:]
    wanted = jnp.nan_to_num(jnp.asarray(latency), nan=0.0)[..., None]
    at_fix = jnp.argmin(jnp.abs(age - wanted), axis=-1)
    wheels_at_fix = jnp.take_along_axis(wheels, at_fix[..., None], axis=-1)[..., 0]
    ratio = jnp.abs(jnp.nan_to_num(speed_fix)) / jnp.maximum(wheels_at_fix, SPEED_SCALE_MIN_SPEED)
    ratio = jnp.clip(ratio, 1.0 - SPEED_SCALE_LIMIT, 1.0 + SPEED_SCALE_LIMIT)
    counted = jnp.where(usable, jnp.clip(weight, 0.0, 1.0) * cycle_s, 0.0)
    blend = counted / (jnp.minimum(evidence_s, SPEED_SCALE_TAU_S) + SPEED_SCALE_PRIOR_S + counted)
    return scale + blend * (ratio - scale), evidence_s + counted


def with_speed_scale(u: chex.Array, scale: chex.Array) -> chex.Array:
    """Controls ``[..., R, 3]`` with the chassis speed multiplied by ``scale`` ``[...]``."""
    return u.at[..., 0].multiply(jnp.asarray(scale)[..., None])


def without_yaw_rate_bias(u: chex.Array, bias: chex.Array) -> chex.Array:
    """Controls ``[..., R, 3]`` with the bias estimate ``[...]`` taken off omega."""
    return u.at[..., 2].add(-jnp.asarray(bias)[..., None])
