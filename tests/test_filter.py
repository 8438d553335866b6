"""The 20:1 recurrence: equations end to end, scan vs streaming, rates, gaps, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import synthetic_drive
from jaxfuse import filter as jf
from jaxfuse import physics, schema


def _run(model, params, drive, jit=True):
    cycles = schema.drive_cycles(drive)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    fn = jax.jit(jf.run, static_argnums=0) if jit else jf.run
    return fn(model, params, carry, cycles)


def test_zero_networks_give_dead_reckoning_and_half_gain(model, zero_params, drive):
    """With all-zero parameters delta_u = 0 and o = 0, so the cycle is the plain motion
    model followed by X_upd = X_pred + 0.5 r (eq:fuse by hand); without a fix the chassis
    speed is the speed's measurement. The gyro bias estimate follows the heading
    corrections, the speed scale estimate the GNSS speeds the update took half of."""
    final, out = _run(model, zero_params, drive)
    cycles = schema.drive_cycles(drive)
    u = schema.control_from_frames(cycles.frames)
    state, bias, scale, evidence = jnp.asarray(drive.initial_state), 0.0, 1.0, 0.0
    for n in range(cycles.frames.dt.shape[0]):
        u_hat = physics.without_yaw_rate_bias(physics.with_speed_scale(u[n], scale), bias)
        predicted = physics.rollout(state, u_hat, cycles.frames.dt[n])
        np.testing.assert_allclose(out.predicted[n], predicted, atol=1e-4)
        x_pred = predicted[-1]
        if drive.gnss.available[n]:
            r = physics.innovation(drive.gnss.z[n], x_pred)
        else:
            r = jnp.zeros(4).at[2].set(u_hat[-1, 0] - x_pred[2])
        expected = physics.gated_update(x_pred, jnp.zeros(4), r)
        expected = expected.at[2].set(physics.speed_near_chassis(expected[2], u_hat[-1, 0]))
        np.testing.assert_allclose(out.updated[n], expected, atol=1e-4)
        state = out.updated[n]
        bias = physics.yaw_rate_bias_update(bias, 0.5 * r[3], u[n, :, 2], u[n, :, 0],
                                            cycles.frames.dt[n])
        scale, evidence = physics.speed_scale_update(
            scale, evidence, drive.gnss.z[n, 2], 0.5, u[n, :, 0], cycles.frames.dt[n],
            drive.gnss.latency[n])
    assert float(final.yaw_rate_bias) != 0.0
    np.testing.assert_allclose(final.yaw_rate_bias, bias, rtol=1e-4, atol=1e-9)
    assert float(final.scale_evidence_s) > 0.0 and float(final.speed_scale) != 1.0
    np.testing.assert_allclose(final.speed_scale, scale, rtol=1e-6)
    np.testing.assert_allclose(final.scale_evidence_s, evidence, rtol=1e-6)


def test_jit_equals_eager(model, params, drive, jitted_run):
    cycles = schema.drive_cycles(drive)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    _, eager = jf.run(model, params, carry, cycles)
    _, jitted = jitted_run(params, carry, cycles)
    for a, b in zip(eager, jitted, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_motion_outputs_given_equal_the_filters_own_and_are_shape_checked(model, params,
                                                                          drive):
    """run(motion=...) (training's MotionNet over a whole batch) gives what the filter
    computes itself, through blocks and their remainder; a wrong shape is named."""
    cycles = schema.drive_cycles(drive)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    motion = jf.motion_outputs(model, params, cycles.frames)
    run = jax.jit(jf.run, static_argnums=(0, 5))
    _, own = run(model, params, carry, cycles, None, 4)
    _, given = run(model, params, carry, cycles, None, 4, motion)
    for a, b in zip(own, given, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-6)
    with pytest.raises(ValueError, match=r"motion\.q: expected shape"):
        jf.run(model, params, carry, cycles, motion=motion._replace(q=motion.q[:, :, :-1]))


def test_streaming_equals_scan(model, params, drive, jitted_run):
    cycles = schema.drive_cycles(drive)
    carry0 = jf.init_carry(model, jnp.asarray(drive.initial_state))
    final_scan, outputs = jitted_run(params, carry0, cycles)
    step = jf.make_step(model)
    carry = carry0
    for n in range(cycles.frames.dt.shape[0]):
        inputs = jax.tree.map(lambda a, n=n: a[n], jf.CycleInputs(cycles.frames, cycles.gnss))
        carry, out = step(params, carry, inputs)
        np.testing.assert_allclose(out.updated, outputs.updated[n], atol=1e-5)
        np.testing.assert_allclose(out.predicted, outputs.predicted[n], atol=1e-5)
    for a, b in zip(jax.tree.leaves(carry), jax.tree.leaves(final_scan), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("factor", [1, 2, 5], ids=["R20", "R40", "R100"])
def test_update_rates_share_the_same_predictions_without_gnss(model, params, factor):
    """R is static per compile: a 5 Hz model runs at 2.5 Hz and 1 Hz. With no messages the
    predicted position and heading must not depend on how the drive is cut into cycles
    (the speed is measured by the chassis once per cycle, so it does)."""
    drive = synthetic_drive(num_cycles=20, seed=3)
    silent = drive._replace(gnss=drive.gnss._replace(available=np.zeros(20, bool)))
    _, reference = _run(model, params, silent)
    decimated = schema.decimate_gnss(silent, factor)
    assert schema.predictions_per_update(decimated) == 20 * factor
    _, out = _run(model, params, decimated)
    assert out.predicted.shape == (20 // factor, 20 * factor, 4)
    kept = [0, 1, 3]
    np.testing.assert_allclose(
        out.predicted.reshape(-1, 4)[:, kept], reference.predicted.reshape(-1, 4)[:, kept],
        atol=1e-4,
    )


@pytest.mark.parametrize("factor", [2, 5], ids=["R40", "R100"])
def test_lower_update_rates_use_the_gnss_they_keep(model, params, factor):
    drive = synthetic_drive(num_cycles=20, seed=4)
    drive = drive._replace(gnss=drive.gnss._replace(available=np.ones(20, bool),
                                                    z=np.nan_to_num(drive.gnss.z)))
    decimated = schema.decimate_gnss(drive, factor)
    _, out = _run(model, params, decimated)
    assert np.isfinite(out.updated).all()
    np.testing.assert_array_less(0.0, np.abs(out.updated - out.predicted[:, -1]).sum(-1))


def test_missing_epoch_skips_the_fix_and_holds_lstms(model, params, drive):
    """No message: position and heading are predicted only, the chassis measures the
    speed, and both LSTMs hold."""
    cycles = schema.drive_cycles(drive)
    one = jax.tree.map(lambda a: a[:1], cycles)
    one = one._replace(
        gnss=one.gnss._replace(available=np.zeros(1, bool), z=np.full((1, 4), np.nan))
    )
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    carry = carry._replace(fusion_lstm=(jnp.ones(16), jnp.ones(16)))
    final, out = jf.run(model, params, carry, one)
    np.testing.assert_array_equal(out.updated[0, [0, 1, 3]], out.predicted[0, -1, [0, 1, 3]])
    np.testing.assert_array_equal(out.gain[0, [0, 1, 3]], 0.0)
    assert 0.0 < float(out.gain[0, 2]) < 1.0
    chassis_speed = schema.control_from_frames(one.frames)[0, -1, 0]
    np.testing.assert_allclose(out.measurement[0, 2], chassis_speed, rtol=1e-2)
    for held, before in zip(
        (*final.measurement_lstm, *final.fusion_lstm),
        (*carry.measurement_lstm, *carry.fusion_lstm),
        strict=True,
    ):
        np.testing.assert_array_equal(held, before)
    assert not np.allclose(final.motion_window, carry.motion_window)  # motion still advances


def test_the_clocks_fusionnet_reads_over_a_drive(model, zero_params, drive):
    """The unaided clock: + the cycle's seconds, then x (1 - the position gain applied);
    with zero networks the gain is 1/2 on every fix and 0 without one. The bias age:
    + the seconds of every cycle with a heading measurement (no standstill here)."""
    start = jf.init_carry(model, jnp.asarray(drive.initial_state), 30.0, bias_age_s=30.0)
    cycles = schema.drive_cycles(drive)
    final, out = jf.make_run(model)(zero_params, start, cycles)
    dt = np.asarray(cycles.frames.dt).sum(-1)
    available = np.asarray(drive.gnss.available)
    assert not available.all() and available.any()
    np.testing.assert_allclose(np.asarray(out.gain)[:, :2], 0.5 * available[:, None] * [1, 1])
    expected = 30.0
    for n in range(dt.shape[0]):
        expected = (expected + dt[n]) * (0.5 if available[n] else 1.0)
    np.testing.assert_allclose(final.unaided_s, expected, rtol=1e-5)
    headed = np.asarray(schema.usable(cycles.gnss)) & np.isfinite(np.asarray(drive.gnss.z[:, 3]))
    assert float(final.bias_age_s) == pytest.approx(30.0 + dt[headed].sum(), rel=1e-5)


def test_the_bias_clock_counts_cycles_with_a_heading_or_at_a_standstill():
    moving, stopped = jnp.full(20, 5.0), jnp.zeros(20)
    assert float(jf.bias_clock(10.0, 0.2, jnp.array(True), moving)) == pytest.approx(10.2)
    assert float(jf.bias_clock(10.0, 0.2, jnp.array(False), stopped)) == pytest.approx(10.2)
    assert float(jf.bias_clock(10.0, 0.2, jnp.array(False), moving)) == pytest.approx(10.0)


def test_unmeasured_component_is_not_corrected(model, params, drive):
    z = np.array(drive.gnss.z)
    available = np.ones_like(drive.gnss.available)
    z[:, 3] = np.nan  # no heading measurement at all
    z[:, :3] = np.nan_to_num(z[:, :3])
    no_heading = drive._replace(gnss=drive.gnss._replace(z=z, available=available))
    _, out = _run(model, params, no_heading)
    np.testing.assert_allclose(out.updated[:, 3], out.predicted[:, -1, 3], atol=1e-6)
    assert np.abs(out.updated[:, :2] - out.predicted[:, -1, :2]).max() > 1e-3


def _loss(model, params, frames, drive, dropout_rng=None, gain_ceiling=None):
    cycles = schema.to_cycles(frames, drive.gnss)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    _, out = jf.run(model, params, carry, cycles, dropout_rng, gain_ceiling=gain_ceiling)
    error = physics.state_difference(out.updated, schema.epoch_truth(drive))
    return jnp.sum(error**2)


def test_gradients_wrt_parameters_and_sensor_inputs_are_finite(model, params, drive):
    """Also under a gain ceiling (as evaluation runs the filter) that binds on every other
    cycle: the gradient passes the capped logits' min."""
    frames = jax.tree.map(jnp.asarray, drive.frames)
    ceiling = jnp.where(jnp.arange(drive.gnss.available.shape[0]) % 2 == 0, 1.0, 0.1)
    grad_params, grad_frames = jax.jit(
        jax.grad(lambda p, f: _loss(model, p, f, drive, jax.random.key(0), ceiling),
                 argnums=(0, 1))
    )(params, frames)
    for leaf in (*jax.tree.leaves(grad_params), grad_frames.imu, grad_frames.chassis):
        assert np.isfinite(leaf).all()
    assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grad_params)) > 0
    assert float(jnp.abs(grad_frames.chassis[..., schema.CHASSIS_SPEED]).max()) > 0


def test_calibration_parameter_differentiates_through_outer_jit(model, drive):
    """A wheel/vehicle speed scale, calibrated through the whole filter inside an outer
    jitted function: the gradient is finite, matches finite differences, and points from
    a 5 % too-high scale back towards 1."""
    params = jf.init_params(model, jax.random.key(0))  # delta_u = 0: dead reckoning
    silent = drive._replace(gnss=drive.gnss._replace(available=np.zeros_like(drive.gnss.available)))

    @jax.jit
    def calibration_loss(scale):
        chassis = jnp.asarray(silent.frames.chassis)
        chassis = chassis.at[..., : schema.CHASSIS_WHEELS.stop].multiply(scale)
        return _loss(model, params, silent.frames._replace(chassis=chassis), silent)

    scale = jnp.float32(1.05)
    grad = jax.grad(calibration_loss)(scale)
    eps = 1e-3
    numeric = (calibration_loss(scale + eps) - calibration_loss(scale - eps)) / (2 * eps)
    assert np.isfinite(grad) and grad > 0
    np.testing.assert_allclose(grad, numeric, rtol=2e-2)
    assert calibration_loss(jnp.float32(1.0)) < calibration_loss(scale)


def test_vmap_over_vehicles_equals_each_vehicle(model, params):
    batch = synthetic_drive(num_cycles=5, seed=7, batch=3)
    cycles = schema.drive_cycles(batch)
    carry = jf.init_carry(model, jnp.asarray(batch.initial_state))
    _, out = jax.jit(jax.vmap(lambda c, x: jf.run(model, params, c, x)))(carry, cycles)
    for i in range(3):
        one = jax.tree.map(lambda a, i=i: a[i], batch)
        _, single = _run(model, params, one, jit=False)
        np.testing.assert_allclose(out.updated[i], single.updated, atol=1e-4)


def test_dropout_is_on_only_with_a_key_and_deterministic_per_key(model, params, drive):
    frames = jax.tree.map(jnp.asarray, drive.frames)
    loss = jax.jit(lambda key: _loss(model, params, frames, drive, key))
    plain = _loss(model, params, frames, drive)
    a, b, c = loss(jax.random.key(1)), loss(jax.random.key(1)), loss(jax.random.key(2))
    assert a == b
    assert a != c and a != plain


def test_jitted_run_compiles_once_per_shape(model, params):
    traces = []

    @jax.jit
    def counted(params, carry, cycles):
        traces.append(1)
        return jf.run(model, params, carry, cycles)

    for seed in (10, 11):
        drive = synthetic_drive(num_cycles=6, seed=seed)
        counted(params, jf.init_carry(model, jnp.asarray(drive.initial_state)),
                schema.drive_cycles(drive))
    assert len(traces) == 1


def test_no_nan_from_garbage_gnss(model, params, drive):
    gnss = drive.gnss._replace(
        z=np.where(np.isfinite(drive.gnss.z), drive.gnss.z + 3e6, 1e30).astype(np.float32),
        std=-np.ones_like(drive.gnss.std),
        num_satellites=np.zeros_like(drive.gnss.num_satellites),
        solution_type=np.full_like(drive.gnss.solution_type, 17),
    )
    _, out = _run(model, params, drive._replace(gnss=gnss))
    assert np.isfinite(out.updated).all() and np.isfinite(out.predicted).all()


BAD_INPUTS = {
    "imu channels": (lambda c: c._replace(frames=c.frames._replace(imu=c.frames.imu[..., :5])),
                     r"frames\.imu: expected shape \[\.\.\., 10, 20, 6\]"),
    "int chassis": (lambda c: c._replace(
        frames=c.frames._replace(chassis=c.frames.chassis.astype(np.int32))),
                    r"frames\.chassis: expected a float"),
    "float flags": (lambda c: c._replace(
        gnss=c.gnss._replace(available=c.gnss.available.astype(np.float32))),
                    r"gnss\.available: expected a bool"),
    "epoch count": (lambda c: c._replace(gnss=c.gnss._replace(z=c.gnss.z[:-1])),
                    r"gnss\.z: expected shape \[\.\.\., 10, 4\]"),
}


@pytest.mark.parametrize("case", BAD_INPUTS.values(), ids=BAD_INPUTS.keys())
def test_bad_inputs_are_refused_naming_the_field(model, params, drive, case):
    corrupt, message = case
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    with pytest.raises(ValueError, match=message):
        jf.run(model, params, carry, corrupt(schema.drive_cycles(drive)))


@pytest.mark.parametrize("latency", [0.08, 0.085, 0.25])
def test_delayed_fix_is_compared_with_the_prediction_at_its_time(model, zero_params, drive,
                                                                  latency):
    """A fix ``latency`` s old is compared with the prediction at that time (interpolated
    between steps; clipped to the cycle's start) and corrects the current prediction
    (zero networks: gain 0.5). The latency is data: one model serves every receiver."""
    n = int(np.flatnonzero(drive.gnss.available)[1])
    late = drive._replace(gnss=drive.gnss._replace(
        latency=np.full(drive.gnss.latency.shape, latency, np.float32)))
    _, out = _run(model, zero_params, late)
    steps = latency / 0.01
    start = out.updated[n - 1]
    states = np.concatenate([np.asarray(start)[None], np.asarray(out.predicted[n])])
    k = min(steps, 20.0)
    lo = int(np.floor(k))
    frac = k - lo
    at_fix = (1 - frac) * states[20 - lo] + frac * states[max(20 - lo - 1, 0)]
    r = physics.innovation(drive.gnss.z[n], jnp.asarray(at_fix))
    expected = physics.gated_update(out.predicted[n, -1], jnp.zeros(4), r)
    np.testing.assert_allclose(out.updated[n], expected, atol=1e-3)


def test_fixes_without_geometry_are_skipped(model, params, drive):
    """A fix flagged DOP 99.99 or with fewer than 4 satellites (a receiver's stale or
    dead-reckoned fix in a tunnel) gets no gain, whatever std and type it claims."""
    gnss = drive.gnss
    dop = np.asarray(gnss.dop).copy()
    sats = np.asarray(gnss.num_satellites).copy()
    dop[2:4] = 99.99
    sats[5] = 3.0
    flagged = drive._replace(gnss=gnss._replace(dop=dop, num_satellites=sats))
    _, out = _run(model, params, flagged)
    flagged_epochs = [2, 3, 5]
    assert np.all(np.asarray(out.gain)[flagged_epochs][:, [0, 1, 3]] == 0.0)
    # Their speed is the chassis's, as on an epoch with no message.
    assert np.all(np.asarray(out.measurement)[flagged_epochs, 2]
                  != np.asarray(drive.gnss.z)[flagged_epochs, 2])
    _, silent = _run(model, params, flagged._replace(gnss=flagged.gnss._replace(
        available=np.asarray(gnss.available) & ~np.isin(np.arange(10), [2, 3, 5]))))
    np.testing.assert_allclose(out.updated, silent.updated, atol=1e-5)


def _offset_start(drive, metres):
    start = np.asarray(drive.initial_state).copy()
    start[0] += metres
    return start


def test_a_lost_filter_recovers_to_consistent_fixes(model, params):
    """Started 150 m off (as after a long tunnel), the fixes all disagree by the same
    offset; once they have for RECOVERY_S the position is reset to them."""
    long_drive = synthetic_drive(num_cycles=60, seed=11)
    gnss = long_drive.gnss._replace(available=np.ones(60, bool),
                                    z=np.asarray(schema.epoch_truth(long_drive), np.float32))
    lost = long_drive._replace(gnss=gnss)
    carry = jf.init_carry(model, jnp.asarray(_offset_start(lost, 150.0)))
    _, out = jax.jit(jf.run, static_argnums=0)(model, params, carry, schema.drive_cycles(lost))
    error = np.hypot(*(np.asarray(out.updated)[:, :2] - schema.epoch_truth(lost)[:, :2]).T)
    reset = int(np.argmax(error < 1.0))
    assert error[0] > 50.0 and 0 < reset <= jf.RECOVERY_S * 5 + 1 and error[-1] < 1.0


def _biased_with_true_fixes(seed, sensor, channel, offset):
    """A 60-cycle drive, and the same with a fix at the truth every epoch and ``offset``
    added to one channel of ``sensor`` (``"imu"`` or ``"chassis"``)."""
    drive = synthetic_drive(num_cycles=60, seed=seed)
    values = np.asarray(getattr(drive.frames, sensor)).copy()
    values[..., channel] += offset
    gnss = drive.gnss._replace(available=np.ones(60, bool),
                               z=np.asarray(schema.epoch_truth(drive), np.float32))
    return drive, drive._replace(frames=drive.frames._replace(**{sensor: values}), gnss=gnss)


def test_a_biased_gyro_is_estimated_from_the_heading_fixes(model, zero_params):
    """The gyro reads 0.01 rad/s too much; with heading fixes at gain 1/2 (zero
    networks) the estimate grows towards it as b(t) = bias (1 - exp(-t / tau))."""
    drive, biased = _biased_with_true_fixes(13, "imu", schema.IMU_GZ, 0.01)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    final, _ = jax.jit(jf.run, static_argnums=0)(model, zero_params, carry,
                                                 schema.drive_cycles(biased))
    expected = 0.01 * (1.0 - np.exp(-12.0 / physics.YAW_BIAS_TAU_S))
    assert float(final.yaw_rate_bias) == pytest.approx(expected, rel=0.25)


def test_a_biased_accelerometer_cannot_drag_the_speed_off_the_chassis(model, zero_params):
    """Gains that refuse every fix, and a forward acceleration 2 m/s^2 off (a steep grade):
    dead reckoning alone would leave the speed 24 m/s off after 12 s; it stays within
    SPEED_BAND of the chassis' speed."""
    drive, biased = _biased_with_true_fixes(14, "chassis", schema.CHASSIS_ACCEL_FORWARD, 2.0)
    refusing = jax.tree_util.tree_map_with_path(
        lambda path, p: p - 20.0 if "output" in jax.tree_util.keystr(path)
        and "fusion_net" in jax.tree_util.keystr(path) and "bias" in jax.tree_util.keystr(path)
        else p, zero_params)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    _, out = jax.jit(jf.run, static_argnums=0)(model, refusing, carry,
                                               schema.drive_cycles(biased))
    assert np.all(np.asarray(out.gain) < 1e-6)
    chassis_speed = np.asarray(biased.frames.chassis)[19::20, schema.CHASSIS_SPEED]
    band = physics.SPEED_BAND[0] + physics.SPEED_BAND[1] * np.abs(chassis_speed)
    offset = np.abs(np.asarray(out.updated)[:, 2] - chassis_speed)
    assert np.all(offset <= band + 1e-4) and offset[-1] > 0.9 * band[-1]


def test_a_single_antennas_fixes_read_as_the_cars_while_reversing(model, zero_params):
    """Reversing, a single antenna reports its unsigned speed and a course that points
    backwards. The filter drops that speed (the chassis stands in) and turns the course:
    with the zero networks, position and heading come out as with fixes of the car's own
    heading and no speed (a speed would also feed the speed scale estimate)."""
    drive = synthetic_drive(num_cycles=60, seed=15, reversing=True)
    antenna_z = np.asarray(drive.gnss.z).copy()
    antenna_z[:, 2] = np.abs(antenna_z[:, 2])
    antenna_z[:, 3] = physics.wrap_angle(antenna_z[:, 3] + np.pi)
    antenna = drive._replace(gnss=drive.gnss._replace(z=antenna_z))
    own_z = np.asarray(drive.gnss.z).copy()
    own_z[:, 2] = np.nan
    drive = drive._replace(gnss=drive.gnss._replace(z=own_z))
    run = jax.jit(jf.run, static_argnums=0)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    _, own = run(model, zero_params, carry, schema.drive_cycles(drive))
    _, single = run(model, zero_params, carry, schema.drive_cycles(antenna))
    keep = [0, 1, 3]
    np.testing.assert_allclose(np.asarray(single.updated)[:, keep],
                               np.asarray(own.updated)[:, keep], atol=1e-4)
    measured = np.asarray(single.measurement)[:, 2]
    np.testing.assert_allclose(measured, np.asarray(drive.frames.chassis)[19::20, 0], atol=0.2)
    assert np.all(np.asarray(single.updated)[:, 2] < 0)


def test_a_course_at_walking_pace_is_no_heading_measurement(model, zero_params):
    """Courses 0.3 rad off with no std: at 1 m/s (a Doppler course's std 0.1 rad) the
    filter runs as without them, at 8 m/s they move its heading (zero networks: gain 0.5)."""
    drive = synthetic_drive(num_cycles=30, seed=16)
    z = np.asarray(drive.gnss.z).copy()
    z[:, 3] += 0.3
    std = np.asarray(drive.gnss.std).copy()
    std[:, 3] = np.nan
    without = z.copy()
    without[:, 3] = np.nan
    run = jax.jit(jf.run, static_argnums=0)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))

    def heading(chassis_speed, fixes):
        chassis = np.asarray(drive.frames.chassis).copy()
        chassis[..., 0] = chassis_speed
        moved = drive._replace(frames=drive.frames._replace(chassis=chassis),
                               gnss=drive.gnss._replace(z=fixes, std=std))
        return np.asarray(run(model, zero_params, carry, schema.drive_cycles(moved))[1].updated)

    np.testing.assert_array_equal(heading(1.0, z), heading(1.0, without))
    assert np.abs(heading(8.0, z) - heading(8.0, without))[:, 3].max() > 0.1


def test_isolated_wild_fixes_never_reset_the_filter(model, params):
    drive = synthetic_drive(num_cycles=60, seed=12)
    z = np.asarray(schema.epoch_truth(drive), np.float32).copy()
    z[10::7, 0] += 800.0  # a wild fix every 1.4 s, each alone
    wild = drive._replace(gnss=drive.gnss._replace(z=z, available=np.ones(60, bool)))
    run = jax.jit(jf.run, static_argnums=0)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    final, out = run(model, params, carry, schema.drive_cycles(wild))
    assert float(final.lost_s[0]) < jf.RECOVERY_S
    assert np.all(np.asarray(out.gain)[:, 0] < 1.0)  # no reset took a wild fix


def test_the_unaided_clock_stands_while_the_car_does(model, params, drive, jitted_run):
    """Half the cycles stopped (every wheel and the speed exactly 0), no fix anywhere: the
    clock grows by the seconds driven only (physics.moving_dt)."""
    chassis = np.array(drive.frames.chassis)
    chassis[:100, :5] = 0.0
    gnss = drive.gnss._replace(available=np.zeros_like(drive.gnss.available))
    stopped_then_moving = drive._replace(frames=drive.frames._replace(chassis=chassis),
                                         gnss=gnss)
    carry = jf.init_carry(model, drive.initial_state, unaided_s=3.0)
    final, _ = jitted_run(params, carry, schema.drive_cycles(stopped_then_moving))
    np.testing.assert_allclose(final.unaided_s, 3.0 + 0.01 * 100, rtol=1e-5)


def test_a_gain_ceiling_caps_the_position_gains_alone(model, params, drive):
    cycles = schema.drive_cycles(drive)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    run = jax.jit(jf.run, static_argnums=0)
    n = cycles.frames.dt.shape[0]
    _, free = run(model, params, carry, cycles)
    _, open_ceiling = run(model, params, carry, cycles, gain_ceiling=jnp.ones(n))
    np.testing.assert_allclose(open_ceiling.updated, free.updated, atol=1e-5)
    ceiling = jnp.linspace(0.0, 0.05, n)
    _, capped = run(model, params, carry, cycles, gain_ceiling=ceiling)
    free_gain, gain = np.asarray(free.gain), np.asarray(capped.gain)
    assert (free_gain[:, :2] > np.asarray(ceiling)[:, None] + 0.01).any()  # it binds
    assert np.all(gain[:, :2] <= np.maximum(np.asarray(ceiling), 1e-6)[:, None] + 1e-6)
    # The first cycle starts from the same state: speed and heading gains are FusionNet's.
    np.testing.assert_allclose(gain[0, 2:], free_gain[0, 2:], atol=1e-6)
    # Online, one cycle and its ceiling at a time: the same.
    step, streamed = jf.make_step(model), carry
    for k in range(n):
        streamed, out = step(params, streamed, jf.CycleInputs(
            *jax.tree.map(lambda a, k=k: a[k], (cycles.frames, cycles.gnss))), ceiling[k])
        np.testing.assert_allclose(out.updated, capped.updated[k], atol=1e-4)
    # In chunks (one shape: n = 10), each chunk with its own cycles' ceiling: the same.
    _, chunked = jf.run_chunked(model, params, carry, cycles, n // 2, gain_ceiling=ceiling)
    np.testing.assert_allclose(chunked.updated, capped.updated, atol=1e-4)
    # FusionNet's clock runs on its own gains, as trained, not on the capped ones.
    upto = int(np.argmax(np.asarray(drive.gnss.available))) + 1  # to the first fix
    first = jax.tree.map(lambda a: a[:upto], cycles)
    free_carry, _ = jf.run(model, params, carry, first)
    capped_carry, _ = jf.run(model, params, carry, first, gain_ceiling=jnp.zeros(upto))
    assert not np.allclose(capped_carry.state, free_carry.state)
    np.testing.assert_allclose(capped_carry.unaided_s, free_carry.unaided_s, rtol=1e-6)
    for run_drive in (jf.run, jf.run_chunked):
        with pytest.raises(ValueError, match=rf"gain_ceiling: expected shape \[{n}\]"):
            run_drive(model, params, carry, cycles, gain_ceiling=jnp.ones(n + 1))

