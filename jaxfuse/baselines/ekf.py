"""The EKF baselines: the paper's EKF and the tuned EKF, one implementation.

State [x, y, v, psi] as everywhere in jaxfuse. Each cycle runs R predictions through the
same motion model as the learned filter (:func:`jaxfuse.physics.rollout`, with the control
u of :func:`jaxfuse.schema.control_from_frames`), propagating the covariance with the
Jacobian :func:`jaxfuse.physics.motion_jacobian` (tested against ``jax.jacfwd``), then one
full-state update (H = I) with the epoch's GNSS message.

Noise model
-----------
* Process noise is continuous-time: Q_k = diag(q^2) dt_k, q = exp(log_process_std) in
  state units per sqrt(second), so it means the same at any rate or jitter.
* Measurement noise is built from the receiver's reported std per component. Where the
  receiver reports none (NaN) or a non-positive value, ``exp(log_fallback_std)`` is used
  instead. That std is then inflated and floored by solution type, in quadrature:
  sigma^2 = (inflation * std)^2 + floor^2 (smooth, so the floor has a gradient).
  Floors and inflations are indexed by ``solution_type + 1`` (UNKNOWN, NONE, SINGLE,
  DGNSS, RTK_FLOAT, RTK_FIXED).
* Adaptive noise (``params.adaptive_noise``): where the receiver reports no std, one
  fixed fallback cannot serve a logger in open sky (~0.5 m) and in an urban canyon (tens
  of metres), so the variance is estimated from the innovations instead (covariance
  matching, Mohamed & Schwarz 1999; Sage-Husa): per component a forgetting-weighted mean
  of r_i^2 - P_ii (prior P) over the epochs that passed the gate, blended with the
  fallback variance above as a prior worth ``exp(log_adaptive_prior)`` epochs that fades
  with the same forgetting, floored at ``exp(log_adaptive_floor)^2``. Forgetting factor
  exp(-1 / tau) per sample, tau = ``exp(log_adaptive_epochs)`` epochs. The estimate uses
  the epochs before the current one (an outlier cannot raise its own variance into the
  gate), and a sample's r^2 is clipped at the gate, so gated outliers and resets never
  enter it. Reported std keeps the inflation/floor model.
* Each component i is gated on its normalised innovation r_i^2 / S_ii against
  ``gate[i]`` (a chi-square(1) quantile): rejected components are not updated.

The paper's EKF (:func:`paper_params`) has inflation 1, a negligible floor and the gate
open (1e12), and compares each fix with the current prediction; the tuned EKF switches
gating, floors, inflation and adaptive noise on and has its noise fitted on the training split
(:mod:`jaxfuse.baselines.fit_ekf`). Same code, other params. The tuned EKF's params also
switch on (see :class:`EkfParams`): latency compensation from each epoch's
``gnss.latency`` (data, per epoch), the geometry gate (a fix whose own flags say it was
not measured, :func:`jaxfuse.schema.has_geometry`, is no measurement), and the chassis'
speed as the speed measurement where GNSS gives none or one that disagrees with the
wheels (a stale fix), so the state speed does not drift through a tunnel; gate-timeout
resets only take credible fixes (:func:`reset_credible`); and the gyro bias estimate the
learned filter uses (:func:`jaxfuse.physics.yaw_rate_bias_update`, fed with the EKF's own
heading correction and carried beside its state rather than in it, so the state stays
[x, y, v, psi] and the covariance 4 x 4).

Missing data
------------
Epochs with no message skip the update. A NaN component of z is unobserved: the masked
update zeroes its row of H and gives it unit noise, which is exactly the update with that
row removed (its gain column is zero), so no NaN and no huge number enters the algebra or a
gradient. The covariance update is the Joseph form followed by symmetrisation, so it stays
symmetric positive definite.

During fitting the hard gate (a step function, zero gradient) is replaced by a soft one,
``gate_softness`` > 0: the component's variance is divided by
sigmoid((gate - r^2/S) / softness), which tends to the hard gate as softness -> 0; the
same sigmoid weighs each epoch's sample of the adaptive noise estimate.
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxfuse import integrity, physics, schema
from jaxfuse.baselines import Method

NUM_TYPE_ROWS = schema.NUM_SOLUTION_TYPES + 1  # UNKNOWN gets row 0
GATE_OPEN = 1e12  # a gate no finite normalised innovation reaches
CHI2_1DOF_999 = 10.83  # chi-square(1) 99.9 % quantile
_MIN_GATE_WEIGHT = 1e-6  # soft gate: variance grows at most 1e6-fold
RESET_AFTER_EPOCHS = 25.0  # 5 s of rejected fixes at 5 Hz before a reset to GNSS
# A fix counts towards a reset only if its DOP is below this (or unreported): receivers
# flag the stale and dead-reckoned fixes they emit in tunnels with DOP 99.99.
RESET_MAX_DOP = 10.0
# Reported std is trusted within these bounds (m, m/s or rad): beyond them a receiver's
# figure is garbage, and an infinite or zero variance would break the Cholesky solve.
STD_RANGE = (1e-3, 1e4)


class EkfParams(NamedTuple):
    """Noise parameters (pure arrays, so ``jax.grad`` fits them).

    Attributes:
      log_process_std: ``[4]`` log q, continuous-time process noise of [x, y, v, psi]
        (m, m, m/s, rad per sqrt(s)).
      log_initial_std: ``[4]`` log std of the initial covariance.
      log_fallback_std: ``[4]`` log std used where the receiver reports none.
      log_floor: ``[6, 4]`` log noise floor per solution type row and component.
      log_inflation: ``[6, 4]`` log inflation of the reported std, same layout.
      gate: ``[4]`` threshold on r_i^2 / S_ii per component.
      gate_timeout: ``[4]`` consecutive gated-out epochs of plausible fixes after which a
        component is reset to the fix (inf: never). Without it a state that drifted
        further than its covariance admits (a long tunnel) rejects every later fix and
        never recovers: PX4's EKF2 resets to GPS after a timeout for the same reason.
      compensate_latency: ``[]`` 1.0: the innovation is taken against the state when the
        fix was measured (:func:`jaxfuse.schema.state_at_fix` with the epoch's
        ``latency``); 0.0: against the current prediction (the paper's EKF). A switch,
        not fitted.
      geometry_gate: ``[]`` 1.0: fixes whose own flags say they were not measured
        (``~schema.has_geometry``: DOP 99.99, fewer than 4 satellites) are not
        measurements (neither used nor counted towards a reset); 0.0: they are used like
        any fix (the paper's EKF, ungated). A switch, not fitted.
      chassis_speed: ``[]`` 1.0: on an epoch whose GNSS speed is no measurement (no
        message, NaN, no geometry) the chassis' speed is used as one, with std
        ``exp(log_chassis_speed_std)``; 0.0: never (the paper's EKF). The state speed
        integrates the chassis' acceleration, whose grade and bias errors make it drift
        by tens of m/s in a long tunnel otherwise. On, the chassis' speed also refuses a
        GNSS speed it contradicts (:func:`jaxfuse.schema.speed_agrees`) and turns a course
        over ground that points backwards while the car reverses
        (:func:`jaxfuse.physics.heading_of_course`), as in the learned filter. A switch,
        not fitted.
      log_chassis_speed_std: ``[]`` log std of that speed measurement (m/s), fitted.
      adaptive_noise: ``[]`` 1.0: where the receiver reports no std the measurement
        variance is estimated from the innovations (see the module docstring); 0.0: the
        fallback std is used as it is (the paper's EKF). A switch, not fitted.
      log_adaptive_epochs: ``[4]`` log time constant tau of that estimate's exponential
        forgetting, in accepted epochs (25: 5 s at 5 Hz), fitted.
      log_adaptive_prior: ``[4]`` log weight, in epochs, of the fallback variance as the
        estimate's prior (it fades like any sample), fitted.
      log_adaptive_floor: ``[4]`` log of the smallest std the estimate may reach (m, m,
        m/s, rad), fitted.
      yaw_rate_bias: ``[]`` 1.0: a gyro bias estimate is taken off the control's yaw rate,
        updated after each cycle from the heading correction and at standstill
        (:func:`jaxfuse.physics.yaw_rate_bias_update`, the learned filter's own
        estimator); 0.0: none (the paper's EKF). A switch, not fitted.
      standstill_hold: ``[]`` 1.0: the position's process noise accrues only over frames
        in which the chassis says the car moves (:func:`jaxfuse.physics.moving_dt`), so a
        car waiting at the lights does not grow its covariance and take the next fixes
        more strongly; 0.0: over every frame (the paper's EKF). A switch, not fitted.
      speed_scale: ``[]`` 1.0: the chassis speed is multiplied by a scale estimate, a
        running mean of the accepted GNSS speeds' ratio to it
        (:func:`jaxfuse.physics.speed_scale_update`, the learned filter's own estimator,
        carried beside the state); 0.0: none (the paper's EKF). A switch, not fitted.
    """

    log_process_std: chex.Array
    log_initial_std: chex.Array
    log_fallback_std: chex.Array
    log_floor: chex.Array
    log_inflation: chex.Array
    gate: chex.Array
    gate_timeout: chex.Array
    compensate_latency: chex.Array
    geometry_gate: chex.Array
    chassis_speed: chex.Array
    log_chassis_speed_std: chex.Array
    adaptive_noise: chex.Array
    log_adaptive_epochs: chex.Array
    log_adaptive_prior: chex.Array
    log_adaptive_floor: chex.Array
    yaw_rate_bias: chex.Array
    standstill_hold: chex.Array
    speed_scale: chex.Array


class AdaptiveNoise(NamedTuple):
    """The running innovation statistics of the adaptive noise estimate, ``[4]`` each.

    Attributes:
      total: forgetting-weighted sum of the samples r_i^2 - P_ii.
      weight: forgetting-weighted number of samples.
      prior: the fallback prior's remaining weight (epochs).
    """

    total: chex.Array
    weight: chex.Array
    prior: chex.Array


class EkfCarry(NamedTuple):
    """Mean ``[4]``, covariance ``[4, 4]`` after the last update, per component the
    number of consecutive epochs whose plausible fix the gate rejected ``[4]``, the
    adaptive noise statistics (:class:`AdaptiveNoise`), the gyro bias estimate ``[]``
    (rad/s; stays 0 with ``params.yaw_rate_bias`` off), and the chassis speed's scale
    estimate ``[]`` with the seconds of GNSS speed it rests on ``[]`` (stays 1 with
    ``params.speed_scale`` off)."""

    state: chex.Array
    covariance: chex.Array
    rejected: chex.Array
    noise: AdaptiveNoise
    yaw_rate_bias: chex.Array
    speed_scale: chex.Array
    scale_evidence_s: chex.Array


class EkfOutputs(NamedTuple):
    """Per-cycle outputs (leading ``[N]`` from :func:`run`); the first two fields are
    :class:`jaxfuse.schema.Estimates`'.

    Attributes:
      predicted: ``[R, 4]`` state after each prediction.
      updated: ``[4]`` state after the update.
      covariance: ``[4, 4]`` covariance after the update.
      accepted: ``[4]`` bool, components that updated the state (observed and in gate).
      position_gain: ``[]`` the weight the update gave the position fix
        (:func:`position_share`; 0 where the position was not accepted).
    """

    predicted: chex.Array
    updated: chex.Array
    covariance: chex.Array
    accepted: chex.Array
    position_gain: chex.Array


def _log_rows(values) -> chex.Array:
    """log of per-component ``values`` repeated for every solution-type row, ``[6, 4]``."""
    return jnp.log(jnp.broadcast_to(jnp.asarray(values, jnp.float32), (NUM_TYPE_ROWS, 4)))


def paper_params() -> EkfParams:
    """The paper's EKF: fixed hand-set process noise, the receiver's std as reported.

    q: chassis speed scale errors of ~1-2 % move position by ~0.2 m/sqrt(s) at city speed;
    the state speed integrates the ESC acceleration, which sees gravity on grades
    (~0.25 m/s^2 at 2.5 %), hence 0.5 m/s/sqrt(s); the gyro's uncompensated turn-on bias
    (~0.003 rad/s) gives ~0.02 rad/sqrt(s). The fallback (receiver gave no std) is a
    single-point fix's few metres, 0.5 m/s and 0.2 rad. The initial covariance is small
    because every method starts from the truth. Inflation 1, floor 1e-6 (none in effect),
    gate open.
    """
    return EkfParams(
        log_process_std=jnp.log(jnp.array([0.2, 0.2, 0.5, 0.02])),
        log_initial_std=jnp.log(jnp.array([0.1, 0.1, 0.1, 0.01])),
        log_fallback_std=jnp.log(jnp.array([5.0, 5.0, 0.5, 0.2])),
        log_floor=_log_rows(1e-6),
        log_inflation=_log_rows(1.0),
        gate=jnp.full((4,), GATE_OPEN, jnp.float32),
        gate_timeout=jnp.full((4,), jnp.inf, jnp.float32),
        compensate_latency=jnp.zeros((), jnp.float32),
        geometry_gate=jnp.zeros((), jnp.float32),
        chassis_speed=jnp.zeros((), jnp.float32),
        log_chassis_speed_std=jnp.log(jnp.asarray(0.3, jnp.float32)),
        adaptive_noise=jnp.zeros((), jnp.float32),
        log_adaptive_epochs=jnp.log(jnp.full((4,), 25.0, jnp.float32)),
        log_adaptive_prior=jnp.log(jnp.full((4,), 2.0, jnp.float32)),
        log_adaptive_floor=jnp.log(jnp.array([0.1, 0.1, 0.02, 0.002], jnp.float32)),
        yaw_rate_bias=jnp.zeros((), jnp.float32),
        standstill_hold=jnp.zeros((), jnp.float32),
        speed_scale=jnp.zeros((), jnp.float32),
    )


def tuned_initial_params() -> EkfParams:
    """The tuned EKF before fitting: the paper's noise plus gating at the chi-square(1)
    99.9 % quantile and a floor per component (what an engineer would set by hand: a few
    decimetres, 5 cm/s, half a degree) and the adaptive noise for receivers reporting no
    std (forgetting over 25 epochs, a prior of 2 epochs at the fallback, a floor of 10 cm,
    2 cm/s, 0.1 degree) and the gyro bias estimate, the starting point of
    :mod:`jaxfuse.baselines.fit_ekf`."""
    return paper_params()._replace(
        log_floor=_log_rows([0.3, 0.3, 0.05, 0.01]),
        gate=jnp.full((4,), CHI2_1DOF_999, jnp.float32),
        gate_timeout=jnp.full((4,), RESET_AFTER_EPOCHS, jnp.float32),
        compensate_latency=jnp.ones((), jnp.float32),
        geometry_gate=jnp.ones((), jnp.float32),
        chassis_speed=jnp.ones((), jnp.float32),
        adaptive_noise=jnp.ones((), jnp.float32),
        yaw_rate_bias=jnp.ones((), jnp.float32),
        standstill_hold=jnp.ones((), jnp.float32),
        speed_scale=jnp.ones((), jnp.float32),
    )


def symmetrize(matrix: chex.Array) -> chex.Array:
    """(M + M^T) / 2 over the last two axes."""
    return 0.5 * (matrix + jnp.swapaxes(matrix, -1, -2))


def pd_solve(matrix: chex.Array, rhs: chex.Array) -> chex.Array:
    """matrix^-1 rhs for a symmetric positive definite ``[n, n]`` matrix, via Cholesky."""
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(matrix, lower=True), rhs)


def masked_update(
    x_pred: chex.Array,
    cov: chex.Array,
    residual: chex.Array,
    variance: chex.Array,
    mask: chex.Array,
) -> tuple[chex.Array, chex.Array]:
    """Kalman update with H = I restricted to the components where ``mask`` is 1.

    Rows of H where mask = 0 are zeroed and given unit noise, which equals removing those
    rows (their gain columns are exactly zero). The covariance update is the Joseph form,
    symmetrised. Heading is not wrapped here (the caller knows its state).

    Args:
      x_pred: ``[n]`` prior mean.
      cov: ``[n, n]`` prior covariance.
      residual: ``[n]`` innovation z - x_pred (finite everywhere).
      variance: ``[n]`` measurement variances (> 0).
      mask: ``[n]`` float in {0, 1}.

    Returns:
      (posterior mean ``[n]``, posterior covariance ``[n, n]``).
    """
    x, cov, _ = _kalman_update(x_pred, cov, residual, variance, mask)
    return x, cov


def _kalman_update(x_pred, cov, residual, variance, mask):
    """:func:`masked_update`'s (mean, covariance) and its gain K ``[n, n]``."""
    eye = jnp.eye(x_pred.shape[-1], dtype=cov.dtype)
    h = eye * mask
    r = jnp.diag(mask * variance + (1.0 - mask))
    s = symmetrize(h @ cov @ h.T + r)
    gain = pd_solve(s, h @ cov).T  # K = P H^T S^-1, S and P symmetric
    x = x_pred + gain @ (mask * residual)
    i_kh = eye - gain @ h
    cov = symmetrize(i_kh @ cov @ i_kh.T + gain @ r @ gain.T)
    return x, cov, gain


# r' r is floored at this (m) squared: the share of a vanishing innovation is undefined,
# and applies nothing.
_TINY_INNOVATION_M = 0.01


def position_share(gain: chex.Array, residual: chex.Array, mask: chex.Array) -> chex.Array:
    """``[]`` the share of the position innovation ``residual[:2]`` that the position
    block of the Kalman gain ``gain`` ``[4, 4]`` applies along it, r' K_pp r / r' r, in
    [0, 1]; 0 unless ``mask`` ``[4]`` holds both position components. The other
    components' innovations move the position too, through the covariance; this is the
    weight the update gives the position fix itself."""
    r = residual[:2]
    share = r @ gain[:2, :2] @ r / jnp.maximum(r @ r, _TINY_INNOVATION_M**2)
    return jnp.where((mask[0] > 0) & (mask[1] > 0), jnp.clip(share, 0.0, 1.0), 0.0)


def std_reported(gnss: schema.GnssEpochs) -> chex.Array:
    """``[4]`` bool: the receiver reported a usable std (finite, positive)."""
    return jnp.isfinite(gnss.std) & (gnss.std > 0)


def measurement_variance(params: EkfParams, gnss: schema.GnssEpochs) -> chex.Array:
    """sigma^2 of each component of one epoch, ``[4]``: fallback, inflation, floor."""
    std = jnp.where(std_reported(gnss), gnss.std, jnp.exp(params.log_fallback_std))
    std = jnp.clip(std, *STD_RANGE)
    row = jnp.clip(gnss.solution_type + 1, 0, NUM_TYPE_ROWS - 1)
    inflation = jnp.exp(params.log_inflation[row])
    floor = jnp.exp(params.log_floor[row])
    return (inflation * std) ** 2 + floor**2


def init_noise(params: EkfParams) -> AdaptiveNoise:
    """No samples yet: the estimate is the fallback prior."""
    zeros = jnp.zeros(4, jnp.float32)
    return AdaptiveNoise(zeros, zeros, jnp.exp(params.log_adaptive_prior) + zeros)


def adaptive_variance(
    params: EkfParams, noise: AdaptiveNoise, prior_variance: chex.Array
) -> chex.Array:
    """The adaptive estimate of the measurement variance ``[4]``: the samples' weighted
    mean blended with ``prior_variance`` (the fallback model's), floored and bounded."""
    weight = jnp.maximum(noise.prior + noise.weight, 1e-12)
    estimate = (noise.prior * prior_variance + noise.total) / weight
    floor = jnp.exp(2.0 * params.log_adaptive_floor)
    return jnp.clip(jnp.maximum(estimate, floor), STD_RANGE[0] ** 2, STD_RANGE[1] ** 2)


def update_noise(
    params: EkfParams,
    noise: AdaptiveNoise,
    residual: chex.Array,
    prior_cov_diag: chex.Array,
    bound: chex.Array,
    weight: chex.Array,
) -> AdaptiveNoise:
    """Add one epoch's samples r^2 - P_ii (r^2 clipped at ``bound``), each weighted by
    ``weight`` in [0, 1] (0: no sample, the statistics stay as they are)."""
    sample = jnp.minimum(residual**2, bound) - prior_cov_diag
    decay = jnp.exp(-weight / jnp.exp(params.log_adaptive_epochs))
    limit = STD_RANGE[1] ** 2 / (1.0 - jnp.exp(-1.0 / jnp.exp(params.log_adaptive_epochs)))
    return AdaptiveNoise(
        total=jnp.clip(decay * noise.total + weight * sample, -limit, limit),
        weight=decay * noise.weight + weight,
        prior=decay * noise.prior,
    )


def init_carry(params: EkfParams, initial_state: chex.Array) -> EkfCarry:
    """The filter at ``initial_state`` ``[4]`` with covariance diag(initial_std^2)."""
    return EkfCarry(
        state=jnp.asarray(initial_state, jnp.float32),
        covariance=jnp.diag(jnp.exp(2.0 * params.log_initial_std)),
        rejected=jnp.zeros(4, jnp.float32),
        noise=init_noise(params),
        yaw_rate_bias=jnp.zeros((), jnp.float32),
        speed_scale=jnp.ones((), jnp.float32),
        scale_evidence_s=jnp.zeros((), jnp.float32),
    )


def predict(
    params: EkfParams, carry: EkfCarry, frames: schema.SensorFrames
) -> tuple[chex.Array, chex.Array]:
    """R prediction steps from the carried state.

    Args:
      params: :class:`EkfParams`.
      carry: the last update.
      frames: one cycle's frames, arrays ``[R, ...]``.

    Returns:
      (predicted states ``[R, 4]``, covariance after the last step ``[4, 4]``).
    """
    u = physics.without_yaw_rate_bias(
        physics.with_speed_scale(schema.control_from_frames(frames), carry.speed_scale),
        carry.yaw_rate_bias)
    predicted = physics.rollout(carry.state, u, frames.dt)
    cov = physics.propagate_covariance(
        carry.covariance, carry.state, predicted, u, frames.dt,
        jnp.exp(params.log_process_std), params.standstill_hold > 0.5)
    return predicted, symmetrize(cov)


def reset_credible(
    gnss: schema.GnssEpochs, speed_reference: chex.Array | None = None
) -> chex.Array:
    """``[4]`` bool: components of one epoch that a gate-timeout reset may take.

    A reset throws the filter's estimate away for the fix, so it needs more than the
    gate's own input: the fix must be measured (:func:`jaxfuse.schema.has_geometry`), with
    a DOP below :data:`RESET_MAX_DOP` (or unreported), and its speed must agree with the
    chassis' speed (:func:`jaxfuse.schema.speed_agrees`): a stale or dead-reckoned fix
    repeats the speed of its last real epoch, and a receiver that reports no DOP gives no
    other sign of it.
    ``speed_reference`` None: no speed check.
    """
    observed = gnss.available & jnp.isfinite(gnss.z)
    credible = observed & schema.has_geometry(gnss) & ~(gnss.dop >= RESET_MAX_DOP)
    if speed_reference is None:
        return credible
    return credible.at[2].set(credible[2] & schema.speed_agrees(gnss, speed_reference))


def update(
    params: EkfParams,
    x_pred: chex.Array,
    cov: chex.Array,
    gnss: schema.GnssEpochs,
    gate_softness: float | None = None,
    x_measured: chex.Array | None = None,
    rejected: chex.Array | None = None,
    speed_reference: chex.Array | None = None,
    noise: AdaptiveNoise | None = None,
) -> tuple[chex.Array, chex.Array, chex.Array, chex.Array, AdaptiveNoise]:
    """The gated, masked full-state update with one epoch.

    Which fixes count, in order (hard gate):

    1. Observed: the epoch has a message and the component is finite.
    2. Measured: with ``params.geometry_gate`` on, a fix whose own flags say there was no
       geometry (``~schema.has_geometry``) is no measurement at all, whatever its std;
       with ``params.chassis_speed`` on, neither is a GNSS speed that disagrees with the
       chassis' (:func:`jaxfuse.schema.speed_agrees`; a stale fix from a receiver that
       flags nothing).
    3. Accepted: measured and inside the gate (nis <= ``params.gate``), or reset.
    4. Reset: measured, credible (:func:`reset_credible`) and rejected on
       ``params.gate_timeout`` consecutive credible epochs: the component takes the fix.
       Only credible rejections count; an accepted fix restarts the count, any other
       epoch leaves it as it is.

    With ``params.adaptive_noise`` on, components whose std the receiver does not report
    take their variance from ``noise`` (:func:`adaptive_variance`), and their in-gate
    innovations (soft gate: weighted by the gate's sigmoid) update it.

    Args:
      params: :class:`EkfParams`.
      x_pred: ``[4]`` prior state.
      cov: ``[4, 4]`` prior covariance.
      gnss: one epoch (arrays without the ``N`` axis).
      gate_softness: None for the hard gate; > 0 for the soft gate used while fitting
        (no resets; no-geometry fixes are still excluded when the geometry gate is on).
      x_measured: the predicted state at the time the fix was measured (a delayed fix),
        whose innovation corrects ``x_pred``; None for ``x_pred`` itself.
      rejected: ``[4]`` consecutive credible, gated-out fixes so far (None: zeros).
      speed_reference: the chassis' speed at the epoch (m/s, signed) for
        :func:`reset_credible`, as the stand-in speed measurement and to turn a course
        pointing backwards while reversing (``params.chassis_speed``); None: none of it.
      noise: the adaptive noise statistics so far (None: :func:`init_noise`).

    Returns:
      (posterior state ``[4]``, posterior covariance ``[4, 4]``, accepted ``[4]`` bool,
      the updated rejection counts ``[4]``, the updated :class:`AdaptiveNoise`, the weight
      given the position fix ``[]``: :func:`position_share`).
    """
    x_measured = x_pred if x_measured is None else x_measured
    rejected = jnp.zeros(4) if rejected is None else rejected
    noise = init_noise(params) if noise is None else noise
    observed = gnss.available & jnp.isfinite(gnss.z)
    measured = observed & (schema.has_geometry(gnss) | (params.geometry_gate < 0.5))
    if speed_reference is not None:
        # With the chassis' speed at hand, a GNSS speed far from it is no measurement.
        agrees = schema.speed_agrees(gnss, speed_reference) | (params.chassis_speed < 0.5)
        measured = measured.at[2].set(measured[2] & agrees)
    z = jnp.where(observed, gnss.z, x_measured)  # before any arithmetic: no NaN in gradients
    if speed_reference is not None:
        # A single antenna's course points backwards while the chassis says the car
        # reverses: the learned filter's rule.
        course = physics.heading_of_course(z[3], x_measured[3], speed_reference)
        z = z.at[3].set(jnp.where(params.chassis_speed > 0.5, course, z[3]))
    residual = physics.innovation(z, x_measured)
    variance = measurement_variance(params, gnss)
    adapt = (params.adaptive_noise > 0.5) & ~std_reported(gnss)
    variance = jnp.where(adapt, adaptive_variance(params, noise, variance), variance)
    prior_var = jnp.diagonal(cov)
    nis = residual**2 / (prior_var + variance)
    credible = measured & reset_credible(gnss, speed_reference)
    # The adaptive estimate's samples: in-gate innovations of unreported components.
    sample_bound = params.gate * (prior_var + variance)
    if gate_softness is None:
        reset = credible & (rejected >= params.gate_timeout)
        sample_weight = (measured & (nis <= params.gate)).astype(cov.dtype)
        # A reset takes the fix: the prior's variance of that component grows by r^2.
        cov = cov + jnp.diag(jnp.where(reset, residual**2, 0.0))
        accepted = measured & ((nis <= params.gate) | reset)
    else:
        weight = jax.nn.sigmoid((params.gate - nis) / gate_softness)
        sample_weight = jnp.where(measured, weight, 0.0)
        variance = variance / jnp.maximum(weight, _MIN_GATE_WEIGHT)
        accepted = measured
    noise = update_noise(params, noise, residual, prior_var, sample_bound,
                         jnp.where(adapt, sample_weight, 0.0))
    rejected = jnp.where(accepted, 0.0, rejected + credible)
    mask = accepted
    if speed_reference is not None:
        # No GNSS speed this epoch: the chassis' speed stands in (params.chassis_speed).
        stand_in = (params.chassis_speed > 0.5) & ~measured[2] & jnp.isfinite(speed_reference)
        reference = jnp.where(stand_in, speed_reference, x_pred[2])
        residual = residual.at[2].set(jnp.where(stand_in, reference - x_pred[2], residual[2]))
        variance = variance.at[2].set(
            jnp.where(stand_in, jnp.exp(2.0 * params.log_chassis_speed_std), variance[2]))
        mask = mask.at[2].set(mask[2] | stand_in)
    mask = mask.astype(cov.dtype)
    x, cov, gain = _kalman_update(x_pred, cov, residual, variance, mask)
    return (physics.wrap_heading(x), cov, accepted, rejected, noise,
            position_share(gain, residual, mask))


def cycle(
    params: EkfParams,
    carry: EkfCarry,
    inputs: schema.Cycles,
    gate_softness: float | None = None,
) -> tuple[EkfCarry, EkfOutputs]:
    """One cycle (R predictions, one update) for one vehicle.

    With ``params.compensate_latency`` on, the fix is compared with the state when it was
    measured, ``inputs.gnss.latency`` s before the epoch
    (:func:`jaxfuse.schema.state_at_fix`, interpolated between the cycle's states), and
    the innovation corrects the current prediction (the usual delayed-measurement
    approximation, as PX4's EKF2 does with its GPS delay); off, it is compared with the
    current prediction.

    Args:
      params: :class:`EkfParams`.
      carry: :class:`EkfCarry`.
      inputs: frames ``[R, ...]`` and one epoch (a ``CycleInputs``-like pair).
      gate_softness: see :func:`update`.

    Returns:
      (next carry, :class:`EkfOutputs`).
    """
    predicted, cov = predict(params, carry, inputs.frames)
    at_fix = schema.state_at_fix(carry.state, predicted, inputs.frames.dt, inputs.gnss.latency)
    x_measured = jnp.where(params.compensate_latency > 0.5, at_fix, predicted[-1])
    speed_reference = inputs.frames.chassis[-1, schema.CHASSIS_SPEED] * carry.speed_scale
    x, cov, accepted, rejected, noise, position_gain = update(
        params, predicted[-1], cov, inputs.gnss, gate_softness, x_measured, carry.rejected,
        speed_reference, carry.noise,
    )
    u = schema.control_from_frames(inputs.frames)
    bias = physics.yaw_rate_bias_update(
        carry.yaw_rate_bias, physics.wrap_angle(x[3] - predicted[-1, 3]), u[:, 2], u[:, 0],
        inputs.frames.dt)
    bias = jnp.where(params.yaw_rate_bias > 0.5, bias, 0.0)
    scale, evidence = physics.speed_scale_update(
        carry.speed_scale, carry.scale_evidence_s,
        jnp.where(accepted[2], inputs.gnss.z[2], jnp.nan), jnp.ones(()), u[:, 0],
        inputs.frames.dt, inputs.gnss.latency)
    on = params.speed_scale > 0.5
    scale, evidence = jnp.where(on, scale, 1.0), jnp.where(on, evidence, 0.0)
    return (EkfCarry(x, cov, rejected, noise, bias, scale, evidence),
            EkfOutputs(predicted, x, cov, accepted, position_gain))


def run(
    params: EkfParams,
    carry: EkfCarry,
    cycles: schema.Cycles,
    gate_softness: float | None = None,
) -> tuple[EkfCarry, EkfOutputs]:
    """The EKF over N cycles of one vehicle, one ``lax.scan``.

    Args:
      params: :class:`EkfParams`.
      carry: from :func:`init_carry`.
      cycles: frames ``[N, R, ...]``, epochs ``[N, ...]`` (with their per-epoch latency).
      gate_softness: see :func:`update`.

    Returns:
      (final carry, :class:`EkfOutputs` with a leading ``[N]`` axis).
    """
    chex.assert_rank(cycles.frames.dt, 2)
    return jax.lax.scan(functools.partial(cycle, params, gate_softness=gate_softness), carry,
                        cycles)


def position_gains(params: EkfParams, initial_state: chex.Array,
                   cycles: schema.Cycles, initial_std: chex.Array | None = None) -> chex.Array:
    """``[N]`` :attr:`EkfOutputs.position_gain` of the EKF over one vehicle's cycles from
    ``initial_state`` ``[4]`` (:func:`init_carry`; ``initial_std`` ``[4]``, m, m, m/s,
    rad: the start's std, default the fitted one), without a gradient: the learned
    filter's gain ceiling (:func:`jaxfuse.filter.run`'s ``gain_ceiling``)."""
    carry = init_carry(params, initial_state)
    if initial_std is not None:
        carry = carry._replace(covariance=jnp.diag(jnp.square(initial_std)))
    _, out = run(params, carry, cycles)
    return jax.lax.stop_gradient(out.position_gain)


FORMAT = "jaxfuse.ekf_params/6"
ADAPTIVE_FIELDS = ("adaptive_noise", "log_adaptive_epochs", "log_adaptive_prior",
                   "log_adaptive_floor")
# Older records load with defaults for the fields they lack: version 5 lacked the speed
# scale switch (on, as tuned: it fits no noise, README); version 4 also the
# standstill switch (on, as tuned: a record fitted without it scored better with it on the
# city drives, README); version 3 also the gyro bias switch (off: as it was fitted);
# version 2 also the adaptive noise fields (the tuned EKF's defaults,
# :func:`tuned_initial_params`: adaptation on).
LEGACY_FORMATS = {"jaxfuse.ekf_params/5": ("speed_scale",),
                  "jaxfuse.ekf_params/4": ("speed_scale", "standstill_hold"),
                  "jaxfuse.ekf_params/3": ("speed_scale", "standstill_hold", "yaw_rate_bias"),
                  "jaxfuse.ekf_params/2": ("speed_scale", "standstill_hold", "yaw_rate_bias",
                                           *ADAPTIVE_FIELDS)}


def _legacy_defaults(fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    defaults = tuned_initial_params()._replace(yaw_rate_bias=jnp.zeros((), jnp.float32))
    return {k: np.asarray(getattr(defaults, k)) for k in fields}


def save_params(params: EkfParams, path: str | os.PathLike, metadata: dict | None = None) -> None:
    """Write params (and optional metadata) as JSON, atomically, with a digest of the
    params (:func:`jaxfuse.integrity.write_json_record`)."""
    arrays = {k: np.asarray(v, np.float32) for k, v in params._asdict().items()}
    integrity.write_json_record(path, FORMAT, arrays, metadata or {})


def load_params(path: str | os.PathLike) -> EkfParams:
    """Read params written by :func:`save_params`.

    A record of one of :data:`LEGACY_FORMATS` gets defaults for the fields it lacks.

    Raises:
      jaxfuse.integrity.DamagedFileError: the file is truncated, not JSON, of another
        format or version, misses a field, or its digest does not match (refit it).
      FileNotFoundError: no file.
    """
    try:
        arrays = integrity.read_json_record(path, FORMAT)
    except integrity.DamagedFileError as error:
        for legacy_format, lacking in LEGACY_FORMATS.items():
            try:
                arrays = {**_legacy_defaults(lacking),
                          **integrity.read_json_record(path, legacy_format)}
                break
            except integrity.DamagedFileError as legacy_error:
                # A legacy record that is itself damaged says so; anything else: the first.
                if "expected format" not in str(legacy_error):
                    raise legacy_error from None
        else:
            raise error from None
    missing = [k for k in EkfParams._fields if k not in arrays]
    if missing:
        raise integrity.DamagedFileError(path, f"missing params {missing}")
    try:
        params = EkfParams(**{k: jnp.asarray(arrays[k], jnp.float32) for k in EkfParams._fields})
    except (TypeError, ValueError) as e:
        raise integrity.DamagedFileError(path, f"unreadable params ({e})") from e
    expected = jax.tree.map(jnp.shape, paper_params())
    if jax.tree.map(jnp.shape, params) != expected:
        raise integrity.DamagedFileError(path, "params of the wrong shapes")
    return params


def paper_method() -> Method:
    """The paper's EKF as a :class:`jaxfuse.baselines.Method`: no gate, no latency
    compensation (its params' switches are off)."""
    return Method("EKF (paper)", paper_params(), init_carry, run)


def tuned_method(params: EkfParams) -> Method:
    """The tuned EKF (fitted ``params``: hard gate with the geometry gate, latency
    compensated from each epoch's ``latency``) as a :class:`jaxfuse.baselines.Method`."""
    return Method("EKF (tuned)", params, init_carry, run)
