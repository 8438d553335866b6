"""The one shuffling scheme: which rows a minibatch holds, a pure function of its position.

Training (:mod:`jaxfuse.training`), the tuned EKF's fit (:mod:`jaxfuse.baselines.fit_ekf`)
and Agrobot's training (:mod:`jaxfuse.baselines.agrobot`) all draw their data order from
:func:`epoch_order`: each epoch is a fresh permutation keyed by ``(seed, stream, epoch)``,
so a run's data order needs no generator state, and a resumed run sees the rows an
uninterrupted one would. ``stream`` keeps orders that share a seed apart (training's
stage, or the split a fit alternates over).
"""

from __future__ import annotations

import numpy as np


def epoch_order(seed: int, stream: int, epoch: int, num_rows: int) -> np.ndarray:
    """The shuffled order of ``num_rows`` rows in epoch ``epoch`` of ``stream``.

    Returns:
      ``[num_rows]`` int: a permutation of ``0 .. num_rows - 1``, the same for the same
      arguments.
    """
    return np.random.default_rng([seed, stream, epoch]).permutation(num_rows)


def minibatch(seed: int, stream: int, batch: int, num_rows: int, batch_size: int) -> np.ndarray:
    """The rows of minibatch ``batch`` (counted from 0 across epochs) of ``stream``.

    Consecutive slices of each epoch's :func:`epoch_order`; an epoch's last partial batch
    is dropped, and a ``batch_size`` above ``num_rows`` takes every row.

    Returns:
      ``[min(batch_size, num_rows)]`` int row indices, without repeats.
    """
    size = min(batch_size, num_rows)
    epoch, position = divmod(batch, num_rows // size)
    return epoch_order(seed, stream, epoch, num_rows)[position * size : (position + 1) * size]
