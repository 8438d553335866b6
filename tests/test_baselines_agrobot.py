"""Agrobot: the TCN's shape and size, causal inputs, the KF once per window, training,
outages."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import synthetic_drive
from jaxfuse import schema
from jaxfuse.baselines import agrobot, run_method


@pytest.fixture(scope="module")
def params():
    return agrobot.init_params(jax.random.key(0))


@pytest.fixture(scope="module")
def jitted_run():
    return jax.jit(agrobot.run)


def _cycles(drive):
    return jax.tree.map(jnp.asarray, schema.drive_cycles(drive))


def test_tcn_has_the_codes_size_and_is_causal(params):
    assert sum(p.size for p in jax.tree.leaves(params)) == 79874  # "about 80k"
    window = jax.random.normal(jax.random.key(1), (agrobot.WINDOW, agrobot.NUM_CHANNELS))
    net = jax.jit(lambda w: agrobot.Tcn().apply(params, w))
    assert net(window).shape == (2,)
    # Only the last step is read, and it sees the whole window (receptive field > 100).
    grad = jax.grad(lambda w: net(w).sum())(window)
    assert np.abs(grad[0]).sum() > 0


def test_magnetometer_points_north_in_the_body_frame():
    np.testing.assert_allclose(agrobot.magnetometer(jnp.array(np.pi / 2)), [30.0, 0.0, 0.0],
                               atol=1e-5)  # heading north: field along +x (forward)
    np.testing.assert_allclose(agrobot.magnetometer(jnp.array(0.0)), [0.0, 30.0, 0.0],
                               atol=1e-5)  # heading east: north is to the left (+y)


def test_physics_scalar_of_a_pure_tone():
    # |a| = 1 + 0.1 sin(2 pi 5 t / 1 s) at 100 Hz: one bin of amplitude 0.05, doubled.
    t = np.arange(100) / 100.0
    accel = np.zeros((100, 3))
    accel[:, 2] = 1.0 + 0.1 * np.sin(2 * np.pi * 5 * t)
    np.testing.assert_allclose(agrobot.physics_scalar(jnp.asarray(accel)), 0.1 / 50, rtol=1e-4)


def test_streaming_windows_equal_the_batch_windows_and_heading_is_causal(params):
    drive = synthetic_drive(8, seed=3)
    windows = agrobot.drive_windows(drive)
    carry = agrobot.init_carry(params, jnp.asarray(drive.initial_state))
    cycles = _cycles(drive)
    step = jax.jit(agrobot.cycle)
    for n in range(8):
        carry, _ = step(params, carry, jax.tree.map(lambda a, n=n: a[n], cycles))
        np.testing.assert_allclose(agrobot.window_input(carry.history), windows[n], atol=1e-5)
    # Changing a later epoch's heading leaves earlier windows alone.
    z = drive.gnss.z.copy()
    z[5, 3] += 1.0
    changed = agrobot.drive_windows(drive._replace(gnss=drive.gnss._replace(z=z)))
    np.testing.assert_allclose(changed[:5], windows[:5], atol=1e-6)
    assert np.abs(changed[5] - windows[5]).max() > 0


def test_training_loss_falls_on_tiny_data():
    drives = [synthetic_drive(10, seed=s, batch=3) for s in (4, 5)]
    inputs, targets = agrobot.training_windows(drives, max_windows=200, seed=0)
    assert inputs.shape[1:] == (100, 10) and len(inputs) == 2 * 3 * 6  # n >= 4 are full
    speed = np.hypot(*targets.T)
    assert 5.0 < speed.mean() < 11.0  # the synthetic car drives at 6-10 m/s
    settings = agrobot.TrainSettings(steps=30, batch_size=16, learning_rate=3e-3)
    _, history = agrobot.train(inputs, targets, settings, log_every=10)
    assert history[-1][1] < 0.5 * history[0][1]


def test_filter_is_finite_through_a_tunnel_and_updates_once_per_window(params, jitted_run):
    drive = synthetic_drive(40, seed=6)
    available = drive.gnss.available.copy()
    available[5:30] = False  # 5 s without any message
    z = drive.gnss.z.copy()
    z[30:, 3] = np.nan  # then position and speed without heading
    drive = drive._replace(gnss=drive.gnss._replace(available=available, z=z))
    carry = agrobot.init_carry(params, jnp.asarray(drive.initial_state))
    final, out = jitted_run(params, carry, _cycles(drive))
    assert np.all(np.isfinite(out.predicted)) and np.all(np.isfinite(out.updated))
    assert np.all(np.isfinite(final.covariance))
    assert np.linalg.eigvalsh(np.asarray(final.covariance, np.float64)).min() > -1e-9
    # Without a message the update is the prediction; with one it moves towards z.
    np.testing.assert_allclose(out.updated[10], out.predicted[10, -1], atol=1e-5)
    assert np.abs(out.updated[35, :2] - out.predicted[35, -1, :2]).max() > 0


def test_params_round_trip_and_method_declares_no_heading(params, tmp_path):
    agrobot.save(params, str(tmp_path), {"note": "test"})
    loaded = agrobot.load(str(tmp_path))
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)
    method = agrobot.method(loaded)
    assert not method.has_heading
    est = run_method(method, synthetic_drive(6, seed=7, batch=2))
    assert est.predicted.shape == (2, 6, 20, 4) and np.all(np.isfinite(est.updated))


def test_damaged_weights_are_detected(params, tmp_path):
    from jaxfuse import integrity

    agrobot.save(params, tmp_path, {})
    path = tmp_path / agrobot.PARAMS_FILE
    data = path.read_bytes()
    path.write_bytes(data[:-100])  # truncated
    with pytest.raises(integrity.DamagedFileError, match=agrobot.PARAMS_FILE):
        agrobot.load(tmp_path)
    flipped = bytearray(data)
    flipped[-10] ^= 0xFF
    path.write_bytes(bytes(flipped))
    with pytest.raises(integrity.DamagedFileError, match="digest"):
        agrobot.load(tmp_path)
    path.write_bytes(data.partition(b"\n")[2])  # an old file without its digest header
    with pytest.raises(integrity.DamagedFileError, match="header"):
        agrobot.load(tmp_path)
