"""The raw GNSS baseline: fixes held between epochs, NaN components held, the common
interface."""

import jax
import jax.numpy as jnp
import numpy as np

from conftest import synthetic_drive
from jaxfuse import schema
from jaxfuse.baselines import gnss, run_method


def _run(drive):
    cycles = jax.tree.map(jnp.asarray, schema.drive_cycles(drive))
    return jax.jit(gnss.run)(None, gnss.init_carry(None, drive.initial_state), cycles)


def test_fix_is_held_until_the_next_and_initial_state_before_any():
    drive = synthetic_drive(6, r=4, seed=0)
    available = np.array([False, True, False, False, True, True])
    z = drive.gnss.z.copy()
    z[available] = np.arange(16, dtype=np.float32).reshape(4, 4)[:3] + 1.0
    drive = drive._replace(gnss=drive.gnss._replace(available=available, z=z))
    _, out = _run(drive)
    x0 = drive.initial_state
    expected_updated = [x0, z[1], z[1], z[1], z[4], z[5]]
    np.testing.assert_allclose(out.updated, expected_updated)
    # Each cycle's predictions hold the state before its epoch.
    held_before = [x0, x0, z[1], z[1], z[1], z[4]]
    np.testing.assert_allclose(out.predicted, np.repeat(np.stack(held_before)[:, None], 4, 1))


def test_missing_component_is_held_from_its_last_valid_value():
    drive = synthetic_drive(3, r=2, seed=1)
    z = np.array([[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, np.nan], [7.0, np.nan, 8.0, 0.7]],
                 np.float32)
    drive = drive._replace(gnss=drive.gnss._replace(available=np.ones(3, bool), z=z))
    _, out = _run(drive)
    np.testing.assert_allclose(
        out.updated, [[1, 2, 3, 0.5], [4, 5, 6, 0.5], [7, 5, 8, 0.7]], rtol=1e-6
    )
    assert np.all(np.isfinite(out.predicted))


def test_method_interface_on_a_batch():
    drive = synthetic_drive(5, seed=2, batch=3)
    method = gnss.method()
    est = run_method(method, drive)
    assert method.has_heading and method.name == "GNSS"
    assert est.predicted.shape == (3, 5, 20, 4) and est.updated.shape == (3, 5, 4)
    np.testing.assert_allclose(est.updated[1], _run(jax.tree.map(lambda a: a[1], drive))[1].updated)
