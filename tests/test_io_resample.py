"""The readers' shared time alignment: gap rounding and the latency estimator."""

import numpy as np
import pytest

from jaxfuse.io.resample import (
    CYCLE_FACTOR_LIMIT,
    GAP_TOLERANCE,
    estimate_latency,
    fix_rms,
    gap_periods,
    make_grid,
    model_cycle,
    thin_fixes,
    truth_gaps,
)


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


@pytest.mark.parametrize("rate_hz, expected", [
    (1.0, (1, 5)), (2.5, (1, 2)), (5.0, (1, 1)), (10.0, (2, 1)), (20.0, (4, 1)),  # exact
    (2.0, (1, 2)), (4.0, (1, 1)), (8.0, (2, 1)), (6.0, (1, 1)), (12.0, (2, 1)),
])
def test_model_cycle_is_exact_for_whole_ratios_and_near_for_others(rate_hz, expected):
    assert model_cycle(1.0 / rate_hz, 0.2) == expected


def test_model_cycle_is_always_within_the_limit_of_the_models():
    for rate_hz in np.geomspace(0.2, 50.0, 400):
        k, m = model_cycle(1.0 / rate_hz, 0.2)
        factor = k / m / rate_hz / 0.2
        assert 1.0 / CYCLE_FACTOR_LIMIT - 1e-9 <= factor <= CYCLE_FACTOR_LIMIT + 1e-9, rate_hz


def test_thin_fixes_keeps_every_kth_and_restarts_after_an_outage():
    times = np.concatenate([np.arange(10) * 0.125, 2.0 + np.arange(6) * 0.125])
    kept = thin_fixes(times, 2, 0.125)
    np.testing.assert_array_equal(kept, [0, 2, 4, 6, 8, 10, 12, 14])
    np.testing.assert_array_equal(thin_fixes(times, 1, 0.125), np.arange(times.size))


def test_truth_gaps_are_the_dropouts_of_the_reference_and_beyond_its_span():
    t = np.concatenate([np.arange(0.0, 1.0, 0.01), np.arange(3.0, 4.0, 0.01)])  # 2 s out
    times = np.array([-0.5, 0.0, 0.505, 0.99, 1.0, 2.0, 2.999, 3.0, 3.5, 3.99, 4.05, 9.0])
    np.testing.assert_array_equal(
        truth_gaps(times, t),
        [True, False, False, False, True, True, True, False, False, False, False, True])
