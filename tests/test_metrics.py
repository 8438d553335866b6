"""The metrics against hand-computed cases."""

import numpy as np
import pytest

from conftest import synthetic_drive
from jaxfuse import metrics, schema


def _estimates(predicted, updated):
    return schema.Estimates(np.asarray(predicted, np.float32), np.asarray(updated, np.float32))


def test_frame_estimates_use_the_update_at_each_epoch_step():
    predicted = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    updated = -np.ones((2, 4), np.float32)
    frames = metrics.frame_estimates(predicted, updated)
    assert frames.shape == (6, 4)
    np.testing.assert_array_equal(frames[[0, 1, 3, 4]], predicted[:, :2].reshape(4, 4))
    np.testing.assert_array_equal(frames[[2, 5]], updated)


def test_errors_wrap_heading_and_split_along_and_across_the_true_heading():
    truth = np.array([[0.0, 0.0, 5.0, np.pi / 2], [0.0, 0.0, 5.0, 3.1]])
    estimate = np.array([[1.0, 2.0, 4.0, -np.pi / 2 + 0.1], [3.0, 4.0, 6.0, -3.1]])
    err = metrics.frame_errors(estimate, truth)
    np.testing.assert_allclose(err["position"], [np.sqrt(5), 5.0])
    np.testing.assert_allclose(err["speed"], [-1.0, 1.0])
    # pi/2 -> -pi/2 + 0.1 is -pi + 0.1 wrapped; 3.1 -> -3.1 is 2 pi - 6.2 = 0.083.
    np.testing.assert_allclose(err["heading"], [-np.pi + 0.1, 2 * np.pi - 6.2], atol=1e-9)
    # Heading north: along-track is +y (2), left is -x (-1).
    np.testing.assert_allclose(err["longitudinal"][0], 2.0, atol=1e-12)
    np.testing.assert_allclose(err["lateral"][0], -1.0, atol=1e-12)


def test_rmse_over_all_frames_of_all_segments():
    drive = synthetic_drive(2, r=2, seed=0, batch=2)
    truth = np.zeros((2, 4, 4), np.float32)
    truth[..., 3] = 0.0
    drive = drive._replace(truth=truth, environment=np.array([[0, 3], [0, 0]], np.int32))
    predicted = np.zeros((2, 2, 2, 4), np.float32)
    updated = np.zeros((2, 2, 4), np.float32)
    predicted[0, 1, 0] = [3.0, 4.0, 2.0, 0.5]  # segment 0, frame 2 (tunnel epoch)
    updated[1, 0] = [0.0, 1.0, 0.0, -0.5]  # segment 1, frame 1
    m = metrics.compute_metrics(_estimates(predicted, updated), drive)
    np.testing.assert_allclose(m.position_rmse, np.sqrt((25 + 1) / 8))
    np.testing.assert_allclose(m.speed_rmse, np.sqrt(4 / 8))
    np.testing.assert_allclose(m.heading_rmse, np.sqrt(0.5 / 8))
    np.testing.assert_allclose(m.position_max, 5.0)
    np.testing.assert_allclose(m.position_median, 0.0)
    np.testing.assert_allclose(m.longitudinal_rmse, np.sqrt(9 / 8))
    np.testing.assert_allclose(m.lateral_rmse, np.sqrt(17 / 8))
    assert m.num_frames == 8
    assert set(m.per_environment) == {"open_sky", "tunnel"}
    tunnel = m.per_environment["tunnel"]  # frames 2, 3 of segment 0
    assert tunnel.num_frames == 2
    np.testing.assert_allclose(tunnel.position_rmse, np.sqrt(25 / 2))
    np.testing.assert_allclose(m.per_environment["open_sky"].position_rmse, np.sqrt(1 / 6))


def test_frames_where_the_truth_has_a_gap_are_not_scored():
    drive = synthetic_drive(3, seed=1)
    est = _estimates(drive.truth.reshape(3, 20, 4).copy(), drive.truth[19::20].copy())
    est.predicted[1, :5, 0] += 4.0  # 4 m off on frames 20 to 24
    truth = drive.truth.copy()
    truth[20:22] = np.nan  # a reference dropout over two of them
    m = metrics.compute_metrics(est, drive._replace(truth=truth))
    assert m.num_frames == 58 and m.per_environment["open_sky"].num_frames == 58
    np.testing.assert_allclose(m.position_rmse, np.sqrt(3 * 16 / 58), rtol=1e-5)
    with pytest.raises(ValueError, match="truth: expected at least one frame"):
        metrics.compute_metrics(est, drive._replace(truth=np.full_like(truth, np.nan)))


def test_method_without_heading_reports_none():
    drive = synthetic_drive(3, seed=1)
    est = _estimates(drive.truth.reshape(3, 20, 4), drive.truth[19::20])
    m = metrics.compute_metrics(est, drive, has_heading=False)
    assert m.heading_rmse is None and m.per_environment["open_sky"].heading_rmse is None
    assert m.position_rmse == pytest.approx(0.0, abs=1e-9)
