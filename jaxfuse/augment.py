"""Training-time randomisation of what the receiver reports (not in the paper).

A learned filter meets two things on drives it was not trained on that any finite
simulated or logged data set shows too rarely; training makes both common:

* **Absent quality fields.** Receivers differ in what they report: comma2k19's logged
  u-blox fix has no std, DOP, satellite count or solution type, a phone gives no DOP. A
  model trained only on a receiver that reports everything reads their absence as an
  unseen input and distrusts every fix. Each segment loses each field group (std,
  satellites, DOP, solution type) independently with ``mask_prob``, and all of them at
  once with ``all_absent_prob``, so every pattern of absent fields is in distribution
  (input-sensor dropout, as in arXiv 2407.15512).
* **Accuracy.** Receivers of one class still differ in how far off they are, and one
  that reports no std says nothing of it: comma2k19's logger is decimetres off, the
  simulator's loggers metres. Each segment's fix errors (against the truth when each fix
  was measured) are scaled by a log-uniform factor in ``error_scale``, one for the
  position and one for speed and heading, and its reported std with them, so the
  network learns a receiver's accuracy from its innovations rather than from its class.
* **Conventions.** Receivers that do report a field report it their own way: std as 1
  sigma, CEP or a 95 % figure, and more or less optimistic; HDOP, PDOP or GDOP;
  satellites of one constellation or of four. Each segment scales its std, DOP and
  satellite count by log-uniform factors in ``std_scale``, ``dop_scale`` and
  ``satellites_scale``, so no single convention is the one the model knows.
* **Wild fixes with good flags.** Real receivers now and then emit a fix hundreds of
  metres or kilometres off that is flagged RTK fixed with a 2 cm std. Epochs are moved
  by a log-uniform distance in ``outlier_range_m`` with probability ``outlier_prob``, and
  a share ``outlier_good_flags`` of them claim the best flags (RTK fixed, cm std, many
  satellites, low DOP, where the segment reports those fields). Their validity labels
  follow from the truth, so the losses teach the gain to refuse them.

* **Starts off the truth.** A filter that has run for a while is never exactly at the
  truth, but every training segment begins there; over 5 s, dead reckoning from the
  truth beats all but perfect fixes, which teaches gains that trust no receiver. Each
  segment's filter starts ``initial_error_std`` (x, y, v, psi) away from the truth, so
  the first epochs already reward using the fixes, and is told its start is
  ``perturbed_start_age_s`` old. The losses still compare with the truth.
* **Starts known to be exact.** A share ``exact_start_prob`` starts at the truth with
  an unaided clock of 0, as the evaluations start every filter (the tuned EKF is told
  so by its 0.1 m initial std), so the clock's 0 means a start that is known, and a
  filter given one can trust it over the first noisy fixes as the EKF does.
* **Starts after an outage.** A filter leaving a tunnel has dead-reckoned for minutes
  and may be tens of metres and a few degrees off; the first fixes that re-acquire are
  right and must be taken, although in open sky an innovation that size marks a wild
  fix. Training segments are 5 and 20 s of mostly good sky, so they never show it. A
  share ``outage_start_prob`` of the segments starts as after an outage of log-uniform
  length in ``outage_start_s``: the filter's clock of unaided time
  (:func:`jaxfuse.filter.unaided_clock`) starts at that length, and its start error
  grows with it by ``outage_error_rate`` per second.

Everything is a pure function of the batch and a key (the train step's, a function of
the step), so a resumed run sees the same augmented batches.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import ml_collections

from jaxfuse import physics, schema

# Flags a receiver claiming its best solution reports (RTK fixed, dual-antenna class).
_GOOD_POSITION_STD = 0.02  # m
_GOOD_SATELLITES = 20.0
_GOOD_DOP = 0.8


def mask_quality(gnss: schema.GnssEpochs, key: chex.PRNGKey, mask_prob: float,
                 all_absent_prob: float) -> schema.GnssEpochs:
    """Remove quality fields per segment, as a receiver that does not report them would.

    Args:
      gnss: a batch of segments' epochs, ``[B, N, ...]``.
      key: PRNG key.
      mask_prob: probability that a segment loses each of std, satellites, DOP and
        solution type (independently).
      all_absent_prob: probability that a segment loses all four.

    Returns:
      The epochs with absent fields NaN (solution type UNKNOWN), as the schema says.
    """
    batch = gnss.available.shape[0]
    field_key, all_key = jax.random.split(key)
    absent = jax.random.uniform(field_key, (batch, 4)) < mask_prob
    absent = absent | (jax.random.uniform(all_key, (batch, 1)) < all_absent_prob)
    return gnss._replace(
        std=jnp.where(absent[:, 0, None, None], jnp.nan, gnss.std),
        num_satellites=jnp.where(absent[:, 1, None], jnp.nan, gnss.num_satellites),
        dop=jnp.where(absent[:, 2, None], jnp.nan, gnss.dop),
        solution_type=jnp.where(
            absent[:, 3, None], int(schema.SolutionType.UNKNOWN), gnss.solution_type
        ),
    )


def scale_fix_errors(gnss: schema.GnssEpochs, truth_at_fixes: chex.Array, key: chex.PRNGKey,
                     error_scale: tuple[float, float]) -> schema.GnssEpochs:
    """Scale each segment's fix errors and reported std by log-uniform factors.

    Args:
      gnss: epochs ``[B, N, ...]``.
      truth_at_fixes: ``[B, N, 4]`` the true state when each fix was measured
        (:func:`jaxfuse.schema.fix_truth`).
      key: PRNG key.
      error_scale: (low, high) factor range; one factor per segment for x and y, one for
        speed and heading.

    Fixes without geometry by their own flags (stale, dead-reckoned) are left as they are:
    no filter uses them, and their size is what marks them.
    """
    batch = gnss.available.shape[0]
    lo, hi = jnp.log(jnp.asarray(error_scale, jnp.float32))
    factor = jnp.exp(lo + (hi - lo) * jax.random.uniform(key, (batch, 2)))
    factor = jnp.concatenate([factor[:, :1], factor[:, :1], factor[:, 1:], factor[:, 1:]], -1)
    measured = schema.has_geometry(gnss)[..., None]
    factor = jnp.where(measured, factor[:, None, :], 1.0)
    error = physics.innovation(gnss.z, truth_at_fixes)
    scaled = physics.wrap_heading(truth_at_fixes + factor * error)
    return gnss._replace(z=jnp.where(measured, scaled, gnss.z), std=gnss.std * factor)


def rescale_conventions(gnss: schema.GnssEpochs, key: chex.PRNGKey,
                        std_scale: tuple[float, float], dop_scale: tuple[float, float],
                        satellites_scale: tuple[float, float]) -> schema.GnssEpochs:
    """Scale each segment's reported std, DOP and satellite count by one log-uniform
    factor each (ranges (low, high)); absent fields stay absent, and a DOP of 99.99 (no
    geometry) stays at least 99, and a satellite count on either side of the 4 a fix
    needs stays on its side.

    Args:
      gnss: epochs ``[B, N, ...]``.
      key: PRNG key.
      std_scale, dop_scale, satellites_scale: factor ranges.
    """
    batch = gnss.available.shape[0]
    ranges = jnp.log(jnp.asarray([std_scale, dop_scale, satellites_scale], jnp.float32))
    u = jax.random.uniform(key, (batch, 3))
    factor = jnp.exp(ranges[:, 0] + (ranges[:, 1] - ranges[:, 0]) * u)
    no_geometry = gnss.dop >= schema.NO_GEOMETRY_DOP
    too_few = gnss.num_satellites < schema.MIN_FIX_SATELLITES
    scaled = jnp.maximum(jnp.round(gnss.num_satellites * factor[:, 2, None]),
                         schema.MIN_FIX_SATELLITES)
    return gnss._replace(
        std=gnss.std * factor[:, 0, None, None],
        dop=jnp.where(no_geometry, gnss.dop, gnss.dop * factor[:, 1, None]),
        num_satellites=jnp.where(too_few, gnss.num_satellites, scaled),
    )


def inject_outliers(gnss: schema.GnssEpochs, key: chex.PRNGKey, prob: float,
                    range_m: tuple[float, float], good_flags: float) -> schema.GnssEpochs:
    """Move random available fixes by a log-uniform distance in a random direction.

    Args:
      gnss: epochs ``[B, N, ...]``.
      key: PRNG key.
      prob: probability per available epoch.
      range_m: (smallest, largest) displacement, m.
      good_flags: share of the moved fixes that claim the receiver's best flags (fields
        the segment does not report stay absent).

    Returns:
      The epochs with the outliers in place.
    """
    u = jax.random.uniform(key, (*gnss.available.shape, 4))
    moved = gnss.available & (u[..., 0] < prob)
    lo, hi = jnp.log(jnp.asarray(range_m, jnp.float32))
    distance = jnp.where(moved, jnp.exp(lo + (hi - lo) * u[..., 1]), 0.0)
    direction = 2.0 * jnp.pi * u[..., 2]
    z = gnss.z.at[..., 0].add(distance * jnp.cos(direction))
    z = z.at[..., 1].add(distance * jnp.sin(direction))
    good = moved & (u[..., 3] < good_flags)

    def claim(value, best, flag=good):
        return jnp.where(flag & jnp.isfinite(value), best, value)

    std = gnss.std.at[..., :2].set(claim(gnss.std[..., :2], _GOOD_POSITION_STD, good[..., None]))
    reported_type = gnss.solution_type != int(schema.SolutionType.UNKNOWN)
    return gnss._replace(
        z=z,
        std=std,
        num_satellites=claim(gnss.num_satellites, _GOOD_SATELLITES),
        dop=claim(gnss.dop, _GOOD_DOP),
        solution_type=jnp.where(good & reported_type, int(schema.SolutionType.RTK_FIXED),
                                gnss.solution_type),
    )


class Starts(NamedTuple):
    """Where each segment's filter starts.

    Attributes:
      state: ``[B, 4]`` the initial state estimates (m, m, m/s, rad).
      unaided_s: ``[B]`` how long each has been dead-reckoned (s; 0: just measured).
      yaw_rate_bias: ``[B]`` the gyro bias estimate it starts with (rad/s; 0: none yet).
      bias_age_s: ``[B]`` how long that estimate has learnt (s; 0: none yet).
    """

    state: chex.Array
    unaided_s: chex.Array
    yaw_rate_bias: chex.Array
    bias_age_s: chex.Array


def segment_gyro_bias(drive: schema.Drive) -> chex.Array:
    """``[...]`` rad/s: each segment's mean yaw-rate reading minus the true yaw rate, the
    constant a converged bias estimate holds (turn-on bias, and what scale and mounting
    add on this segment's turns)."""
    psi = jnp.concatenate([drive.initial_state[..., None, 3], drive.truth[..., 3]], axis=-1)
    true_rate = physics.wrap_angle(jnp.diff(psi, axis=-1)) / drive.frames.dt
    return jnp.mean(drive.frames.imu[..., schema.IMU_GZ] - true_rate, axis=-1)


def warm_gyro_biases(drive: schema.Drive, key: chex.PRNGKey, prob: float,
                     residual_std: float, age_s: tuple[float, float]
                     ) -> tuple[chex.Array, chex.Array]:
    """Starting bias estimates and their ages, ``[B]`` each: with probability ``prob`` a
    segment's filter has run long enough for its estimate to converge
    (:func:`segment_gyro_bias` plus a normal residual of ``residual_std`` rad/s, learnt
    for a log-uniform ``age_s`` seconds), otherwise it starts with none (0, 0 s)."""
    warm_key, residual_key, age_key = jax.random.split(key, 3)
    bias = segment_gyro_bias(drive)
    residual = residual_std * jax.random.normal(residual_key, bias.shape)
    lo, hi = jnp.log(jnp.asarray(age_s, jnp.float32))
    age = jnp.exp(lo + (hi - lo) * jax.random.uniform(age_key, bias.shape))
    warm = jax.random.uniform(warm_key, bias.shape) < prob
    return jnp.where(warm, bias + residual, 0.0), jnp.where(warm, age, 0.0)


def perturbed_starts(initial_state: chex.Array, key: chex.PRNGKey,
                     std: tuple[float, float, float, float],
                     outage_prob: float = 0.0,
                     outage_s: tuple[float, float] = (1.0, 1.0),
                     outage_error_rate: tuple[float, float, float, float] = (0.0,) * 4,
                     exact_prob: float = 0.0,
                     perturbed_age_s: float = 0.0,
                     ) -> Starts:
    """Filter starts for the true initial states ``[B, 4]``, of three kinds.

    * With probability ``outage_prob``, after an outage of log-uniform length in
      ``outage_s`` (s): that is its ``unaided_s``, and its error std is ``std`` plus
      ``outage_error_rate`` (per second) times that length.
    * With probability ``exact_prob``, at the truth with ``unaided_s`` 0: a start as
      certain as the tuned EKF's initial covariance (0.1 m) says its own is.
    * Otherwise off the truth by normal errors of ``std`` (m, m, m/s, rad), said to be
      ``perturbed_age_s`` old.

    Headings are wrapped."""
    noise_key, kind_key, length_key = jax.random.split(key, 3)
    batch = initial_state.shape[:-1]
    lo, hi = jnp.log(jnp.asarray(outage_s, jnp.float32))
    length = jnp.exp(lo + (hi - lo) * jax.random.uniform(length_key, batch))
    kind = jax.random.uniform(kind_key, batch)
    after_outage = kind < outage_prob
    exact = ~after_outage & (kind < outage_prob + exact_prob)
    unaided_s = jnp.where(after_outage, length, jnp.where(exact, 0.0, perturbed_age_s))
    scale = (jnp.asarray(std, jnp.float32)
             + jnp.asarray(outage_error_rate, jnp.float32)
             * jnp.where(after_outage, length, 0.0)[..., None])
    scale = jnp.where(exact[..., None], 0.0, scale)
    start = initial_state + jax.random.normal(noise_key, initial_state.shape) * scale
    start = start.at[..., 3].set(jnp.mod(start[..., 3] + jnp.pi, 2.0 * jnp.pi) - jnp.pi)
    return Starts(start, unaided_s, jnp.zeros(batch), jnp.zeros(batch))


def augment_batch(batch: schema.Drive, key: chex.PRNGKey,
                  config: ml_collections.ConfigDict) -> tuple[schema.Drive, Starts]:
    """The randomisations on a training batch ``[B, ...]`` (``config.augment``).

    Returns:
      (the batch with its receiver reports randomised, the filters' :class:`Starts`).
    """
    mask_key, convention_key, outlier_key, start_key, error_key, bias_key = jax.random.split(
        key, 6)
    gnss = scale_fix_errors(batch.gnss, schema.fix_truth(batch), error_key,
                            tuple(config.error_scale))
    gnss = rescale_conventions(gnss, convention_key, tuple(config.std_scale),
                               tuple(config.dop_scale), tuple(config.satellites_scale))
    gnss = mask_quality(gnss, mask_key, config.mask_prob, config.all_absent_prob)
    gnss = inject_outliers(gnss, outlier_key, config.outlier_prob,
                           tuple(config.outlier_range_m), config.outlier_good_flags)
    starts = perturbed_starts(batch.initial_state, start_key, tuple(config.initial_error_std),
                              config.outage_start_prob, tuple(config.outage_start_s),
                              tuple(config.outage_error_rate), config.exact_start_prob,
                              config.perturbed_start_age_s)
    bias, age = warm_gyro_biases(batch, bias_key, config.warm_bias_prob,
                                 config.warm_bias_residual, tuple(config.warm_bias_age_s))
    starts = starts._replace(yaw_rate_bias=bias, bias_age_s=age)
    return batch._replace(gnss=gnss), starts
