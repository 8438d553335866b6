"""The paper's losses against hand-computed values."""

import jax.numpy as jnp
import numpy as np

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


def test_gain_validity_loss_hand_computed():
    gain = jnp.array([[0.9, 0.9, 0.5, 0.2], [0.3, 0.3, 0.3, 0.3]])
    labels = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]])  # position ok, speed bad, heading ok
    measured = jnp.array([[True, True, True, True], [False, False, True, False]])
    loss = losses.gain_validity_loss(gain, labels, measured)
    expected = -(2 * np.log(0.9) + np.log(0.5) + np.log(0.2))
    np.testing.assert_allclose(loss, [expected, -np.log(0.7)], rtol=1e-5)


def test_gain_validity_loss_weighs_each_component():
    gain = jnp.array([[0.9, 0.9, 0.5, 0.2]])
    labels = jnp.array([[1.0, 0.0, 1.0]])
    measured = jnp.ones((1, 4), bool)
    weights = jnp.array([0.3, 0.3, 0.03, 0.0])
    loss = losses.gain_validity_loss(gain, labels, measured, weights)
    expected = -(0.3 * 2 * np.log(0.9) + 0.03 * np.log(0.5))
    np.testing.assert_allclose(loss, [expected], rtol=1e-5)
