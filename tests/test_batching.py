"""The one shuffling scheme: epoch orders and minibatches are pure functions of their key."""

import numpy as np

from jaxfuse import batching


def test_epoch_order_is_a_fresh_permutation_per_epoch_and_stream():
    order = batching.epoch_order(0, 0, 0, 50)
    np.testing.assert_array_equal(np.sort(order), np.arange(50))
    np.testing.assert_array_equal(order, batching.epoch_order(0, 0, 0, 50))
    for other in ((0, 0, 1), (0, 1, 0), (1, 0, 0)):
        assert not np.array_equal(order, batching.epoch_order(*other, 50))


def test_minibatches_cover_each_epoch_once_and_drop_the_partial_batch():
    # 10 rows in batches of 3: three batches an epoch, row order[9] left out.
    batches = [batching.minibatch(7, 2, b, 10, 3) for b in range(6)]
    for epoch in range(2):
        rows = np.concatenate(batches[3 * epoch : 3 * epoch + 3])
        np.testing.assert_array_equal(rows, batching.epoch_order(7, 2, epoch, 10)[:9])
    assert not np.array_equal(np.concatenate(batches[:3]), np.concatenate(batches[3:]))
    # Resuming at any batch draws the same rows.
    np.testing.assert_array_equal(batching.minibatch(7, 2, 4, 10, 3), batches[4])


def test_a_batch_larger_than_the_rows_takes_every_row():
    rows = batching.minibatch(0, 0, 3, 5, 8)
    np.testing.assert_array_equal(np.sort(rows), np.arange(5))
    np.testing.assert_array_equal(rows, batching.epoch_order(0, 0, 3, 5))
