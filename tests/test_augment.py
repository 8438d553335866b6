"""Training-time randomisation of the receiver's reports (jaxfuse.augment)."""

import jax
import jax.numpy as jnp
import numpy as np

from configs import default
from conftest import synthetic_drive
from jaxfuse import augment, losses, physics, schema


def _batch(size=64, cycles=10):
    return jax.tree.map(jnp.asarray, synthetic_drive(cycles, seed=4, batch=size))


def test_masking_removes_whole_fields_per_segment_at_the_configured_rates():
    gnss = augment.mask_quality(_batch(512).gnss, jax.random.key(0), 0.25, 0.15)
    std_absent = np.isnan(np.asarray(gnss.std)).all(axis=(1, 2))
    sats_absent = np.isnan(np.asarray(gnss.num_satellites)).all(axis=1)
    type_absent = (np.asarray(gnss.solution_type) == int(schema.SolutionType.UNKNOWN)).all(1)
    # Per segment a field is either wholly absent or wholly as reported.
    assert np.all(np.isnan(np.asarray(gnss.std)).any(axis=(1, 2)) == std_absent)
    expected = 0.15 + 0.85 * 0.25  # all at once, or this one alone
    for absent in (std_absent, sats_absent, type_absent):
        assert abs(absent.mean() - expected) < 0.06
    everything = std_absent & sats_absent & type_absent & np.isnan(np.asarray(gnss.dop)).all(1)
    assert everything.mean() > 0.12  # the logger pattern is common


def test_outliers_are_far_and_claim_good_flags_where_reported():
    batch = _batch(256)
    gnss = augment.inject_outliers(batch.gnss, jax.random.key(1), 0.05, (20.0, 5000.0), 0.5)
    moved = np.hypot(*(np.asarray(gnss.z) - np.asarray(batch.gnss.z))[..., :2].transpose(2, 0, 1))
    hit = np.nan_to_num(moved) > 0
    assert 0.03 < hit.sum() / np.asarray(batch.gnss.available).sum() < 0.07
    assert moved[hit].min() >= 20.0 - 1e-3 and moved[hit].max() <= 5000.0 + 1e-2
    claimed = hit & (np.asarray(gnss.solution_type) == int(schema.SolutionType.RTK_FIXED))
    assert 0.35 < claimed.sum() / hit.sum() < 0.65
    np.testing.assert_allclose(np.asarray(gnss.std)[claimed][:, :2], 0.02)


def test_fix_errors_scale_per_segment_with_their_std_and_stale_fixes_stay():
    batch = _batch(256)
    dop = np.asarray(batch.gnss.dop).copy()
    dop[:, 3] = 99.99  # one fix per segment without geometry
    batch = batch._replace(gnss=batch.gnss._replace(dop=jnp.asarray(dop)))
    truth = schema.fix_truth(batch)
    gnss = augment.scale_fix_errors(batch.gnss, truth, jax.random.key(5), (0.4, 2.5))
    before = np.asarray(physics.state_difference(batch.gnss.z, truth))
    after = np.asarray(physics.state_difference(gnss.z, truth))
    measured = (np.isfinite(before[..., 0]) & (dop < 99))[..., None]
    before, after = np.where(measured, before, 0.0), np.where(measured, after, 0.0)
    per_segment = (after * before).sum(1) / (before**2).sum(1)  # [B, 4] least squares
    # One factor per segment (up to float32 rounding of positions hundreds of metres out):
    # x and y share it, speed and heading share another.
    np.testing.assert_allclose(after, per_segment[:, None] * before, atol=2e-4)
    np.testing.assert_allclose(per_segment[:, 0], per_segment[:, 1], rtol=1e-4)
    np.testing.assert_allclose(per_segment[:, 2], per_segment[:, 3], rtol=1e-3)
    assert per_segment.min() >= 0.4 - 1e-4 and per_segment.max() <= 2.5 + 1e-4
    assert np.corrcoef(np.log(per_segment[:, 0]), np.log(per_segment[:, 2]))[0, 1] < 0.3
    std_ratio = np.asarray(gnss.std / batch.gnss.std)[:, 0, 0]
    np.testing.assert_allclose(std_ratio, per_segment[:, 0], rtol=1e-4)
    # The stale fixes are as they were.
    np.testing.assert_array_equal(np.asarray(gnss.z)[:, 3], np.asarray(batch.gnss.z)[:, 3])


def test_starts_are_off_the_truth_by_the_configured_spread():
    initial = jnp.zeros((4000, 4))
    starts = augment.perturbed_starts(initial, jax.random.key(2), (2.0, 2.0, 0.3, 0.03))
    np.testing.assert_allclose(np.asarray(starts.state).std(0), [2.0, 2.0, 0.3, 0.03],
                               rtol=0.06)
    np.testing.assert_array_equal(starts.unaided_s, 0.0)


def test_starts_after_an_outage_are_as_old_and_as_far_off_as_configured():
    """A third of the starts have dead-reckoned 10 to 100 s, their error growing with it."""
    initial = jnp.zeros((20000, 4))
    rate = (0.3, 0.3, 0.0, 0.002)
    starts = augment.perturbed_starts(initial, jax.random.key(4), (2.0, 2.0, 0.3, 0.03),
                                      1 / 3, (10.0, 100.0), rate)
    age, state = np.asarray(starts.unaided_s), np.asarray(starts.state)
    after = age > 0
    assert abs(after.mean() - 1 / 3) < 0.02
    assert age[after].min() >= 10.0 - 1e-4 and age[after].max() <= 100.0 + 1e-3
    np.testing.assert_allclose(np.median(np.log(age[after])), np.log(np.sqrt(1000.0)),
                               atol=0.05)  # log-uniform: the median is the geometric mean
    normalised = state[after] / (np.array([2.0, 2.0, 0.3, 0.03]) + np.outer(age[after], rate))
    np.testing.assert_allclose(normalised.std(0), 1.0, rtol=0.06)
    np.testing.assert_allclose(state[~after].std(0), [2.0, 2.0, 0.3, 0.03], rtol=0.06)


def test_augmentation_is_a_function_of_the_key():
    config = default.get_augment_config()
    batch = _batch(8)
    a = augment.augment_batch(batch, jax.random.key(3), config)
    b = augment.augment_batch(batch, jax.random.key(3), config)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_validity_labels_compare_a_late_fix_with_the_truth_when_it_was_measured():
    """A perfect fix 100 ms old at ~8 m/s is 0.8 m behind the car at its epoch: valid."""
    drive = synthetic_drive(10, seed=5)
    late = drive._replace(gnss=drive.gnss._replace(
        latency=np.full(10, 0.1, np.float32), available=np.ones(10, bool)))
    at_fix = np.asarray(schema.fix_truth(late))
    late = late._replace(gnss=late.gnss._replace(z=at_fix.astype(np.float32)))
    thresholds = jnp.array([0.1, 0.05, 0.01])
    labels = losses.validity_labels(late.gnss.z, schema.fix_truth(late), thresholds)
    assert np.all(np.asarray(labels) == 1.0)
    behind = np.hypot(*(at_fix - schema.epoch_truth(late))[:, :2].T)
    np.testing.assert_allclose(behind, np.abs(schema.epoch_truth(late)[:, 2]) * 0.1, rtol=0.05)


def test_conventions_scale_each_segment_by_one_factor_and_keep_no_geometry():
    batch = _batch(128)
    gnss = batch.gnss._replace(dop=batch.gnss.dop.at[:, 3].set(99.99),
                               num_satellites=batch.gnss.num_satellites.at[:, 5].set(3.0))
    out = augment.rescale_conventions(gnss, jax.random.key(4), (0.5, 2.5), (1.0, 2.5),
                                      (0.5, 2.0))
    std_factor = np.asarray(out.std) / np.asarray(gnss.std)
    assert np.allclose(std_factor, std_factor[:, :1, :1])  # one factor per segment
    assert 0.5 <= std_factor.min() and std_factor.max() <= 2.5 and std_factor.std() > 0.2
    dop = np.asarray(out.dop)
    assert np.all(dop[:, 3] == np.float32(99.99))
    assert np.all((dop[:, 0] >= 1.2 - 1e-5) & (dop[:, 0] <= 1.2 * 2.5 + 1e-5))
    sats = np.asarray(out.num_satellites)
    assert np.all(sats == np.round(sats)) and np.all(sats[:, 5] == 3.0)
    assert np.all(np.delete(sats, 5, axis=1) >= 4)
    np.testing.assert_array_equal(schema.has_geometry(out), schema.has_geometry(gnss))


def test_exact_starts_are_at_the_truth_and_said_to_be_fresh():
    initial = jnp.zeros((20000, 4))
    starts = augment.perturbed_starts(initial, jax.random.key(5), (2.0, 2.0, 0.3, 0.03),
                                      0.25, (2.0, 180.0), (0.3, 0.3, 0.0, 0.0015),
                                      exact_prob=0.25, perturbed_age_s=7.0)
    age, state = np.asarray(starts.unaided_s), np.asarray(starts.state)
    exact = age == 0.0
    assert abs(exact.mean() - 0.25) < 0.02
    np.testing.assert_array_equal(state[exact], 0.0)
    perturbed = age == 7.0
    assert abs(perturbed.mean() - 0.5) < 0.02
    np.testing.assert_allclose(state[perturbed].std(0), [2.0, 2.0, 0.3, 0.03], rtol=0.06)
    assert age[~exact & ~perturbed].min() >= 2.0 - 1e-4


def test_warm_starts_hold_the_segments_gyro_bias_and_cold_ones_none():
    batch = _batch(256)
    psi = jnp.concatenate([batch.initial_state[:, None, 3], batch.truth[..., 3]], axis=1)
    true_rate = physics.wrap_angle(jnp.diff(psi, axis=1)) / batch.frames.dt
    bias = jnp.linspace(-0.01, 0.01, 256)
    imu = batch.frames.imu.at[..., schema.IMU_GZ].set(true_rate + bias[:, None])
    biased = batch._replace(frames=batch.frames._replace(imu=imu))
    np.testing.assert_allclose(augment.segment_gyro_bias(biased), bias, atol=1e-5)
    warm, age = (np.asarray(a) for a in augment.warm_gyro_biases(
        biased, jax.random.key(3), 0.5, 0.0005, (60.0, 900.0)))
    cold = warm == 0.0
    assert abs(cold.mean() - 0.5) < 0.1
    assert np.all(age[cold] == 0.0) and np.all((age[~cold] >= 60.0) & (age[~cold] <= 900.0))
    residual = warm[~cold] - np.asarray(bias)[~cold]
    assert 0.0003 < residual.std() < 0.0008
