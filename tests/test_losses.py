"""The paper's losses against hand-computed values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default
from jaxfuse import losses, schema


def test_validity_labels_thresholds_and_nan():
    truth = jnp.zeros((3, 4))
    z = jnp.array(
        [
            [0.6, 0.6, 0.4, 0.09],  # |p| = 0.85 < 1, 0.4 < 0.5, 0.09 < 0.1: all valid
            [0.8, 0.8, 0.6, -0.2],  # |p| = 1.13, 0.6, 0.2: none valid
            [np.nan, np.nan, 0.0, np.nan],  # unmeasured: invalid
        ]
    )
    labels = losses.validity_labels(z, truth, jnp.array([1.0, 0.5, 0.1]))
    np.testing.assert_array_equal(labels, [[1, 1, 1], [0, 0, 0], [0, 1, 0]])


def test_relative_loss_hand_computed():
    # One step: predicted increment [0.1, 0, 0.02, 0.001], truth increment [0.1, 0, 0, 0].
    start = jnp.zeros((1, 4))
    predicted = jnp.array([[0.1, 0.0, 0.02, 0.001]])
    truth = jnp.array([[0.1, 0.0, 0.0, 0.0]])
    d = losses.relative_loss(
        predicted, start, truth, jnp.zeros(4), jnp.array([1e3, 1e3, 1e3, 1e5]), 1.0
    )
    # Huber(e) = e^2 / 2 inside delta: 1e3 * 0.02^2 / 2 + 1e5 * 0.001^2 / 2 = 0.2 + 0.05.
    np.testing.assert_allclose(d, [0.25], rtol=1e-4)


def test_relative_loss_wraps_heading_increments():
    # Predicted and true heading both cross pi by the same small step: zero loss.
    start = jnp.array([[0.0, 0.0, 0.0, 3.14]])
    predicted = jnp.array([[0.0, 0.0, 0.0, -3.14]])
    d = losses.relative_loss(
        predicted, start, predicted, start[0], jnp.array([1.0, 1.0, 1.0, 1e5]), 1.0
    )
    np.testing.assert_allclose(d, [0.0], atol=1e-3)


def test_absolute_loss_hand_computed_with_huber_tail():
    updated = jnp.array([[3.0, 0.0, 0.5, 0.1]])
    # Huber(3) = delta (|e| - delta / 2) = 2.5; Huber(0.5) = 0.125; Huber(0.1) = 0.005.
    f = losses.absolute_loss(updated, jnp.zeros((1, 4)), jnp.array([1.0, 1.0, 1.0, 10.0]), 1.0)
    np.testing.assert_allclose(f, [2.5 + 0.125 + 0.05], rtol=1e-5)


def test_validity_loss_skips_missing_epochs():
    logits = jnp.zeros((2, 3))
    labels = jnp.ones((2, 3))
    e = losses.validity_loss(logits, labels, jnp.array([True, False]))
    np.testing.assert_allclose(e, [3 * np.log(2.0), 0.0], rtol=1e-6)


def test_total_loss_is_zero_for_a_perfect_filter_and_sums_terms():
    r, n = 2, 3
    truth = jnp.arange(n * r * 4, dtype=jnp.float32).reshape(n * r, 4) * 0.01
    gnss = schema.GnssEpochs(
        z=truth[r - 1 :: r],
        std=jnp.ones((n, 4)),
        num_satellites=jnp.full(n, 12.0),
        dop=jnp.ones(n),
        solution_type=jnp.ones(n, jnp.int32),
        available=jnp.array([True, True, False]),
        latency=jnp.zeros(n),
    )
    frames = schema.SensorFrames(jnp.zeros((n * r, 6)), jnp.zeros((n * r, 10)), jnp.ones(n * r))
    drive = schema.Drive(frames, gnss, truth, jnp.zeros(4) - 0.01, jnp.zeros(n, jnp.int32))
    config = default.get_loss_config()
    logits = jnp.full((n, 3), 30.0)  # confident "valid"; the labels are all valid
    terms = losses.total_loss(truth.reshape(n, r, 4), truth[r - 1 :: r], logits, drive, config)
    np.testing.assert_allclose(terms.relative, 0.0, atol=1e-3)
    np.testing.assert_allclose(terms.absolute, 0.0, atol=1e-6)
    np.testing.assert_allclose(terms.validity, 6 * np.log1p(np.exp(-30.0)), rtol=1e-3)
    np.testing.assert_allclose(
        terms.total, terms.relative + terms.validity + terms.absolute, rtol=1e-6
    )


def test_gain_supervision_loss_hand_computed():
    gain = jnp.array([[0.9, 0.9, 0.5, 0.2], [0.3, 0.3, 0.3, 0.3]])
    labels = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]])  # position ok, speed bad, heading ok
    measured = jnp.array([[True, True, True, True], [False, False, True, False]])
    loss = losses.gain_supervision_loss(gain, losses.gain_validity_targets(labels),
                                        measured.astype(jnp.float32))
    expected = -(2 * np.log(0.9) + np.log(0.5) + np.log(0.2))
    np.testing.assert_allclose(loss, [expected, -np.log(0.7)], rtol=1e-5)


def test_gain_supervision_loss_weighs_each_component():
    gain = jnp.array([[0.9, 0.9, 0.5, 0.2]])
    labels = jnp.array([[1.0, 0.0, 1.0]])
    weights = jnp.array([0.3, 0.3, 0.03, 0.0])
    loss = losses.gain_supervision_loss(gain, losses.gain_validity_targets(labels), weights)
    expected = -(0.3 * 2 * np.log(0.9) + 0.03 * np.log(0.5))
    np.testing.assert_allclose(loss, [expected], rtol=1e-5)


def test_one_step_position_gain_hand_computed():
    x_pred = jnp.zeros((4, 4))
    reference = jnp.zeros((4, 4)).at[1, 0].set(0.5)  # the prediction at the fix's time
    z = jnp.array([[2.0, 0.0, 0.0, 0.0],  # halfway to the truth: w* 0.5, |r| 2 m: weight 1
                   [1.0, 0.0, 0.0, 0.0],  # r = 0.5 m from the reference, on the truth: 1, 0.25
                   [-1.0, 0.0, 0.0, 0.0],  # away from the truth: below 0, not clipped
                   [np.nan, np.nan, 0.0, 0.0]])  # position not measured
    truth = jnp.array([[1.0, 0.0, 0, 0], [0.5, 0.0, 0, 0], [1.0, 0.0, 0, 0], [1.0, 0.0, 0, 0]])
    target, weight = losses.one_step_position_gain(x_pred, reference, z, truth, 1.0)
    np.testing.assert_allclose(target, [0.5, 1.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(weight, [1.0, 0.25, 1.0, 0.0], atol=1e-6)
    grad = jax.grad(lambda x: losses.one_step_position_gain(x, reference, z, truth, 1.0)[0].sum())
    np.testing.assert_array_equal(grad(x_pred), 0.0)  # a target: no gradient


def test_one_step_supervision_is_least_at_the_least_squares_gain():
    """Over many epochs alike to the network, the weighted cross entropy against w* is
    least at the one gain that minimises the updates' squared miss, also where the
    state's error is mostly noise and many w* fall below 0."""
    rng = np.random.default_rng(0)
    r = rng.normal(0.0, 2.0, (4000, 2))
    d = 0.2 * r + rng.normal(0.0, 1.0, (4000, 2))  # the state off by a share of r, plus noise
    x_pred = jnp.zeros((4000, 4))
    z = jnp.zeros((4000, 4)).at[:, :2].set(r)
    truth = jnp.zeros((4000, 4)).at[:, :2].set(d)
    target, weight = losses.one_step_position_gain(x_pred, x_pred, z, truth, 100.0)
    grid = np.linspace(0.01, 0.99, 99)
    ce = [float(losses.gain_supervision_loss(jnp.full((4000, 1), g), target[:, None],
                                             weight[:, None]).sum()) for g in grid]
    least_squares = np.sum(d * r) / np.sum(r * r)
    assert abs(grid[int(np.argmin(ce))] - least_squares) <= 0.006


def test_total_loss_refuses_an_unknown_gain_target():
    r, n = 2, 3
    truth = jnp.zeros((n * r, 4))
    gnss = schema.GnssEpochs(z=truth[r - 1 :: r], std=jnp.ones((n, 4)),
                             num_satellites=jnp.full(n, 12.0), dop=jnp.ones(n),
                             solution_type=jnp.ones(n, jnp.int32), available=jnp.ones(n, bool),
                             latency=jnp.zeros(n))
    frames = schema.SensorFrames(jnp.zeros((n * r, 6)), jnp.zeros((n * r, 10)), jnp.ones(n * r))
    drive = schema.Drive(frames, gnss, truth, jnp.zeros(4), jnp.zeros(n, jnp.int32))
    config = default.get_loss_config()
    config.gain_target = "labels"
    with pytest.raises(ValueError, match=r"loss\.gain_target"):
        losses.total_loss(truth.reshape(n, r, 4), truth[r - 1 :: r], jnp.zeros((n, 3)), drive,
                          config, gain=jnp.full((n, 4), 0.5))
