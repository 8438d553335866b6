"""The shipped model (jaxfuse.pretrained): it loads, and wild fixes or fixes without
geometry do not move it, whatever their flags claim."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import synthetic_drive
from jaxfuse import filter as jf
from jaxfuse import metrics, pretrained, schema
from jaxfuse.io.logformat import read_log, write_drive

NUM_CYCLES = 60


@pytest.fixture(scope="module")
def shipped():
    model, params = pretrained.load()
    run = jax.jit(lambda p, carry, cycles: jf.run(model, p, carry, cycles))
    return model, params, run


def _rtk(drive, rng):
    """The drive's epochs as a dual-antenna RTK receiver reports them: 2 cm fixes."""
    truth = schema.epoch_truth(drive)
    n = truth.shape[0]
    z = truth + rng.normal(0, 1, truth.shape) * np.array([0.02, 0.02, 0.03, 0.005])
    gnss = schema.GnssEpochs(
        z=z.astype(np.float32), std=np.tile(np.float32([0.02, 0.02, 0.05, 0.005]), (n, 1)),
        num_satellites=np.full(n, 20.0, np.float32), dop=np.full(n, 0.8, np.float32),
        solution_type=np.full(n, int(schema.SolutionType.RTK_FIXED), np.int32),
        available=np.ones(n, bool), latency=np.zeros(n, np.float32))
    return drive._replace(gnss=gnss)


def _positions(shipped, drive):
    model, params, run = shipped
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    out = run(params, carry, schema.drive_cycles(drive))[1]
    return metrics.frame_estimates(out.predicted, out.updated)[..., :2], out


def test_wild_fixes_flagged_rtk_fixed_do_not_move_it(shipped):
    clean = _rtk(synthetic_drive(NUM_CYCLES, seed=7), np.random.default_rng(0))
    z = np.asarray(clean.gnss.z).copy()
    z[20, :2] += [500.0, 0.0]  # 500 m and 2 km off, RTK fixed, 2 cm std
    z[40, :2] += [-1414.2, 1414.2]
    wild = clean._replace(gnss=clean.gnss._replace(z=z))
    reference, _ = _positions(shipped, clean)
    moved, _ = _positions(shipped, wild)
    shift = np.hypot(*(moved - reference).reshape(-1, 2).T)
    assert shift.max() < 5.0, f"a wild fix moved the filter by {shift.max():.2f} m"


def test_fixes_without_geometry_get_no_gain(shipped):
    """Stale or dead-reckoned fixes as receivers emit them in tunnels: DOP 99.99 or fewer
    than 4 satellites, still claiming RTK fixed with 1 cm."""
    drive = _rtk(synthetic_drive(NUM_CYCLES, seed=8), np.random.default_rng(1))
    dop = np.asarray(drive.gnss.dop).copy()
    sats = np.asarray(drive.gnss.num_satellites).copy()
    z = np.asarray(drive.gnss.z).copy()
    dop[25:35] = 99.99
    sats[45:50] = 2.0
    z[25:35, :2] = z[24, :2]  # stale: the last good fix repeated while the car moves on
    flagged = drive._replace(gnss=drive.gnss._replace(dop=dop, num_satellites=sats, z=z))
    _, out = _positions(shipped, flagged)
    fix_gain = np.asarray(out.gain)[:, [0, 1, 3]]  # the speed there is the chassis's
    assert fix_gain[25:35].max() < 0.05 and fix_gain[45:50].max() < 0.05


def test_a_damaged_export_is_refused(tmp_path, shipped):
    from configs import default

    _, params, _ = shipped

    folder = pretrained.export(default.get_model_config(), params, tmp_path / "m")
    data = (folder / "params.msgpack").read_bytes()
    (folder / "params.msgpack").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="damaged"):
        pretrained.load(folder)


def test_a_start_known_to_be_stale_takes_the_first_fixes(shipped):
    """Started 40 m off, as after a tunnel: told that the state is two minutes old
    (the unaided clock), the shipped model takes the first fixes within a second; told it
    was just measured, it refuses them as wild ones until the recovery rule resets it."""
    model, params, run = shipped
    drive = _rtk(synthetic_drive(NUM_CYCLES, seed=9), np.random.default_rng(2))
    start = np.asarray(drive.initial_state).copy()
    start[:2] += [28.0, -28.0]
    truth = np.asarray(schema.epoch_truth(drive))[:, :2]
    errors = {}
    for age in (0.0, 120.0):
        carry = jf.init_carry(model, jnp.asarray(start), age)
        out = run(params, carry, schema.drive_cycles(drive))[1]
        errors[age] = np.hypot(*(np.asarray(out.updated)[:, :2] - truth).T)
    assert errors[120.0][5] < 5.0, errors[120.0][:10]
    assert errors[0.0][5] > 20.0, errors[0.0][:10]


def test_weights_of_another_layout_are_refused_by_name(tmp_path, shipped):
    """Weights whose FusionNet read fewer inputs (an export of an earlier version) are
    refused on load, naming the array, not in the first matmul."""
    from configs import default

    _, params, _ = shipped
    fewer = jax.tree_util.tree_map_with_path(
        lambda path, a: a[:-1] if "step_block" in jax.tree_util.keystr(path)
        and a.ndim == 2 else a, params)
    folder = pretrained.export(default.get_model_config(), fewer, tmp_path / "old")
    with pytest.raises(ValueError, match=r"step_block.*expects"):
        pretrained.load(folder)


def test_bfloat16_features_move_the_shipped_model_by_centimetres(shipped):
    """The same weights with the input-only matmuls in bfloat16 (``feature_dtype``): the
    estimate differs from float32's, but by centimetres over a drive of metre-level fixes."""
    model, params, _ = shipped
    drive = synthetic_drive(NUM_CYCLES, seed=10)
    reference, _ = _positions(shipped, drive)
    bf16 = model.clone(feature_dtype="bfloat16")
    run_bf16 = jax.jit(lambda p, carry, cycles: jf.run(bf16, p, carry, cycles))
    rounded, _ = _positions((bf16, params, run_bf16), drive)
    shift = np.hypot(*(rounded - reference).reshape(-1, 2).T)
    assert 0.0 < shift.max() < 0.05, shift.max()


def test_a_receiver_without_course_holds_a_biased_gyro_through_its_track(tmp_path, shipped):
    """36 s of 30 cm fixes with no course (an NMEA GGA logger) and a gyro 1.1 deg/s off:
    read as they are, the heading has nothing to correct it and turns 0.7 rad away; read
    through the open format, whose reader derives a course from the track of the fixes
    (jaxfuse.io.course), it stays within 0.3 rad and ends within 0.15."""
    model, params, run = shipped
    drive = synthetic_drive(3 * NUM_CYCLES, seed=3)
    imu, chassis = np.array(drive.frames.imu), np.array(drive.frames.chassis)
    imu[:, schema.IMU_GZ] += 0.02
    chassis[:, schema.CHASSIS_YAW_RATE] += 0.02
    truth = np.asarray(schema.epoch_truth(drive))
    z = np.array(drive.gnss.z)
    noise = np.random.default_rng(0).normal(0, 0.3, (z.shape[0], 2))
    z[:, :2] = np.where(np.isfinite(z[:, :2]), truth[:, :2] + noise, np.nan)
    z[:, 3] = np.nan
    silent = drive._replace(
        frames=drive.frames._replace(imu=imu.astype(np.float32),
                                     chassis=chassis.astype(np.float32)),
        gnss=drive.gnss._replace(z=z.astype(np.float32),
                                 std=np.full_like(drive.gnss.std, np.nan)))
    with pytest.warns(schema.InputWarning, match="reports no course"):
        derived = read_log(write_drive(silent, tmp_path)).drive

    def heading_errors(d):
        carry = jf.init_carry(model, jnp.asarray(d.initial_state))
        cycles = schema.drive_cycles(d)
        updated = []
        for start in range(0, 3 * NUM_CYCLES, NUM_CYCLES):  # the module's compiled shape
            part = jax.tree.map(lambda a, s=start: a[s:s + NUM_CYCLES], cycles)
            carry, out = run(params, carry, part)
            updated.append(np.asarray(out.updated)[:, 3])
        return np.abs(np.angle(np.exp(1j * (np.concatenate(updated) - truth[:, 3]))))

    assert heading_errors(silent)[-1] > 0.5
    derived_errors = heading_errors(derived)
    assert derived_errors.max() < 0.3 and derived_errors[-NUM_CYCLES:].max() < 0.15
