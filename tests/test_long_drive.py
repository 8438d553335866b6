"""A two-hour drive at 100 Hz (720,000 prediction steps, 36,000 cycles) through the
offline scan, the chunked run and the streaming step, in float32, 100+ km from its origin.
"""

import jax
import numpy as np
import pytest

from jaxfuse import filter as jf
from jaxfuse import schema
from jaxfuse.sim import datasets
from jaxfuse.sim.config import get_data_config

HOURS = 2.0
OFFSET = np.array([120e3, -90e3])  # m: the drive happens 150 km from its ENU origin
# One worker for the module: its fixtures (a two-hour drive simulated, then run three
# ways) take 24 s, which each worker would otherwise spend again.
pytestmark = pytest.mark.xdist_group("long_drive")


@pytest.fixture(scope="module")
def long_drive():
    cfg = get_data_config("tiny")
    cfg.trip.duration_s = HOURS * 3600.0
    drive = jax.tree.map(lambda a: a[0], datasets.generate_split(cfg, "trip"))
    assert drive.frames.dt.shape == (720_000,)
    return drive


def _offset(drive, offset):
    z = drive.gnss.z.astype(np.float64)
    z[:, :2] += offset
    state = drive.initial_state.astype(np.float64)
    state[:2] += offset
    return drive._replace(gnss=drive.gnss._replace(z=z.astype(np.float32)),
                          initial_state=state.astype(np.float32))


def _dead_reckoning(drive):
    return drive._replace(gnss=drive.gnss._replace(available=np.zeros_like(drive.gnss.available)))


@pytest.fixture(scope="module")
def runs(model, params, long_drive):
    """For the drive with GNSS and for dead reckoning alone (no epoch): the single scan and
    the chunked run 150 km out, and the chunked run of the same drive at the origin."""
    results = {}
    for name, drive in (("gnss", long_drive), ("dead_reckoning", _dead_reckoning(long_drive))):
        far = _offset(drive, OFFSET)
        carry = jf.init_carry(model, far.initial_state)
        _, scan = jf.make_run(model)(params, carry, schema.drive_cycles(far))
        _, chunked = jf.run_chunked(model, params, carry, schema.drive_cycles(far), 2000)
        _, near = jf.run_chunked(model, params, jf.init_carry(model, drive.initial_state),
                                 schema.drive_cycles(drive), 2000)
        results[name] = (far, jax.tree.map(np.asarray, scan), chunked, near)
    return results


def test_state_stays_finite_wrapped_and_bounded(runs, long_drive):
    truth = long_drive.truth[19::20, :2].astype(np.float64) + OFFSET
    _, scan, chunked, _ = runs["gnss"]
    for outputs in (scan, chunked):
        assert np.isfinite(outputs.predicted).all() and np.isfinite(outputs.updated).all()
        assert np.abs(outputs.predicted[..., 3]).max() <= np.pi
        assert np.abs(outputs.updated[:, 3]).max() <= np.pi
        # The simulated trip has tunnels and reacquisition fixes 2 km off; an untrained
        # filter follows some of them, but never drifts away.
        assert np.linalg.norm(outputs.updated[:, :2] - truth, axis=-1).max() < 5e3


@pytest.mark.parametrize("name", ["gnss", "dead_reckoning"])
def test_chunked_run_is_unaffected_by_the_distance_from_the_origin(runs, name):
    """150 km out, the chunked run equals the same drive run at the origin to float32
    rounding near the origin; a single float32 scan drifts by rounding (a metre or so
    over two hours of pure dead reckoning), which is what the chunks remove."""
    _, scan, chunked, near = runs[name]
    reference = near.updated[:, :2]
    assert np.abs(chunked.updated[:, :2] - OFFSET - reference).max() < 0.01
    assert np.abs(scan.updated[:, :2] - OFFSET - reference).max() < 5.0


def test_streaming_step_over_the_whole_drive_matches_the_scan(model, params, runs):
    far, scan, _, _ = runs["gnss"]
    step = jf.make_step(model, validate=False)  # the scan's input was validated already
    carry = jf.init_carry(model, far.initial_state)
    cycles = schema.drive_cycles(far)
    updated = np.empty_like(scan.updated)
    for n in range(updated.shape[0]):
        carry, out = step(params, carry, jf.CycleInputs(*jax.tree.map(lambda a, n=n: a[n],
                                                                       cycles)))
        updated[n] = out.updated
    assert np.isfinite(updated).all()
    np.testing.assert_allclose(updated, scan.updated, atol=0.05)
