"""The paper's losses (Section III): ``eq:loss_rel``, ``eq:loss_aux``, ``eq:loss_abs`` and
``eq:total_loss``, with the validity labels the auxiliary loss is supervised on.

All functions take one segment (no batch axis); :func:`total_loss` is vmapped over a
batch by the training code, which averages over segments. Within a segment the terms are
summed over frames as ``eq:total_loss`` writes them.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp
import ml_collections
import optax

from jaxfuse import physics, schema


class LossTerms(NamedTuple):
    """Scalar terms of ``eq:total_loss`` for one segment, and our gain supervision."""

    total: chex.Array
    relative: chex.Array  # sum_k d_k
    validity: chex.Array  # sum_n e_n
    absolute: chex.Array  # sum_n f_n
    gain: chex.Array  # sum_n of gain_validity_loss, weighted (not in the paper's loss)


def _weighted_huber(error: chex.Array, weights: chex.Array, delta: float) -> chex.Array:
    """weights . H(error) per row: ``[..., 4]`` -> ``[...]``."""
    return jnp.sum(jnp.asarray(weights) * optax.huber_loss(error, delta=delta), axis=-1)


def relative_loss(
    predicted: chex.Array,
    start: chex.Array,
    truth: chex.Array,
    truth_start: chex.Array,
    alpha: chex.Array,
    delta: float,
) -> chex.Array:
    """``eq:loss_rel`` d_k for every prediction step.

    Args:
      predicted: ``[K, 4]`` predicted states in time order (each cycle's predictions
        follow the previous cycle's update).
      start: ``[K, 4]`` the state each prediction stepped from (the previous prediction,
        or the update before a cycle's first prediction).
      truth: ``[K, 4]`` true states at the same steps.
      truth_start: ``[4]`` the true state before the first step.
      alpha: ``[4]`` weights.
      delta: Huber delta.

    Returns:
      ``[K]`` d_k.
    """
    truth_before = jnp.concatenate([truth_start[None], truth[:-1]], axis=0)
    error = physics.state_difference(
        physics.state_difference(predicted, start), physics.state_difference(truth, truth_before)
    )
    return _weighted_huber(error, alpha, delta)


def validity_labels(z: chex.Array, truth: chex.Array, thresholds: chex.Array) -> chex.Array:
    """Ground-truth validity of each epoch's position, speed and heading.

    A component is valid when its error is below its threshold (the paper: 1 m horizontal
    position, 0.5 m/s, 0.1 rad); a NaN measurement is invalid.

    Args:
      z: ``[N, 4]`` GNSS measurements.
      truth: ``[N, 4]`` true states at the epochs.
      thresholds: ``[3]`` position (m), speed (m/s), heading (rad).

    Returns:
      ``[N, 3]`` float labels in {0, 1}.
    """
    error = physics.state_difference(z, truth)
    magnitudes = jnp.stack(
        [jnp.hypot(error[..., 0], error[..., 1]), jnp.abs(error[..., 2]), jnp.abs(error[..., 3])],
        axis=-1,
    )
    # NaN < threshold is False: an unmeasured component is labelled invalid.
    return (magnitudes < jnp.asarray(thresholds)).astype(jnp.float32)


def validity_loss(logits: chex.Array, labels: chex.Array, available: chex.Array) -> chex.Array:
    """``eq:loss_aux`` e_n: cross entropy of the three validity logits (each an independent
    valid / invalid class), zero on epochs with no message.

    Args:
      logits: ``[N, 3]``; labels: ``[N, 3]``; available: ``[N]`` bool.

    Returns:
      ``[N]`` e_n.
    """
    ce = optax.sigmoid_binary_cross_entropy(logits, labels).sum(axis=-1)
    return jnp.where(available, ce, 0.0)


def gain_validity_loss(gain: chex.Array, labels: chex.Array, measured: chex.Array,
                       weights: chex.Array | float = 1.0):
    """Cross entropy of the gain w against the validity of each measured component.

    Not in the paper. On our simulator the end-to-end loss alone drives every gain to
    one constant near zero early in training (5 s from the truth, dead reckoning beats
    all but perfect fixes, and one accepted garbage fix costs as much as hundreds of good
    ones), after which the saturated sigmoid no longer learns. Supervising w towards the
    paper's own validity labels keeps the gain input-dependent; its weights per
    component are ``config.loss.gain_weight`` (0 gives the paper's loss).

    Args:
      gain: ``[N, 4]`` w = sigmoid(o); labels: ``[N, 3]`` from :func:`validity_labels`
        of the measurements the update used (position, speed, heading); measured:
        ``[N, 4]`` bool, the components a measurement corrected; weights: ``[4]`` or a
        scalar, each component's weight.

    Returns:
      ``[N]`` the weighted sum over components, zero where nothing was measured.
    """
    target = jnp.stack([labels[:, 0], labels[:, 0], labels[:, 1], labels[:, 2]], axis=-1)
    w = jnp.clip(gain, 1e-6, 1.0 - 1e-6)
    ce = -(target * jnp.log(w) + (1.0 - target) * jnp.log1p(-w))
    return (jnp.where(measured, ce, 0.0) * jnp.asarray(weights, jnp.float32)).sum(axis=-1)


def absolute_loss(
    updated: chex.Array, truth: chex.Array, beta: chex.Array, delta: float
) -> chex.Array:
    """``eq:loss_abs`` f_n = beta . H(pi(X_upd_n, truth_n)): ``[N, 4]`` x2 -> ``[N]``."""
    return _weighted_huber(physics.state_difference(updated, truth), beta, delta)


def total_loss(
    outputs_predicted: chex.Array,
    outputs_updated: chex.Array,
    validity_logits: chex.Array,
    drive: schema.Drive,
    config: ml_collections.ConfigDict,
    gain: chex.Array | None = None,
    start_state: chex.Array | None = None,
    measurement: chex.Array | None = None,
) -> LossTerms:
    """``eq:total_loss`` l = sum_k d_k + sum_n e_n + sum_n f_n for one segment.

    The validity labels compare each fix with the truth when it was measured
    (:func:`jaxfuse.schema.fix_truth`): a fix 100 ms old at 25 m/s is 2.5 m behind the
    car and still a perfect fix. The absolute loss compares each update with the truth
    at its epoch.

    Args:
      outputs_predicted: ``[N, R, 4]`` the filter's predictions.
      outputs_updated: ``[N, 4]`` its updates.
      validity_logits: ``[N, 3]`` the classifier's logits.
      drive: the segment (one, unbatched) with its truth.
      config: ``config.loss``: alpha, beta, huber_delta, validity_thresholds and the
        weights of the three terms (1, 1, 1 in the paper) and of the gain supervision.
      gain: ``[N, 4]`` the filter's gains, for :func:`gain_validity_loss` (None: 0).
      start_state: ``[4]`` the state the filter started from, if not the truth
        ``drive.initial_state`` (training starts it off the truth).
      measurement: ``[N, 4]`` the z each update used (the filter's output; NaN where
        nothing was measured), whose validity the gains are supervised on; default: the
        fixes, on usable epochs.

    Returns:
      :class:`LossTerms`.
    """
    num_cycles, r, _ = outputs_predicted.shape
    predicted = outputs_predicted.reshape(num_cycles * r, schema.STATE_DIM)
    # Each cycle's first prediction steps from the previous update (or the start state).
    first = drive.initial_state if start_state is None else start_state
    cycle_start = jnp.concatenate([first[None], outputs_updated[:-1]], axis=0)
    start = jnp.concatenate([cycle_start[:, None], outputs_predicted[:, :-1]], axis=1)
    start = start.reshape(num_cycles * r, schema.STATE_DIM)

    d = relative_loss(
        predicted, start, drive.truth, drive.initial_state, config.alpha, config.huber_delta
    )
    truth_at_epochs = schema.epoch_truth(drive)
    truth_at_fixes = schema.fix_truth(drive)
    labels = validity_labels(drive.gnss.z, truth_at_fixes, config.validity_thresholds)
    # Fixes whose flags deny their geometry are skipped by the filter like missing epochs.
    usable = schema.usable(drive.gnss)
    e = validity_loss(validity_logits, labels, usable)
    f = absolute_loss(outputs_updated, truth_at_epochs, config.beta, config.huber_delta)
    if measurement is None:
        measurement = jnp.where(usable[:, None], drive.gnss.z, jnp.nan)
    g = jnp.zeros(()) if gain is None else gain_validity_loss(
        gain, validity_labels(measurement, truth_at_fixes, config.validity_thresholds),
        jnp.isfinite(measurement), config.gain_weight).sum()
    relative, validity, absolute = d.sum(), e.sum(), f.sum()
    total = (
        config.relative_weight * relative
        + config.validity_weight * validity
        + config.absolute_weight * absolute
        + g
    )
    return LossTerms(total, relative, validity, absolute, g)
