"""The readers' shared time alignment: gap rounding and the latency estimator."""

import numpy as np
import pytest

from jaxfuse.io.resample import GAP_TOLERANCE, estimate_latency, fix_rms, gap_periods, make_grid


def test_gap_periods_round_half_up_with_a_tolerance():
    gaps = np.array([0.49, 0.5 - 1e-12, 0.5, 1.0, 1.5 - 1e-12, 1.5, 1.5 + 1e-12, 1.49,
                     2.5 - 1e-12, 2.5 - 0.5 * GAP_TOLERANCE])
    np.testing.assert_array_equal(gap_periods(gaps * 0.2, 0.2), [0, 1, 1, 1, 2, 2, 2, 1, 3, 3])


@pytest.mark.parametrize("noise", [-1e-12, -1e-9, 0.0, 1e-9, 1e-12])
@pytest.mark.parametrize("t0", [0.0, 46408.5475])
@pytest.mark.parametrize("period", [None, 0.2])
def test_a_gap_of_one_and_a_half_periods_is_always_two_cycles(noise, t0, period):
    fix_times = t0 + np.array([0.0, 0.2, 0.4, 0.6, 0.9 + noise, 1.1, 1.3, 1.5])
    grid = make_grid(fix_times, t0 - 1.0, t0 + 2.0, rate_hz=100.0, period=period)
    assert grid.predictions_per_update == 20
    # Epochs 0..3 at the first fixes, one empty epoch in the gap, then the rest.
    np.testing.assert_array_equal(grid.fix_index, [0, 1, 2, 3, -1, 4, 5, 6, 7])
    dt = np.diff(np.concatenate([[grid.initial_time], grid.step_times]))
    np.testing.assert_allclose(dt[80:120], 0.0075, rtol=1e-5)  # 0.3 s over two cycles
    np.testing.assert_allclose(dt[:80], 0.01, rtol=1e-5)
    assert grid.epoch_times[5] == fix_times[5 - 1]


def test_latency_estimate_recovers_a_known_delay():
    t = np.arange(0.0, 30.0, 0.01)
    truth = np.column_stack([20 * np.cos(0.2 * t), 20 * np.sin(0.2 * t)])  # 4 m/s circle
    fix_t = np.arange(2.0, 28.0, 0.1)
    delay = 0.0837
    fixes = np.column_stack([20 * np.cos(0.2 * (fix_t - delay)),
                             20 * np.sin(0.2 * (fix_t - delay))])
    assert estimate_latency(fix_t, fixes, t, truth) == pytest.approx(delay, abs=0.003)
    rms = fix_rms(fix_t, fixes, t, truth, [0.0, delay])
    assert rms[0] == pytest.approx(4 * delay, rel=0.01) and rms[1] < 1e-3
    assert np.isnan(estimate_latency(fix_t + 100.0, fixes, t, truth))  # no overlap
