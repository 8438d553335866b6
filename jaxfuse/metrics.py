"""The metrics of every table: one set of functions, used by baselines and evaluation.

Which estimate is scored at each frame
--------------------------------------
A method returns, per cycle, R predicted states and one updated state. Frame k of cycle n
is scored with ``predicted[n, k]`` for k < R - 1 and with ``updated[n]`` at the cycle's
last frame, the epoch's own step (the estimate a consumer has once the epoch is fused):
see :func:`frame_estimates`. All errors are over all frames of all segments whose truth
is finite (a log's reference dropouts are not scored).

Errors
------
* position: horizontal Euclidean error (m); RMSE, median, 95th percentile and maximum;
* speed: |v_est - v_true| (m/s), RMSE;
* heading: wrapped to [-pi, pi) (rad), RMSE; ``None`` for a method without heading;
* longitudinal and lateral: the position error in the truth's heading frame (along and
  left of the true heading), RMSE.

Per environment, the same RMSEs over the frames whose epoch carries that
:class:`jaxfuse.schema.Environment` label (epoch labels repeated over the cycle's R
frames). Reductions run in float64 numpy on the host.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import numpy as np

from jaxfuse import schema


class Metrics(NamedTuple):
    """Scalar metrics of one method on one data set (``None`` where not applicable).

    Attributes:
      position_rmse, speed_rmse, heading_rmse: RMSE (m, m/s, rad).
      position_median, position_p95, position_max: position error statistics (m).
      longitudinal_rmse, lateral_rmse: RMSE in the truth's heading frame (m).
      num_frames: frames scored.
      per_environment: ``{environment name: Metrics}`` for each label present (their own
        ``per_environment`` is empty).
    """

    position_rmse: float
    speed_rmse: float
    heading_rmse: float | None
    position_median: float
    position_p95: float
    position_max: float
    longitudinal_rmse: float
    lateral_rmse: float
    num_frames: int
    per_environment: dict


def frame_estimates(predicted: chex.Array, updated: chex.Array) -> np.ndarray:
    """The estimate scored at each frame: predictions, the update at each epoch's step.

    Args:
      predicted: ``[..., N, R, 4]``.
      updated: ``[..., N, 4]``.

    Returns:
      ``[..., N * R, 4]`` numpy.
    """
    predicted = np.asarray(predicted, np.float64).copy()
    predicted[..., -1, :] = np.asarray(updated, np.float64)
    *lead, n, r, d = predicted.shape
    return predicted.reshape(*lead, n * r, d)


def frame_errors(estimate: chex.Array, truth: chex.Array) -> dict[str, np.ndarray]:
    """Per-frame errors of ``estimate`` against ``truth`` (both ``[..., 4]``).

    Returns:
      ``{"position", "speed", "heading", "longitudinal", "lateral"}``, each ``[...]``
      (heading wrapped to [-pi, pi); position non-negative; the others signed).
    """
    estimate = np.asarray(estimate, np.float64)
    truth = np.asarray(truth, np.float64)
    dx, dy = estimate[..., 0] - truth[..., 0], estimate[..., 1] - truth[..., 1]
    cos, sin = np.cos(truth[..., 3]), np.sin(truth[..., 3])
    heading = (estimate[..., 3] - truth[..., 3] + np.pi) % (2 * np.pi) - np.pi
    return {
        "position": np.hypot(dx, dy),
        "speed": estimate[..., 2] - truth[..., 2],
        "heading": heading,
        "longitudinal": cos * dx + sin * dy,
        "lateral": -sin * dx + cos * dy,
    }


def frame_environment(environment: chex.Array, r: int) -> np.ndarray:
    """Epoch labels ``[..., N]`` repeated to frames ``[..., N * R]``."""
    return np.repeat(np.asarray(environment), r, axis=-1)


def _rmse(error: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(error))))


def _summary(errors: dict[str, np.ndarray], has_heading: bool, per_environment: dict):
    position = errors["position"]
    if position.size == 0:
        raise ValueError("truth: expected at least one frame with a finite truth to score, "
                         "got none")
    return Metrics(
        position_rmse=_rmse(position),
        speed_rmse=_rmse(errors["speed"]),
        heading_rmse=_rmse(errors["heading"]) if has_heading else None,
        position_median=float(np.median(position)),
        position_p95=float(np.percentile(position, 95)),
        position_max=float(np.max(position)),
        longitudinal_rmse=_rmse(errors["longitudinal"]),
        lateral_rmse=_rmse(errors["lateral"]),
        num_frames=int(position.size),
        per_environment=per_environment,
    )


def compute_metrics(estimates, drive: schema.Drive, has_heading: bool = True) -> Metrics:
    """All metrics of one method on a (batched) drive.

    Args:
      estimates: anything with ``predicted [..., N, R, 4]`` and ``updated [..., N, 4]``
        (:class:`jaxfuse.schema.Estimates`, the filter's or a baseline's outputs).
      drive: the same drive with its truth ``[..., T, 4]`` and environment ``[..., N]``.
      has_heading: False for a method that estimates no heading (Agrobot): its heading
        RMSE is ``None``.

    Returns:
      :class:`Metrics`.
    """
    r = np.shape(estimates.predicted)[-2]
    estimate = frame_estimates(estimates.predicted, estimates.updated)
    errors = frame_errors(estimate, drive.truth)
    environment = frame_environment(drive.environment, r)
    # Frames where the reference has a dropout (a log's truth gaps) are not scored.
    scored = np.isfinite(np.asarray(drive.truth, np.float64)).all(axis=-1)
    per_environment = {}
    for env in schema.Environment:
        where = (environment == env) & scored
        if where.any():
            sub = {k: v[where] for k, v in errors.items()}
            per_environment[env.name.lower()] = _summary(sub, has_heading, {})
    flat = {k: v[scored] for k, v in errors.items()}
    return _summary(flat, has_heading, per_environment)
