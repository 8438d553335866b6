"""The paper's losses (Section III): ``eq:loss_rel``, ``eq:loss_aux``, ``eq:loss_abs`` and
``eq:total_loss``, with the validity labels the auxiliary loss is supervised on.

All functions take one segment (no batch axis); :func:`total_loss` is vmapped over a
batch by the training code, which averages over segments. Within a segment the terms are
summed over frames as ``eq:total_loss`` writes them.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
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
    gain: chex.Array  # sum_n of gain_supervision_loss (not in the paper's loss; below 0
    # where one-step targets fall outside [0, 1])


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


def gain_validity_targets(labels: chex.Array) -> chex.Array:
    """Validity labels ``[N, 3]`` (position, speed, heading) as targets of the four gains
    ``[N, 4]`` (x and y share the position's)."""
    return jnp.stack([labels[:, 0], labels[:, 0], labels[:, 1], labels[:, 2]], axis=-1)


def one_step_position_gain(x_pred: chex.Array, reference: chex.Array, z: chex.Array,
                           truth: chex.Array, scale: float) -> tuple[chex.Array, chex.Array]:
    """The position gain that would have put each update nearest the truth, and its weight.

    With r = z - reference (the fix against the prediction at its measurement time, as the
    update uses it) and d = truth - x_pred, the update x_pred + w r misses the truth by
    |d - w r|, least at w* = d . r / |r|^2. That miss grows as |r|^2 (w - w*)^2, so each
    epoch is weighted by min(|r|^2 / scale^2, 1): a cross entropy against w* with these
    weights is least where w is the weighted mean of w* over alike inputs, which is the
    least-squares gain for one step. w* is not clipped to [0, 1]: where d is mostly noise,
    as for the large innovations of a canyon, half the w* fall below 0, and clipping them
    would raise that mean to a large gain where the least-squares one is near 0. With a
    target outside [0, 1] the cross entropy's gradient in the logit is still
    weight (w - w*), whose w* part is at most |d| |r| / scale^2 below the scale and
    |d| / |r| above it (w is clipped to [1e-6, 1 - 1e-6]).

    Args:
      x_pred, reference, z, truth: ``[N, 4]`` the prediction at each epoch, the
        prediction at its fix's measurement time, the z the update used (NaN: not
        measured) and the true state at the epoch.
      scale: m, the innovation at and above which an epoch has full weight.

    Returns:
      (w* ``[N]``, weight ``[N]`` in [0, 1]), without gradient; both 0 where the
      position was not measured.
    """
    r = z[:, :2] - reference[:, :2]
    measured = jnp.all(jnp.isfinite(r), axis=-1)
    r = jnp.where(measured[:, None], r, 0.0)
    squared = jnp.sum(r**2, axis=-1)
    d = truth[:, :2] - x_pred[:, :2]
    target = jnp.sum(d * r, axis=-1) / jnp.maximum(squared, 1e-12)
    weight = jnp.minimum(squared / scale**2, 1.0)
    return jax.lax.stop_gradient((jnp.where(measured, target, 0.0),
                                  jnp.where(measured, weight, 0.0)))


def gain_supervision_loss(gain: chex.Array, target: chex.Array,
                          weight: chex.Array) -> chex.Array:
    """Weighted cross entropy of the gains w = sigmoid(o) against targets.

    Not in the paper. On our simulator the end-to-end loss alone drives every gain to
    one constant near zero early in training (5 s from the truth, dead reckoning beats
    all but perfect fixes, and one accepted garbage fix costs as much as hundreds of good
    ones), after which the saturated sigmoid no longer learns: the cross entropy's
    gradient in o is w - target, undamped by the sigmoid. Its targets
    (``config.loss.gain_target``): the paper's validity labels for every component, or
    for the position :func:`one_step_position_gain`.

    Args:
      gain: ``[N, 4]``; target: ``[N, 4]``; weight: ``[N, 4]`` (0 where a component was
        not measured) or broadcastable.

    Returns:
      ``[N]`` the weighted sum over components.
    """
    w = jnp.clip(gain, 1e-6, 1.0 - 1e-6)
    ce = -(target * jnp.log(w) + (1.0 - target) * jnp.log1p(-w))
    weight = jnp.broadcast_to(jnp.asarray(weight, jnp.float32), ce.shape)
    # Masked, not only weighted: an unmeasured component's gain must not reach the sum.
    return jnp.sum(jnp.where(weight > 0, weight * ce, 0.0), axis=-1)


GAIN_TARGETS = ("validity", "one_step")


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
      gain: ``[N, 4]`` the filter's gains, for :func:`gain_supervision_loss` (None: 0).
      start_state: ``[4]`` the state the filter started from, if not the truth
        ``drive.initial_state`` (training starts it off the truth).
      measurement: ``[N, 4]`` the z each update used (the filter's output; NaN where
        nothing was measured), on which the gains are supervised; default: the fixes, on
        usable epochs.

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
    g = jnp.zeros(()) if gain is None else _gain_term(
        gain, measurement, outputs_predicted, cycle_start, drive, truth_at_fixes,
        truth_at_epochs, config)
    relative, validity, absolute = d.sum(), e.sum(), f.sum()
    total = (
        config.relative_weight * relative
        + config.validity_weight * validity
        + config.absolute_weight * absolute
        + g
    )
    return LossTerms(total, relative, validity, absolute, g)


def _gain_term(gain, measurement, outputs_predicted, cycle_start, drive, truth_at_fixes,
               truth_at_epochs, config) -> chex.Array:
    """The gain supervision of one segment, summed (see :func:`total_loss`)."""
    labels = validity_labels(measurement, truth_at_fixes, config.validity_thresholds)
    target = gain_validity_targets(labels)
    weight = jnp.where(jnp.isfinite(measurement), jnp.asarray(config.gain_weight, jnp.float32),
                       0.0)
    if config.gain_target == "one_step":
        num_cycles, r, _ = outputs_predicted.shape
        reference = schema.state_at_fix(cycle_start, outputs_predicted,
                                        drive.frames.dt.reshape(num_cycles, r),
                                        drive.gnss.latency)
        one_step, epoch_weight = one_step_position_gain(
            outputs_predicted[:, -1], reference, measurement, truth_at_epochs,
            config.one_step_scale)
        target = target.at[:, :2].set(one_step[:, None])
        weight = weight.at[:, :2].multiply(epoch_weight[:, None])
    elif config.gain_target != "validity":
        raise ValueError(f"loss.gain_target: expected one of {GAIN_TARGETS}, got "
                         f"{config.gain_target!r}")
    return gain_supervision_loss(gain, target, weight).sum()
