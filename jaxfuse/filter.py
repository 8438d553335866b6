"""The learned filter's recurrence: R predictions then one update, scanned over cycles.

One cycle (Fig. 3 of the paper):

1. MotionNet runs on each of the cycle's R frames (``jax.vmap``), giving the control
   corrections delta u and the motion features Q; u_hat = u + delta u (``eq:apply_res``),
   less the carried gyro bias estimate on omega (not in the paper; updated after each
   cycle from the heading correction and at standstill,
   :func:`jaxfuse.physics.yaw_rate_bias_update`), with the chassis speed in u times the
   carried scale estimate (not in the paper; a running mean of the GNSS speeds the update
   took against the wheels, :func:`jaxfuse.physics.speed_scale_update`).
2. The R motion steps (``eq:pred_ctra``) chain from the carried state
   (:func:`jaxfuse.physics.rollout`).
3. MeasurementNet and the classifier read the epoch; FusionNet reads R_n, the last m
   motion features (a window carried across cycles, so any R works, also R < m), the
   normalised innovation (and its size, the prediction's time without a fix and the
   chassis' speed, :func:`jaxfuse.nets.innovation_features`, :func:`unaided_clock`) and
   its hidden state, and the gated update gives X_upd. A fix with latency (data: ``gnss.latency``,
   per epoch) is compared with the prediction at its measurement time
   (:func:`jaxfuse.schema.state_at_fix`) and its innovation corrects X_pred; with no
   latency this is the paper's r = z - H X_pred.

What reads only the inputs (MotionNet, MeasurementNet's dense layers, the window's block
of FusionNet's encoder) depends on no carried state, so :func:`input_features` computes it
for a block of cycles at once, as batched matmuls, before the scan over those cycles;
only the LSTMs, the motion steps and the update are inside the recurrence. MotionNet runs
under ``jax.vmap`` over the prediction windows (:func:`motion_outputs`); training runs
that once over every window of a batch and hands each segment's share to :func:`run`.

The outer recurrence is a ``lax.scan`` over cycles. R is static per compiled function
(from shapes), so a model trained at 5 Hz (R = 20) runs unchanged at 2.5 Hz (R = 40) and
1 Hz (R = 100).

Epochs with no GNSS message, and fixes whose own flags say there is no geometry
(:func:`jaxfuse.schema.has_geometry`: the stale and dead-reckoned fixes receivers emit
in tunnels): the fix is not used and *both* LSTMs hold their state, as if the epoch
never happened; the motion window still advances, since the motion did happen. A
component of z that is NaN is unobserved: its innovation is zero, so its gated correction
is zero. The speed is the exception (not in the paper): where no usable GNSS speed
exists, the chassis measures it (the MotionNet-corrected control speed of the epoch's
frame), so the speed state does not drift with the integrated acceleration through an
outage; FusionNet's gain weighs it like any measurement. Missing values are replaced
before any arithmetic, so no NaN reaches a value or a gradient.

Typical use::

    model = nets.make_model(config.model)
    params = init_params(model, jax.random.key(0))
    carry = init_carry(model, initial_state)
    carry, outputs = jax.jit(run, static_argnums=0)(model, params, carry, cycles)

``run`` is for one vehicle; ``jax.vmap`` it over vehicles (``in_axes=(None, None, 0, 0)``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxfuse import nets, physics, schema
from jaxfuse.nets import FusionModel, LstmCarry


class FilterCarry(NamedTuple):
    """What the filter carries from one cycle to the next (one vehicle).

    Attributes:
      state: ``[4]`` the last updated state [x, y, v, psi].
      motion_window: ``[m, F]`` the last m motion features, oldest first.
      measurement_lstm: MeasurementNet's LSTM (c, h), each ``[Dm]``.
      fusion_lstm: FusionNet's LSTM (c, h), each ``[Df]``.
      lost_s: ``[2]`` seconds for which the fixes have consistently disagreed with the
        position (index 0) and the heading (1) while the gains refused them.
      lost_offset: ``[3]`` the last refused innovation of x, y and psi.
      unaided_s: ``[]`` seconds the position has run on the motion model alone
        (:func:`unaided_clock`).
      yaw_rate_bias: ``[]`` rad/s, the gyro bias estimate taken off the control's yaw
        rate (:func:`jaxfuse.physics.yaw_rate_bias_update`).
      bias_age_s: ``[]`` seconds the bias estimate has learnt (:func:`bias_clock`).
      speed_scale: ``[]`` the chassis speed's scale estimate, multiplied into the control
        speed (:func:`jaxfuse.physics.speed_scale_update`; 1: none).
      scale_evidence_s: ``[]`` the seconds of GNSS speed that estimate rests on.
    """

    state: chex.Array
    motion_window: chex.Array
    measurement_lstm: LstmCarry
    fusion_lstm: LstmCarry
    lost_s: chex.Array
    lost_offset: chex.Array
    unaided_s: chex.Array
    yaw_rate_bias: chex.Array
    bias_age_s: chex.Array
    speed_scale: chex.Array
    scale_evidence_s: chex.Array


class FilterOutputs(NamedTuple):
    """Per-cycle outputs; with a leading ``[N]`` axis from :func:`run`.

    Attributes:
      predicted: ``[R, 4]`` state after each prediction step.
      updated: ``[4]`` state after the update (= predicted[-1] without a message).
      validity_logits: ``[3]`` MeasurementClassifier logits (position, speed, heading).
      gain: ``[4]`` w = sigmoid(o) of each measured component, zero where nothing
        measured it (no message, no geometry by its flags, or a component the receiver
        does not report).
      measurement: ``[4]`` z of the update: the fix's components, the chassis speed where
        no usable GNSS speed exists, NaN where nothing was measured.
    """

    predicted: chex.Array
    updated: chex.Array
    validity_logits: chex.Array
    gain: chex.Array
    measurement: chex.Array


class CycleInputs(NamedTuple):
    """One cycle of :class:`jaxfuse.schema.Cycles`: frames ``[R, ...]``, one epoch."""

    frames: schema.SensorFrames
    gnss: schema.GnssEpochs


def init_params(model: FusionModel, rng: chex.PRNGKey) -> chex.ArrayTree:
    """Initialise the networks' parameters."""
    gnss = schema.GnssEpochs(
        z=jnp.zeros(4),
        std=jnp.ones(4),
        num_satellites=jnp.zeros(()),
        dop=jnp.ones(()),
        solution_type=jnp.zeros((), jnp.int32),
        available=jnp.ones((), bool),
        latency=jnp.zeros(()),
    )
    return model.init(rng, jnp.zeros(schema.IMU_DIM), jnp.zeros(schema.CHASSIS_DIM), gnss)


def init_carry(model: FusionModel, initial_state: chex.Array,
               unaided_s: chex.Array | float = 0.0,
               yaw_rate_bias: chex.Array | float = 0.0,
               bias_age_s: chex.Array | float = 0.0,
               speed_scale: chex.Array | float = 1.0,
               scale_evidence_s: chex.Array | float = 0.0) -> FilterCarry:
    """The carry of a filter starting at ``initial_state`` ``[..., 4]`` (zeros elsewhere).

    ``unaided_s`` ``[...]``: how long that state has been dead-reckoned. 0 says the start
    is known exactly (training starts a quarter of its segments so, at the truth); a start
    from one GNSS fix is metres off and should pass a few seconds (training pairs 7 s with
    a 2 m error); one known to be stale passes its age. ``yaw_rate_bias`` ``[...]``
    (rad/s): the gyro bias estimate to start from, e.g. the last drive's final carry's,
    and ``bias_age_s`` how long it has learnt (its ``bias_age_s``; 0: the bias is unknown).
    ``speed_scale`` ``[...]``: the chassis speed's scale estimate to start from (1: none),
    resting on ``scale_evidence_s`` seconds of GNSS speed (0: unknown)."""
    batch = initial_state.shape[:-1]
    return FilterCarry(
        state=jnp.asarray(initial_state, jnp.float32),
        motion_window=jnp.zeros((*batch, model.motion_window, model.motion_feature_dim)),
        measurement_lstm=model.initial_lstm_carry(model.measurement_lstm, batch),
        fusion_lstm=model.initial_lstm_carry(model.fusion_lstm, batch),
        lost_s=jnp.zeros((*batch, 2)),
        lost_offset=jnp.zeros((*batch, 3)),
        unaided_s=jnp.broadcast_to(jnp.asarray(unaided_s, jnp.float32), batch),
        yaw_rate_bias=jnp.broadcast_to(jnp.asarray(yaw_rate_bias, jnp.float32), batch),
        bias_age_s=jnp.broadcast_to(jnp.asarray(bias_age_s, jnp.float32), batch),
        speed_scale=jnp.broadcast_to(jnp.asarray(speed_scale, jnp.float32), batch),
        scale_evidence_s=jnp.broadcast_to(jnp.asarray(scale_evidence_s, jnp.float32), batch),
    )


def unaided_clock(unaided_s: chex.Array, position_gain: chex.Array) -> chex.Array:
    """Seconds the position has run on the motion model alone, after an update that
    applied ``position_gain`` ``[2]`` of the x and y innovations (0 where nothing was
    measured, 1 for a reset) to a prediction ``unaided_s`` ``[]`` old.

    A proxy for what an EKF's covariance carries (not in the paper): an accepted fix
    (gain 1) resets it, a refused or missing one lets it grow with the cycles' seconds
    of driving (:func:`jaxfuse.physics.moving_dt`: not while the car stands), and a
    steady gain w holds it near cycle_s (1 - w) / w. The gain enters without a gradient:
    the clock is an input to FusionNet, not a path for the loss to steer it through.
    """
    return unaided_s * (1.0 - jax.lax.stop_gradient(jnp.mean(position_gain)))


def bias_clock(bias_age_s: chex.Array, cycle_s: chex.Array, heading_measured: chex.Array,
               speed: chex.Array) -> chex.Array:
    """How long the gyro bias estimate has learnt, after one cycle (s): it grows by the
    cycle's seconds where the estimate got evidence, a heading measurement or a standstill
    (:func:`jaxfuse.physics.yaw_rate_bias_update`); ``speed`` ``[R]`` the chassis'."""
    informative = heading_measured | physics.at_standstill(speed)
    return bias_age_s + jnp.where(informative, cycle_s, 0.0)


# Recovery when lost (not in the paper). After a long outage the dead-reckoned state can
# be far from the road; every fix then looks like a wild one, and a filter that has
# learned to refuse wild fixes refuses them all and never comes back. Fixes that have
# disagreed with the state by the same offset for RECOVERY_S while the gains refused
# them (a receiver does not repeat the same wild error epoch after epoch while the car
# moves; a lost filter sees exactly that) reset the state to them, as an EKF's gate
# timeout does. Per group: (innovation size that counts, agreement between successive
# epochs), for the position (m) and the heading (rad).
RECOVERY_S = 5.0
RECOVERY_POSITION = (20.0, 5.0)
RECOVERY_HEADING = (0.3, 0.1)
_REFUSED_GAIN = 0.5  # a gain below this applies less than half of the innovation
# A ceiling this small still leaves the logit finite (logit(1e-6) = -13.8).
_MIN_CEILING = 1e-6


def _lost(lost_s, offset, previous, gain, measured, cycle_s, limits):
    """One group's recovery clock: (reset now, seconds lost, offset to remember)."""
    size, agreement = limits
    refused = measured & (jnp.linalg.norm(offset) > size) & (jnp.max(gain) < _REFUSED_GAIN)
    agrees = (jnp.linalg.norm(offset - previous) < agreement) | (lost_s == 0.0)
    counted = jnp.where(agrees, lost_s + cycle_s, cycle_s)
    # An accepted fix resets the clock; an epoch without a usable fix leaves it alone.
    lost_s = jnp.where(refused, counted, jnp.where(measured, 0.0, lost_s))
    reset = lost_s >= RECOVERY_S
    return reset, jnp.where(reset, 0.0, lost_s), jnp.where(refused, offset, previous)


class InputFeatures(NamedTuple):
    """What the networks compute from the inputs alone, before the recurrence; the filter
    computes it for every cycle at once (``[N, ...]``), as large batched matmuls.

    Attributes:
      delta_u: ``[N, R, 3]`` MotionNet's control corrections (``eq:apply_res``).
      windows: ``[N, m, F]`` the last m motion features at each epoch, oldest first.
      projected_windows: ``[N, encoder]`` each window's share of FusionNet's encoder.
      measurement_encoding: ``[N, Dh]`` MeasurementNet's dense layers on each epoch.
    """

    delta_u: chex.Array
    windows: chex.Array
    projected_windows: chex.Array
    measurement_encoding: chex.Array


def motion_windows(model: FusionModel, previous: chex.Array, q: chex.Array) -> chex.Array:
    """FusionNet's Q window at each epoch: the last m motion features up to it.

    Args:
      previous: ``[m, F]`` the window before the first cycle (the carry's).
      q: ``[N, R, F]`` motion features of every frame.

    Returns:
      ``[N, m, F]``; with R >= m each window lies inside its own cycle.
    """
    num_cycles, r, _ = q.shape
    m = model.motion_window
    if r >= m:
        return q[:, r - m :]
    sequence = jnp.concatenate([previous, q.reshape(num_cycles * r, -1)], axis=0)
    index = (jnp.arange(1, num_cycles + 1) * r)[:, None] + jnp.arange(m)[None, :]
    return sequence[index]


class MotionOutputs(NamedTuple):
    """MotionNet on every frame of N prediction windows.

    Attributes:
      delta_u: ``[N, R, 3]`` the control corrections (``eq:apply_res``).
      q: ``[N, R, F]`` the motion features.
    """

    delta_u: chex.Array
    q: chex.Array


def motion_outputs(
    model: FusionModel,
    params: chex.ArrayTree,
    frames: schema.SensorFrames,
    dropout_rng: chex.PRNGKey | None = None,
) -> MotionOutputs:
    """MotionNet on each prediction window, ``jax.vmap`` over the windows of ``frames``
    (``[N, R, ...]``; N may span many vehicles' windows, as in training); dropout on with
    a ``dropout_rng``. Under the vmap every dense layer is one GEMM over all N R frames
    (:func:`jaxfuse.nets.matmul_dtype`'s ``vmapped_rows``)."""
    deterministic = dropout_rng is None
    motion = jax.vmap(
        lambda imu, ch, key: model.apply(params, imu, ch, deterministic, True, method="motion",
                                         rngs=None if key is None else {"dropout": key}),
    )
    keys = None if deterministic else jax.random.split(dropout_rng, frames.dt.shape[0])
    return MotionOutputs(*motion(frames.imu, frames.chassis, keys))


def input_features(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    cycles: schema.Cycles,
    dropout_rng: chex.PRNGKey | None = None,
    motion: MotionOutputs | None = None,
) -> InputFeatures:
    """Run the non-recurrent networks over every frame and epoch of ``cycles`` at once.

    MotionNet reads each frame (:func:`motion_outputs`, unless ``motion`` gives its
    outputs for these cycles already), MeasurementNet's dense layers each epoch's frame
    and quality, and the window block of FusionNet's encoder each cycle's window: none
    depends on the state, so nothing of this runs inside the scan.
    """
    deterministic = dropout_rng is None
    frames = cycles.frames
    if motion is None:
        motion = motion_outputs(model, params, frames,
                                None if deterministic else jax.random.fold_in(dropout_rng, 0))
    delta_u, q = motion
    windows = motion_windows(model, carry.motion_window, q)
    projected = model.apply(params, windows, method="project_window")
    encoding = model.apply(
        params, frames.imu[:, -1], frames.chassis[:, -1], cycles.gnss, deterministic,
        method="encode_measurement",
        rngs=None if deterministic else {"dropout": jax.random.fold_in(dropout_rng, 1)},
    )
    return InputFeatures(delta_u, windows, projected, encoding)


def _check_ceiling(gain_ceiling: chex.Array | None, num_cycles: int):
    if gain_ceiling is not None and np.shape(gain_ceiling) != (num_cycles,):
        raise ValueError(f"gain_ceiling: expected shape [{num_cycles}] (one gain per cycle), "
                         f"got {list(np.shape(gain_ceiling))}")


def _update(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    inputs: CycleInputs,
    features: InputFeatures,
    dropout_rng: chex.PRNGKey | None,
    gain_ceiling: chex.Array | None = None,
) -> tuple[FilterCarry, FilterOutputs]:
    """The recurrent part of one cycle: the R motion steps, the LSTMs and the update.
    ``features`` and ``gain_ceiling`` (``[]``, see :func:`run`) are this cycle's (no N
    axis)."""
    deterministic = dropout_rng is None
    frames, gnss = inputs.frames, inputs.gnss
    u = schema.control_from_frames(frames)
    u_hat = physics.without_yaw_rate_bias(  # eq:apply_res
        physics.with_speed_scale(u, carry.speed_scale) + features.delta_u, carry.yaw_rate_bias)
    predicted = physics.rollout(carry.state, u_hat, frames.dt)
    x_pred = predicted[-1]

    x_measured = schema.state_at_fix(carry.state, predicted, frames.dt, gnss.latency)
    available = schema.usable(gnss)
    from_gnss = available & jnp.isfinite(gnss.z)
    # Where no usable GNSS speed exists (outages, tunnels, receivers without Doppler, a
    # speed the chassis contradicts: see _run_block) the chassis measures the speed: its
    # corrected control speed, compared with X_pred now.
    from_chassis = jnp.zeros(4, bool).at[2].set(~from_gnss[2])
    observed = from_gnss | from_chassis
    reference = jnp.where(from_gnss, x_measured, x_pred)
    z = jnp.where(from_gnss, gnss.z, reference)  # unobserved components: zero innovation
    z = jnp.where(from_chassis, u_hat[-1, 0], z)
    z = z.at[3].set(physics.heading_of_course(z[3], reference[3], u[-1, 0]))
    r = physics.innovation(z, reference)
    c = jnp.asarray(model.innovation_scale, jnp.float32)
    cycle_s = jnp.sum(frames.dt)
    unaided_s = carry.unaided_s + jnp.sum(physics.moving_dt(frames.dt, u[:, 0]))
    innovation = nets.innovation_features(r, c, unaided_s, u[-1, 0], carry.bias_age_s)

    meas_lstm, feature, logits = model.apply(
        params, carry.measurement_lstm, features.measurement_encoding, method="measure"
    )
    fusion_lstm, o = model.apply(
        params,
        carry.fusion_lstm,
        feature,
        features.projected_windows,
        innovation,
        deterministic,
        method="fuse",
        rngs=None if deterministic else {"dropout": dropout_rng},
    )
    own_gain = jnp.where(observed, jax.nn.sigmoid(o), 0.0)
    if gain_ceiling is not None:
        ceiling = jnp.clip(gain_ceiling, _MIN_CEILING, 1.0 - _MIN_CEILING)
        o = o.at[:2].min(jnp.log(ceiling) - jnp.log1p(-ceiling))
    x_upd = physics.gated_update(x_pred, o, r)  # r = 0 where nothing was measured
    w = jax.nn.sigmoid(o)
    reset_xy, lost_xy, offset_xy = _lost(
        carry.lost_s[0], r[:2], carry.lost_offset[:2], w[:2], from_gnss[0] & from_gnss[1],
        cycle_s, RECOVERY_POSITION)
    reset_psi, lost_psi, offset_psi = _lost(
        carry.lost_s[1], r[3:], carry.lost_offset[2:], w[3:], from_gnss[3], cycle_s,
        RECOVERY_HEADING)
    reset = jnp.stack([reset_xy, reset_xy, False, reset_psi])
    x_upd = jnp.where(reset, physics.gated_update(x_pred, jnp.full(4, jnp.inf), r), x_upd)
    x_upd = x_upd.at[2].set(physics.speed_near_chassis(x_upd[2], u_hat[-1, 0]))
    gain = jnp.where(observed, jnp.where(reset, 1.0, w), 0.0)

    scale, evidence = physics.speed_scale_update(
        carry.speed_scale, carry.scale_evidence_s, jnp.where(from_gnss[2], gnss.z[2], jnp.nan),
        jax.lax.stop_gradient(gain[2]), u[:, 0], frames.dt, gnss.latency)

    def hold(new, old):
        return jax.tree.map(lambda n, o_: jnp.where(available, n, o_), new, old)

    next_carry = FilterCarry(
        state=x_upd,
        motion_window=features.windows,
        measurement_lstm=hold(meas_lstm, carry.measurement_lstm),
        fusion_lstm=hold(fusion_lstm, carry.fusion_lstm),
        lost_s=jnp.stack([lost_xy, lost_psi]),
        lost_offset=jnp.concatenate([jnp.where(reset_xy, 0.0, offset_xy),
                                     jnp.where(reset_psi, 0.0, offset_psi)]),
        # FusionNet's own gains drive its clock, not the ceiling's: capped, a clock that
        # read every small gain as dead reckoning would grow as after an outage, and the
        # speed and heading gains would follow it there (city drives' heading RMSE 0.018
        # rad against 0.009).
        unaided_s=unaided_clock(unaided_s, jnp.where(reset[:2], 1.0, own_gain[:2])),
        # Without a gradient, like the clock: 20 s training windows cannot teach the
        # gains to serve an estimate that settles over a minute.
        yaw_rate_bias=physics.yaw_rate_bias_update(
            carry.yaw_rate_bias, jax.lax.stop_gradient(jnp.where(reset_psi, 0.0, gain[3] * r[3])),
            u[:, 2], u[:, 0], frames.dt),
        bias_age_s=bias_clock(carry.bias_age_s, cycle_s, from_gnss[3], u[:, 0]),
        speed_scale=scale,
        scale_evidence_s=evidence,
    )
    measurement = jnp.where(observed, z, jnp.nan)
    return next_carry, FilterOutputs(predicted, x_upd, logits, gain, measurement)


# Cycles whose input features are computed together: big enough for efficient batched
# matmuls (1,000 frames at R = 20; the README's latency section gives the timings of
# other block sizes), small enough that a long drive or many vmapped vehicles never
# hold every frame's activations at once.
BLOCK_CYCLES = 50


def _run_block(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    cycles: schema.Cycles,
    dropout_rng: chex.PRNGKey | None,
    motion: MotionOutputs | None,
    gain_ceiling: chex.Array | None = None,
) -> tuple[FilterCarry, FilterOutputs]:
    """The input features of these cycles at once, then the scan of the recurrence."""
    num_cycles = cycles.frames.dt.shape[0]
    # A GNSS speed the chassis' contradicts (stale, or a single antenna's unsigned speed
    # while reversing) is no measurement, for the networks too: the tuned EKF drops it
    # the same way, and the chassis stands in. Nor is a heading too vague to be worth a
    # gain (a course at walking pace), which the tuned EKF weighs by its std instead.
    chassis_speed = cycles.frames.chassis[:, -1, schema.CHASSIS_SPEED]
    cycles = cycles._replace(gnss=schema.screened(cycles.gnss, chassis_speed))
    features = input_features(model, params, carry, cycles, dropout_rng, motion)
    keys = None
    if dropout_rng is not None:
        keys = jax.random.split(jax.random.fold_in(dropout_rng, 2), num_cycles)

    def body(carry, xs):
        inputs, cycle_features, key, ceiling = xs
        return _update(model, params, carry, inputs, cycle_features, key, ceiling)

    xs = (CycleInputs(cycles.frames, cycles.gnss), features, keys, gain_ceiling)
    if num_cycles == 1:  # the streaming step: no loop
        carry, outputs = body(carry, jax.tree.map(lambda a: a[0], xs))
        return carry, jax.tree.map(lambda a: a[None], outputs)
    return jax.lax.scan(body, carry, xs)


def run(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    cycles: schema.Cycles,
    dropout_rng: chex.PRNGKey | None = None,
    block_cycles: int = BLOCK_CYCLES,
    motion: MotionOutputs | None = None,
    gain_ceiling: chex.Array | None = None,
) -> tuple[FilterCarry, FilterOutputs]:
    """The filter over N cycles of one vehicle, as ``lax.scan``.

    The non-recurrent networks (:func:`input_features`) run over ``block_cycles`` cycles
    at a time as batched matmuls, and the recurrence scans the cycles of the block; an
    outer scan goes over the blocks (and a last, shorter block takes the remainder).

    Args:
      model: the networks (static under jit).
      params: their parameters.
      carry: the starting :class:`FilterCarry` (see :func:`init_carry`).
      cycles: :class:`jaxfuse.schema.Cycles` with frames ``[N, R, ...]`` and epochs ``[N]``.
      dropout_rng: a key for training (dropout on), or None for evaluation.
      block_cycles: cycles per block (static).
      motion: MotionNet's outputs on ``cycles``' frames (``[N, R, ...]``), where the
        caller computed them already (training runs :func:`motion_outputs` once over a
        whole batch's windows); by default the filter runs MotionNet itself.
      gain_ceiling: ``[N]`` the most of each position innovation the update may apply
        (not in the paper): FusionNet's x and y logits are held at or below its logit.
        The tuned EKF's (:func:`jaxfuse.baselines.ekf.position_gains`, from the same
        start), so that the learned gain may refuse what the EKF takes but not take a fix
        harder than the EKF's covariance says it is worth (README, "Where this
        reimplementation departs"). None: FusionNet's gain alone.

    Returns:
      (the final carry, :class:`FilterOutputs` with a leading ``[N]`` axis).
    """
    num_cycles, r = schema.check_cycles(cycles)
    if cycles.frames.dt.ndim != 2 or carry.state.shape != (schema.STATE_DIM,):
        raise ValueError(
            f"run is for one vehicle (vmap it over vehicles): expected frames.dt [N, R] and "
            f"carry.state [4], got {list(cycles.frames.dt.shape)} and {list(carry.state.shape)}"
        )
    if motion is not None:
        expected = {"delta_u": (num_cycles, r, schema.CONTROL_DIM),
                    "q": (num_cycles, r, model.motion_feature_dim)}
        for name, shape in expected.items():
            got = np.shape(getattr(motion, name))
            if got != shape:
                raise ValueError(f"motion.{name}: expected shape {list(shape)} (MotionNet on "
                                 f"the cycles' frames), got {list(got)}")
    _check_ceiling(gain_ceiling, num_cycles)
    if num_cycles <= block_cycles:
        return _run_block(model, params, carry, cycles, dropout_rng, motion, gain_ceiling)
    num_blocks, remainder = divmod(num_cycles, block_cycles)
    split = num_blocks * block_cycles
    blocks = jax.tree.map(
        lambda a: a[:split].reshape(num_blocks, block_cycles, *a.shape[1:]),
        (cycles, motion, gain_ceiling))
    keys = None
    if dropout_rng is not None:
        keys = jax.random.split(jax.random.fold_in(dropout_rng, 3), num_blocks + 1)

    def block(carry, xs):
        (cycles_of_block, motion_of_block, ceiling_of_block), key = xs
        return _run_block(model, params, carry, cycles_of_block, key, motion_of_block,
                          ceiling_of_block)

    carry, outputs = jax.lax.scan(block, carry, (blocks, None if keys is None else keys[:-1]))
    outputs = jax.tree.map(lambda a: a.reshape(split, *a.shape[2:]), outputs)
    if remainder:
        rest, rest_motion, rest_ceiling = jax.tree.map(lambda a: a[split:],
                                                       (cycles, motion, gain_ceiling))
        carry, last = _run_block(model, params, carry, rest, None if keys is None else keys[-1],
                                 rest_motion, rest_ceiling)
        outputs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outputs, last)
    return carry, outputs


def cycle(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    inputs: CycleInputs,
    dropout_rng: chex.PRNGKey | None = None,
    gain_ceiling: chex.Array | None = None,
) -> tuple[FilterCarry, FilterOutputs]:
    """One filter cycle for one vehicle (:func:`run` over a single cycle; ``gain_ceiling``
    ``[]``: this cycle's, e.g. :attr:`jaxfuse.baselines.ekf.EkfOutputs.position_gain` of
    the tuned EKF's :func:`jaxfuse.baselines.ekf.cycle` on the same inputs).

    Args:
      model: the networks (static).
      params: their parameters.
      carry: :class:`FilterCarry`.
      inputs: frames ``[R, ...]`` and one epoch.
      dropout_rng: a key for training (dropout on), or None for evaluation.

    Returns:
      (the next carry, :class:`FilterOutputs` of this cycle).
    """
    cycles = schema.Cycles(*jax.tree.map(lambda a: a[None], tuple(inputs)))
    ceiling = None if gain_ceiling is None else jnp.reshape(gain_ceiling, (1,))
    carry, outputs = run(model, params, carry, cycles, dropout_rng, gain_ceiling=ceiling)
    return carry, jax.tree.map(lambda a: a[0], outputs)


# Module-level jits with the model static: every make_step / make_run / run_chunked of
# the same model shares one compiled function per input shape.
_cycle_jit = jax.jit(cycle, static_argnums=0)
_run_jit = jax.jit(run, static_argnums=0)


def make_step(model: FusionModel, validate: bool = True):
    """A jitted ``step(params, carry, cycle_inputs, gain_ceiling=None) -> (carry, outputs)``
    for online use: one call per cycle as the data arrives (batch 1, evaluation mode).

    With ``validate``, each call first checks its inputs on the host
    (:func:`jaxfuse.schema.validate_inputs`: a clear error for bad frames, a warning and a
    missing epoch for a fix without a position); ``validate=False`` skips that for a
    caller that validated its stream already and wants the lowest latency. For drives
    that go far from the origin, see :func:`shift_origin`.
    """
    if not validate:
        return functools.partial(_cycle_jit, model)

    def checked_step(params, carry, inputs: CycleInputs, gain_ceiling=None):
        return _cycle_jit(model, params, carry, CycleInputs(*schema.validate_inputs(*inputs)),
                          gain_ceiling=gain_ceiling)

    return checked_step


def make_run(model: FusionModel, validate: bool = True):
    """A jitted ``run(params, carry, cycles, gain_ceiling=None) -> (carry, outputs)``
    (evaluation mode); with ``validate``, cycles are checked on the host first (see
    :func:`make_step`)."""
    if not validate:
        return functools.partial(_run_jit, model)

    def checked_run(params, carry, cycles: schema.Cycles, gain_ceiling=None):
        return _run_jit(model, params, carry, schema.validate_cycles(cycles),
                        gain_ceiling=gain_ceiling)

    return checked_run


def shift_origin(carry: FilterCarry, offset: chex.Array) -> FilterCarry:
    """The same carry with positions measured from ``offset`` ``[2]`` (m, world frame).

    float32 positions far from the origin lose precision: 180 km out, one ulp is 16 mm
    and a 5 m step per cycle rounds the same way every cycle, so the error grows with
    the drive (see the README's long-drive results). The networks never see absolute
    positions, only innovations, so moving the origin changes nothing but the rounding;
    :func:`run_chunked` does it between chunks, and an online caller can do the same
    every few minutes (shifting its GNSS fixes by the same offset).
    """
    offset = jnp.asarray(offset, carry.state.dtype)
    return carry._replace(state=carry.state.at[..., :2].add(-offset))


def run_chunked(
    model: FusionModel,
    params: chex.ArrayTree,
    carry: FilterCarry,
    cycles: schema.Cycles,
    chunk_cycles: int = 500,
    gain_ceiling: chex.Array | None = None,
) -> tuple[FilterCarry, FilterOutputs]:
    """:func:`run` over a long drive in chunks, each in coordinates centred on its start.

    Same results as one scan up to float32 rounding, which no longer grows with the
    distance from the origin (see :func:`shift_origin`); host memory for outputs and
    device memory for one chunk at a time. The origin is carried in float64 on the host.
    Compiles at most two shapes (the chunk and the last, shorter one).

    Args:
      model, params: the filter.
      carry: the starting carry (absolute coordinates, one vehicle).
      cycles: frames ``[N, R, ...]`` and epochs ``[N]`` of one vehicle (numpy or jax).
      chunk_cycles: cycles per jitted call (500 at R = 20 is 100 s of driving).
      gain_ceiling: ``[N]`` or None, as for :func:`run` (a weight, so no chunk shifts it).

    Returns:
      (the final carry in absolute coordinates, :class:`FilterOutputs` as numpy arrays
      with a leading ``[N]`` axis; ``predicted`` and ``updated`` in float64).
    """
    if chunk_cycles < 1:
        raise ValueError(f"chunk_cycles: expected >= 1, got {chunk_cycles}")
    num_cycles, _ = schema.check_cycles(cycles)
    _check_ceiling(gain_ceiling, num_cycles)
    run_fn = make_run(model)
    origin = np.asarray(carry.state[:2], np.float64)
    carry = shift_origin(carry, origin)
    pieces = []
    for start in range(0, num_cycles, chunk_cycles):
        chunk = jax.tree.map(lambda a, s=start: a[s : s + chunk_cycles], cycles)
        z = np.array(chunk.gnss.z, np.float64)
        z[..., :2] -= origin
        chunk = chunk._replace(gnss=chunk.gnss._replace(z=z.astype(np.float32)))
        ceiling = None if gain_ceiling is None else gain_ceiling[start : start + chunk_cycles]
        carry, out = run_fn(params, carry, chunk, ceiling)
        out = jax.tree.map(np.asarray, out)
        predicted = out.predicted.astype(np.float64)
        predicted[..., :2] += origin
        updated = out.updated.astype(np.float64)
        updated[:, :2] += origin
        pieces.append(out._replace(predicted=predicted, updated=updated))
        shift = np.asarray(carry.state[:2], np.float64)
        carry = shift_origin(carry, shift)
        origin = origin + shift
    outputs = jax.tree.map(lambda *parts: np.concatenate(parts), *pieces)
    return shift_origin(carry, -origin), outputs
