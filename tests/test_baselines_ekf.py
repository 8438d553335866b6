"""The EKF baselines: exact KF on a linear case, FilterPy's EKF, PD covariance, masking,
gating, the Jacobian and the fit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default
from conftest import synthetic_drive
from jaxfuse import physics, schema
from jaxfuse.baselines import ekf, fit_ekf, run_method


@pytest.fixture(scope="module")
def jitted_run():
    return jax.jit(ekf.run)


def _cycles(drive):
    return jax.tree.map(jnp.asarray, schema.drive_cycles(drive))


def test_linear_gaussian_case_equals_exact_kalman_filter(jitted_run):
    """Standing still (chassis speed 0) F = I exactly and the motion step is x + B u dt:
    a linear-Gaussian model, so the EKF must equal the textbook KF (float64 numpy)."""
    drive = synthetic_drive(12, r=5, seed=1)
    chassis = drive.frames.chassis.copy()
    chassis[..., schema.CHASSIS_SPEED] = 0.0
    std = np.random.default_rng(1).uniform(0.2, 2.0, drive.gnss.std.shape)
    drive = drive._replace(
        frames=drive.frames._replace(chassis=chassis),
        gnss=drive.gnss._replace(std=std.astype(np.float32)),
    )
    params = ekf.paper_params()
    _, out = jitted_run(params, ekf.init_carry(params, drive.initial_state), _cycles(drive))

    x = drive.initial_state.astype(np.float64)
    p = np.diag(np.exp(2 * np.asarray(params.log_initial_std, np.float64)))
    q = np.exp(2 * np.asarray(params.log_process_std, np.float64))
    u = np.asarray(schema.control_from_frames(drive.frames), np.float64)
    for n in range(12):
        for k in range(n * 5, (n + 1) * 5):
            dt = float(drive.frames.dt[k])
            x = x + np.array([0.0, 0.0, u[k, 1], u[k, 2]]) * dt
            p = p + np.diag(q * dt)
        x[3] = physics.wrap_angle(x[3])
        np.testing.assert_allclose(out.predicted[n, -1], x, rtol=1e-5, atol=1e-4)
        if drive.gnss.available[n]:
            rr = np.diag(drive.gnss.std[n].astype(np.float64) ** 2)
            k_gain = p @ np.linalg.inv(p + rr)
            residual = drive.gnss.z[n] - x
            residual[3] = physics.wrap_angle(residual[3])
            x = x + k_gain @ residual
            x[3] = physics.wrap_angle(x[3])
            p = (np.eye(4) - k_gain) @ p
        np.testing.assert_allclose(out.updated[n], x, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(out.covariance[n], p, rtol=1e-4, atol=1e-8)


def test_matches_filterpy_extended_kalman_filter(jitted_run):
    filterpy = pytest.importorskip(
        "filterpy.kalman", reason="FilterPy is a test-only dependency: pip install filterpy"
    )
    drive = synthetic_drive(8, r=10, seed=2)
    params = ekf.paper_params()
    _, out = jitted_run(params, ekf.init_carry(params, drive.initial_state), _cycles(drive))

    class MotionEkf(filterpy.ExtendedKalmanFilter):
        def predict_x(self, u):
            control, dt = u
            self.x = np.asarray(physics.motion_step(self.x, control, dt), np.float64)

    reference = MotionEkf(dim_x=4, dim_z=4)
    reference.x = drive.initial_state.astype(np.float64)
    reference.P = np.diag(np.exp(2 * np.asarray(params.log_initial_std, np.float64)))
    q = np.exp(2 * np.asarray(params.log_process_std, np.float64))
    u = schema.control_from_frames(drive.frames)
    for n in range(8):
        for k in range(n * 10, (n + 1) * 10):
            dt = drive.frames.dt[k]
            state = jnp.asarray(reference.x, jnp.float32)
            reference.F = np.asarray(physics.motion_jacobian(state, u[k], dt), np.float64)
            reference.Q = np.diag(q * dt)
            reference.predict(u=(u[k], dt))
        if drive.gnss.available[n]:
            reference.update(
                drive.gnss.z[n].astype(np.float64),
                HJacobian=lambda _x: np.eye(4),
                Hx=lambda x: x,
                R=np.diag(drive.gnss.std[n].astype(np.float64) ** 2),
                residual=lambda a, b: np.asarray(physics.innovation(a, b), np.float64),
            )
            reference.x[3] = physics.wrap_angle(reference.x[3])
        np.testing.assert_allclose(out.updated[n], reference.x, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(out.covariance[n], reference.P, rtol=1e-4, atol=1e-7)


def test_covariance_stays_symmetric_positive_definite_over_long_gappy_run(jitted_run):
    drive = synthetic_drive(600, seed=4)
    rng = np.random.default_rng(0)
    available = drive.gnss.available & (rng.uniform(size=600) > 0.3)
    available[100:250] = False  # a 30 s outage
    z = drive.gnss.z.copy()
    z[rng.uniform(size=600) < 0.3, 3] = np.nan  # heading often missing
    std = drive.gnss.std.copy()
    std[rng.uniform(size=600) < 0.1] = np.nan  # std sometimes unreported
    drive = drive._replace(gnss=drive.gnss._replace(available=available, z=z, std=std))
    for params in (ekf.paper_params(), ekf.tuned_initial_params()):
        _, out = jitted_run(params, ekf.init_carry(params, drive.initial_state), _cycles(drive))
        cov = np.asarray(out.covariance, np.float64)
        assert np.all(np.isfinite(cov)) and np.all(np.isfinite(out.predicted))
        np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))
        assert np.linalg.eigvalsh(cov).min() > 0
        # The outage grows the position variance; updates shrink it again.
        assert cov[249, 0, 0] > 10 * cov[99, 0, 0] and cov[-1, 0, 0] < cov[249, 0, 0]


def test_unobserved_component_is_not_updated(jitted_run):
    """A NaN heading must leave heading (and, H = I, its correlations aside) as
    predicted: the same as a filter run with that row removed."""
    drive = synthetic_drive(3, seed=5)
    z = drive.gnss.z.copy()
    z[:, 3] = np.nan
    drive = drive._replace(gnss=drive.gnss._replace(z=z, available=np.ones(3, bool)))
    params = ekf.paper_params()
    carry = ekf.init_carry(params, drive.initial_state)
    _, out = jitted_run(params, carry, _cycles(drive))
    assert np.all(np.isfinite(out.updated)) and not out.accepted[:, 3].any()

    # Reference: the reduced update with rows x, y, v only.
    x_pred = np.asarray(out.predicted[0, -1], np.float64)
    _, cov = ekf.predict(params, carry, jax.tree.map(lambda a: a[0], _cycles(drive).frames))
    p = np.asarray(cov, np.float64)
    h = np.eye(4)[:3]
    rr = np.diag(drive.gnss.std[0, :3].astype(np.float64) ** 2)
    k_gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + rr)
    expected = x_pred + k_gain @ (drive.gnss.z[0, :3] - x_pred[:3])
    np.testing.assert_allclose(out.updated[0], expected, rtol=1e-5, atol=1e-5)


def test_gradients_are_finite_with_missing_data():
    drive = synthetic_drive(10, seed=6, batch=2)
    z = drive.gnss.z.copy()
    z[..., ::2, 3] = np.nan
    std = drive.gnss.std.copy()
    std[..., 1::3, :] = np.nan
    drive = drive._replace(gnss=drive.gnss._replace(z=z, std=std))
    loss = fit_ekf.make_loss(default.get_loss_config(), gate_softness=1.0)
    grads = jax.jit(jax.grad(loss))(ekf.tuned_initial_params(), drive)
    for g in grads:
        assert np.all(np.isfinite(g))
    assert np.abs(grads.log_process_std).sum() > 0 and np.abs(grads.log_inflation).sum() > 0


def test_motion_jacobian_equals_jacfwd():
    state = jnp.array([3.0, -2.0, 7.0, 2.5])
    u = jnp.array([6.0, 0.4, 0.3])
    dt = jnp.array(0.01)
    expected = jax.jacfwd(physics.motion_step)(state, u, dt)
    np.testing.assert_allclose(physics.motion_jacobian(state, u, dt), expected, atol=1e-6)


def test_gate_rejects_an_outlier_and_keeps_good_components():
    params = ekf.tuned_initial_params()
    x_pred = jnp.array([10.0, 20.0, 5.0, 0.1])
    cov = jnp.diag(jnp.array([0.25, 0.25, 0.01, 1e-4]))
    z = jnp.array([10.3, 80.0, 5.05, 0.1])  # y is 60 m off
    gnss = schema.GnssEpochs(
        z=z, std=jnp.full(4, 0.5), num_satellites=jnp.array(12.0), dop=jnp.array(1.0),
        solution_type=jnp.array(int(schema.SolutionType.SINGLE)), available=jnp.array(True),
        latency=jnp.array(0.0),
    )
    x, _, accepted, _, _, _ = ekf.update(params, x_pred, cov, gnss)
    np.testing.assert_array_equal(accepted, [True, False, True, True])
    assert abs(float(x[1]) - 20.0) < 1e-3  # uncorrelated prior: y untouched
    assert 10.0 < float(x[0]) < 10.3
    x_open, _, accepted_open, _, _, _ = ekf.update(ekf.paper_params(), x_pred, cov, gnss)
    assert accepted_open.all() and float(x_open[1]) > 30.0


def test_inflation_and_floor_follow_the_solution_type():
    params = ekf.tuned_initial_params()._replace(
        log_inflation=jnp.zeros((ekf.NUM_TYPE_ROWS, 4)).at[2].set(jnp.log(3.0)),
        log_floor=jnp.full((ekf.NUM_TYPE_ROWS, 4), jnp.log(0.4)),
    )
    def variance(solution_type, std):
        gnss = schema.GnssEpochs(
            z=jnp.zeros(4), std=std, num_satellites=jnp.array(9.0), dop=jnp.array(1.0),
            solution_type=jnp.array(solution_type), available=jnp.array(True),
            latency=jnp.array(0.0),
        )
        return ekf.measurement_variance(params, gnss)

    single = int(schema.SolutionType.SINGLE)  # row 2
    np.testing.assert_allclose(variance(single, jnp.full(4, 1.0)), 9.0 + 0.16, rtol=1e-5)
    np.testing.assert_allclose(variance(4, jnp.full(4, 1.0)), 1.0 + 0.16, rtol=1e-5)
    fallback = np.exp(2 * np.asarray(params.log_fallback_std))
    np.testing.assert_allclose(
        variance(4, jnp.array([np.nan, 0.0, -1.0, 1.0])),
        [fallback[0] + 0.16, fallback[1] + 0.16, fallback[2] + 0.16, 1.16], rtol=1e-5,
    )


# The fits of two tests share these settings and shapes (8 drives of 50 cycles), so their
# compiled step is one program: the second finds it in the persistent compilation cache.
_FIT_SETTINGS = fit_ekf.FitSettings(steps=20, batch_size=8, learning_rate=0.1)


def test_fit_reduces_the_loss_and_is_reproducible():
    drive = synthetic_drive(50, seed=7, batch=8)
    settings = _FIT_SETTINGS
    loss_config = default.get_loss_config()
    fitted, history = fit_ekf.fit([drive], loss_config, settings, log_every=4)
    again, _ = fit_ekf.fit([drive], loss_config, settings, log_every=4)
    for a, b in zip(fitted, again, strict=True):
        np.testing.assert_array_equal(a, b)
    loss = jax.jit(fit_ekf.make_loss(loss_config, None))
    assert float(loss(fitted, drive)) < float(loss(ekf.tuned_initial_params(), drive))
    assert history[-1][1] < history[0][1]


def test_ekf_loss_config_takes_the_baselines_huber_delta():
    config = default.get_config()
    config.baselines.ekf_huber_delta = 0.5
    loss = fit_ekf.ekf_loss_config(config)
    assert loss.huber_delta == 0.5
    assert config.loss.huber_delta == default.get_loss_config().huber_delta  # untouched
    assert tuple(loss.beta) == tuple(config.loss.beta)


def test_params_round_trip_through_json(tmp_path):
    params = ekf.tuned_initial_params()
    path = str(tmp_path / "ekf.json")
    ekf.save_params(params, path, {"note": "test"})
    for a, b in zip(params, ekf.load_params(path), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_method_runs_batched_like_the_single_vehicle_run(jitted_run):
    drive = synthetic_drive(6, seed=8, batch=3)
    est = run_method(ekf.paper_method(), drive)
    params = ekf.paper_params()
    single = functools.partial(jax.tree.map, lambda a: a[1])
    one = single(drive)
    _, out = jitted_run(params, ekf.init_carry(params, one.initial_state), _cycles(one))
    np.testing.assert_allclose(est.updated[1], out.updated, atol=1e-5)
    np.testing.assert_allclose(est.predicted[1], out.predicted, atol=1e-5)


def test_latency_compensated_fix_is_compared_with_the_interpolated_earlier_state():
    """A fix 0.085 s old (8.5 steps) is compared with the state interpolated between the
    predictions then, and its correction applied to the current state; the paper's EKF
    compares it with the current prediction."""
    drive = synthetic_drive(3, r=20, seed=2)
    cycles = _cycles(drive)
    params = ekf.paper_params()._replace(compensate_latency=jnp.ones(()))
    carry = ekf.init_carry(params, jnp.asarray(drive.initial_state))
    one = jax.tree.map(lambda a: a[0], cycles)
    predicted, _ = ekf.predict(params, carry, one.frames)
    latency = 0.085
    at_fix = 0.5 * (predicted[20 - 1 - 8] + predicted[20 - 1 - 9])  # dt = 0.01 s
    gnss = one.gnss._replace(z=at_fix, available=jnp.array(True), latency=jnp.array(latency))
    one = one._replace(gnss=gnss)  # a perfect fix, 8.5 steps old
    _, out = ekf.cycle(params, carry, one)
    np.testing.assert_allclose(out.updated, predicted[-1], atol=1e-4)  # zero innovation
    _, paper = ekf.cycle(ekf.paper_params(), carry, one)
    assert np.abs(np.asarray(paper.updated - predicted[-1]))[:2].max() > 1e-3
    # The tuned EKF compensates; a latency of 0 gives the current prediction's innovation.
    tuned = ekf.tuned_initial_params()
    assert float(tuned.compensate_latency) == 1.0
    assert float(ekf.paper_params().compensate_latency) == 0.0
    _, zero = ekf.cycle(params, carry, one._replace(gnss=gnss._replace(latency=jnp.array(0.0))))
    np.testing.assert_allclose(zero.updated, paper.updated, atol=1e-5)


def _epoch(z, dop, sats=12.0, std=0.5):
    return schema.GnssEpochs(
        z=jnp.asarray(z, jnp.float32), std=jnp.full(4, std), num_satellites=jnp.array(sats),
        dop=jnp.array(dop), solution_type=jnp.array(int(schema.SolutionType.RTK_FIXED)),
        available=jnp.array(True), latency=jnp.array(0.0),
    )


@pytest.mark.parametrize(("dop", "sats"), [(99.99, 12.0), (1.0, 3.0)])
def test_geometry_gate_rejects_fixes_flagged_as_not_measured(dop, sats):
    """A fix whose own flags say there was no geometry (DOP 99.99, or 3 satellites) is no
    measurement for the tuned EKF, whatever std it reports, and does not count towards a
    reset; the paper's EKF takes it."""
    x_pred = jnp.array([10.0, 20.0, 5.0, 0.1])
    cov = jnp.diag(jnp.array([0.25, 0.25, 0.01, 1e-4]))
    gnss = _epoch([10.3, 20.2, 5.05, 0.1], dop, sats, std=0.01)  # "RTK fixed, 1 cm"
    tuned = ekf.tuned_initial_params()
    x, cov_after, accepted, rejected, _, _ = ekf.update(tuned, x_pred, cov, gnss,
                                                  rejected=jnp.full(4, 100.0))
    assert not accepted.any()
    np.testing.assert_allclose(x, x_pred, atol=1e-6)
    np.testing.assert_array_equal(rejected, 100.0)  # neither counted nor a reset
    np.testing.assert_allclose(cov_after, cov, atol=1e-7)
    x_paper, _, accepted_paper, _, _, _ = ekf.update(ekf.paper_params(), x_pred, cov, gnss)
    assert accepted_paper.all() and float(x_paper[0]) > 10.2
    # Unreported flags (NaN) do not count against a fix.
    _, _, accepted_nan, _, _, _ = ekf.update(tuned, x_pred, cov, _epoch([10.3, 20.2, 5.05, 0.1],
                                                                  np.nan, np.nan))
    assert accepted_nan.all()


def _tunnel_drive(num_cycles=200, start=15, end=140, stale_dop=99.99):
    """A car accelerating from 8 to ~18 m/s and back on a straight road, 5 Hz fixes; in
    the tunnel (epochs start..end) the receiver repeats its last fix (position, speed,
    heading, "RTK fixed, 2 cm") with DOP ``stale_dop``, while the chassis keeps measuring.
    The chassis' acceleration has a 0.2 m/s^2 bias (a grade), so the integrated speed
    drifts by ~5 m/s over the 25 s tunnel."""
    drive = synthetic_drive(num_cycles, r=20, seed=11)
    t = np.arange(num_cycles * 20) * 0.01
    speed = (8.0 + 10.0 * np.sin(np.pi * t / t[-1])).astype(np.float32)
    accel = np.gradient(speed, 0.01).astype(np.float32)
    x = np.cumsum(speed * 0.01)
    truth = np.stack([x, np.zeros_like(x), speed, np.zeros_like(x)], -1).astype(np.float32)
    imu = drive.frames.imu.copy()
    imu[:, 5] = 0.0
    chassis = drive.frames.chassis.copy()
    chassis[:, 0] = speed
    chassis[:, 1:5] = speed[:, None]
    chassis[:, 7] = accel + 0.2
    chassis[:, 9] = 0.0
    epochs = truth[19::20].copy()
    z = epochs + np.random.default_rng(0).normal(0, 1, epochs.shape) * [0.02, 0.02, 0.02, 1e-3]
    dop = np.full(num_cycles, 1.0, np.float32)
    z[start:end] = z[start - 1]
    dop[start:end] = stale_dop
    gnss = drive.gnss._replace(
        z=z.astype(np.float32), std=np.tile(np.float32([0.02, 0.02, 0.05, 0.005]), (num_cycles, 1)),
        dop=dop, available=np.ones(num_cycles, bool),
        solution_type=np.full(num_cycles, int(schema.SolutionType.RTK_FIXED), np.int32),
    )
    return drive._replace(frames=drive.frames._replace(imu=imu, chassis=chassis), gnss=gnss,
                          truth=truth, initial_state=np.float32([0.0, 0.0, 8.0, 0.0]))


@pytest.mark.parametrize("stale_dop", [99.99, np.nan])
def test_speed_holds_through_a_tunnel_of_stale_fixes(stale_dop):
    """Through 25 s of stale fixes (flagged by DOP 99.99, or, from a logger reporting no
    DOP, not flagged at all) the tuned EKF's speed follows the car, is never reset to the
    stale fix's speed, and after the tunnel the speed agrees with GNSS again."""
    drive = _tunnel_drive(stale_dop=stale_dop)
    params = ekf.tuned_initial_params()
    _, out = jax.jit(ekf.run)(params, ekf.init_carry(params, drive.initial_state),
                              _cycles(drive))
    truth_v = np.asarray(schema.epoch_truth(drive))[:, 2]
    error = np.abs(np.asarray(out.updated[:, 2]) - truth_v)
    stale_v = float(drive.gnss.z[14, 2])
    assert np.abs(truth_v[120:140] - stale_v).min() > 5.0  # the stale speed is far off
    assert error[15:140].max() < 1.5, error[15:140].max()
    assert error[150:].max() < 0.3
    # The paper's EKF takes the stale speed (the behaviour the tuned EKF avoids).
    _, paper = jax.jit(ekf.run)(ekf.paper_params(),
                                ekf.init_carry(ekf.paper_params(), drive.initial_state),
                                _cycles(drive))
    assert np.abs(np.asarray(paper.updated[130:140, 2]) - truth_v[130:140]).max() > 5.0


def test_reset_does_not_take_a_speed_that_disagrees_with_the_chassis():
    """After the timeout, a plausible-looking fix (DOP 1) is reset to only in the
    components that pass the plausibility checks: its speed, 9 m/s off the chassis', not."""
    params = ekf.tuned_initial_params()
    x_pred = jnp.array([0.0, 0.0, 5.0, 0.1])
    cov = jnp.diag(jnp.array([0.01, 0.01, 0.001, 1e-5]))
    gnss = _epoch([30.0, 0.0, 14.0, 0.1], 1.0)
    x, _, accepted, _, _, _ = ekf.update(params, x_pred, cov, gnss, rejected=jnp.full(4, 30.0),
                                   speed_reference=jnp.array(5.2))
    np.testing.assert_array_equal(accepted, [True, True, False, True])  # x: a reset
    assert float(x[0]) > 29.0 and abs(float(x[2]) - 5.0) < 0.3


def test_fallback_std_and_unknown_type_are_fitted_for_receivers_reporting_no_std():
    """A mixture of a receiver reporting std and a logger reporting none (NaN std,
    UNKNOWN type, no DOP or satellites, its own latency): the fallback std and the
    UNKNOWN row get gradients and move towards the logger's real 2 m noise."""
    def imperfect(drive):  # dead reckoning that drifts: a 4 % speed scale, a gyro bias
        chassis, imu = drive.frames.chassis.copy(), drive.frames.imu.copy()
        chassis[..., schema.CHASSIS_SPEED] *= 1.04
        imu[..., schema.IMU_GZ] += 0.03
        return drive._replace(frames=drive.frames._replace(chassis=chassis, imu=imu))

    reporting = imperfect(synthetic_drive(50, seed=12, batch=4))
    logger = imperfect(synthetic_drive(50, seed=13, batch=4))
    rng = np.random.default_rng(3)
    truth = np.asarray(schema.epoch_truth(logger))
    z = truth + rng.normal(0, 1, truth.shape) * np.float32([2.0, 2.0, 0.1, 0.02])
    nan = np.full(logger.gnss.available.shape, np.nan, np.float32)
    logger = logger._replace(gnss=logger.gnss._replace(
        z=z.astype(np.float32), std=np.full(z.shape, np.nan, np.float32), dop=nan,
        num_satellites=nan, latency=np.full(nan.shape, 0.1, np.float32),
        solution_type=np.full(nan.shape, int(schema.SolutionType.UNKNOWN), np.int32)))
    mixed = schema.stack_drives([jax.tree.map(lambda a, i=i: a[i], d)
                                 for d in (reporting, logger) for i in range(4)])
    # float32, not a weak-typed jnp value: that would make the fit's step another program.
    start = ekf.tuned_initial_params()._replace(
        log_fallback_std=np.log(np.full(4, 20.0, np.float32)))
    fitted, _ = fit_ekf.fit([mixed], default.get_loss_config(), _FIT_SETTINGS, initial=start,
                            log_every=10)
    # Adam moves exactly the entries whose gradient was ever non-zero.
    assert np.all(np.asarray(fitted.log_fallback_std[:2]) != np.asarray(start.log_fallback_std[:2]))
    assert np.all(np.asarray(fitted.log_inflation[0, :2])
                  != np.asarray(start.log_inflation[0, :2]))  # row 0: UNKNOWN
    sigma = np.sqrt(ekf.measurement_variance(fitted, jax.tree.map(lambda a: a[5, 0],
                                                                  mixed.gnss)))
    assert 0.5 < sigma[0] < 12.0, sigma  # from 20 m towards the logger's 2 m


def test_truncated_or_changed_params_file_is_detected(tmp_path):
    from jaxfuse import integrity

    path = tmp_path / "ekf.json"
    ekf.save_params(ekf.tuned_initial_params(), path)
    text = path.read_bytes()
    path.write_bytes(text[: len(text) // 2])
    with pytest.raises(integrity.DamagedFileError, match=r"ekf\.json"):
        ekf.load_params(path)
    path.write_bytes(text.replace(b"-1.6094", b"-1.5094", 1))  # one value changed
    with pytest.raises(integrity.DamagedFileError, match="digest"):
        ekf.load_params(path)


@pytest.mark.parametrize(("dop", "recovers"), [(1.2, True), (99.99, False)])
def test_gate_timeout_resets_to_plausible_fixes_only(dop, recovers):
    """A state 60 m off rejects every fix; after the timeout it resets to plausible fixes,
    but never to fixes flagged as dead-reckoned or stale (DOP 99.99)."""
    drive = synthetic_drive(40, r=20, seed=3)
    gnss = drive.gnss._replace(
        available=np.ones(40, bool),
        z=np.asarray(schema.epoch_truth(drive)),
        std=np.full((40, 4), 0.05, np.float32),
        dop=np.full(40, dop, np.float32),
    )
    cycles = _cycles(drive._replace(gnss=gnss))
    params = ekf.tuned_initial_params()
    start = jnp.asarray(drive.initial_state).at[0].add(60.0)
    _, out = ekf.run(params, ekf.init_carry(params, start), cycles)
    error = np.abs(np.asarray(out.updated[:, 0]) - np.asarray(gnss.z[:, 0]))
    assert error[10] > 50.0  # gated out at first
    assert (error[-1] < 0.5) == recovers


def _logger_drive(num_cycles=300, sigma=0.5, seed=21):
    """A logger reporting no std, DOP, satellites or solution type, with white noise of
    ``sigma`` m on position (0.1 m/s, 0.02 rad on speed and heading), fixes every 0.2 s,
    and dead reckoning with a 2 % speed scale error and a 0.01 rad/s gyro bias."""
    drive = synthetic_drive(num_cycles, r=20, seed=seed)
    chassis, imu = drive.frames.chassis.copy(), drive.frames.imu.copy()
    chassis[..., schema.CHASSIS_SPEED] *= 1.02  # dead reckoning that drifts
    imu[..., schema.IMU_GZ] += 0.01
    drive = drive._replace(frames=drive.frames._replace(chassis=chassis, imu=imu))
    truth = np.asarray(schema.epoch_truth(drive))
    rng = np.random.default_rng(seed)
    z = truth + rng.normal(0, 1, truth.shape) * np.float32([sigma, sigma, 0.1, 0.02])
    nan = np.full(num_cycles, np.nan, np.float32)
    return drive._replace(gnss=drive.gnss._replace(
        z=z.astype(np.float32), std=np.full(z.shape, np.nan, np.float32), dop=nan,
        num_satellites=nan, available=np.ones(num_cycles, bool),
        solution_type=np.full(num_cycles, int(schema.SolutionType.UNKNOWN), np.int32)))


def _estimated_sigma(params, carry, gnss):
    prior = ekf.measurement_variance(params, jax.tree.map(lambda a: a[-1], gnss))
    return np.sqrt(np.asarray(ekf.adaptive_variance(params, carry.noise, prior)))


def test_adaptive_noise_converges_to_the_noise_of_a_receiver_reporting_no_std(jitted_run):
    """From the fallback's 5 m, the adaptive estimate finds the logger's 0.5 m within a
    factor 1.5, and the filter then beats the one with the fixed fallback."""
    drive = _logger_drive()
    params = ekf.tuned_initial_params()
    assert float(params.adaptive_noise) == 1.0
    carry, out = jitted_run(params, ekf.init_carry(params, drive.initial_state),
                            _cycles(drive))
    sigma = _estimated_sigma(params, carry, drive.gnss)
    assert np.all((sigma[:2] > 0.5 / 1.5) & (sigma[:2] < 0.5 * 1.5)), sigma
    assert np.all(np.isfinite(np.asarray(out.covariance)))
    fixed = params._replace(adaptive_noise=jnp.zeros(()))
    _, out_fixed = jitted_run(fixed, ekf.init_carry(fixed, drive.initial_state),
                              _cycles(drive))
    truth = np.asarray(schema.epoch_truth(drive))[150:, :2]
    def rmse(o):
        return np.sqrt(np.mean((np.asarray(o.updated)[150:, :2] - truth) ** 2))
    assert rmse(out) < 0.8 * rmse(out_fixed), (rmse(out), rmse(out_fixed))
    # Differentiable: the soft-gated loss has finite gradients for its parameters.
    loss = fit_ekf.make_loss(default.get_loss_config(), gate_softness=1.0)
    batched = jax.tree.map(lambda a: np.asarray(a)[None, :60], drive)
    batched = batched._replace(frames=jax.tree.map(lambda a: np.asarray(a)[None, :1200],
                                                   drive.frames),
                               truth=np.asarray(drive.truth)[None, :1200])
    grads = jax.jit(jax.grad(loss))(params, batched)
    for name in ("log_adaptive_epochs", "log_adaptive_prior", "log_adaptive_floor"):
        assert np.all(np.isfinite(getattr(grads, name)))
    assert np.abs(grads.log_adaptive_epochs[:2]).sum() > 0


def test_adaptive_noise_ignores_a_gated_outlier(jitted_run):
    """A single 500 m outlier is gated out and leaves the noise estimate as it was before
    it (the other components take their sample as usual)."""
    drive = _logger_drive(num_cycles=201)
    z = drive.gnss.z.copy()
    z[200, 0] += 500.0
    spiked = drive._replace(gnss=drive.gnss._replace(z=z))
    params = ekf.tuned_initial_params()
    before, _ = jitted_run(params, ekf.init_carry(params, drive.initial_state),
                           jax.tree.map(lambda a: a[:200], _cycles(drive)))
    carry, out = jitted_run(params, ekf.init_carry(params, drive.initial_state),
                            _cycles(spiked))
    assert not bool(out.accepted[200, 0]) and bool(out.accepted[200, 1])
    for after, then in zip(carry.noise, before.noise, strict=True):
        np.testing.assert_allclose(after[0], then[0], rtol=1e-6)
        assert float(after[1]) != float(then[1]) or float(after[1]) == 0.0
    sigma = _estimated_sigma(params, carry, spiked.gnss)
    assert sigma[0] < 0.75, sigma


def test_adaptive_noise_leaves_reported_std_and_the_paper_ekf_as_they_were(jitted_run):
    """Where the receiver reports a std, adaptation changes nothing; the paper's EKF has
    it off and uses its fallback std as it is."""
    drive = synthetic_drive(80, seed=22)  # reports 0.5 everywhere
    on = ekf.tuned_initial_params()
    off = on._replace(adaptive_noise=jnp.zeros(()))
    carry, out_on = jitted_run(on, ekf.init_carry(on, drive.initial_state), _cycles(drive))
    _, out_off = jitted_run(off, ekf.init_carry(off, drive.initial_state), _cycles(drive))
    np.testing.assert_array_equal(out_on.updated, out_off.updated)
    np.testing.assert_array_equal(out_on.covariance, out_off.covariance)
    np.testing.assert_array_equal(carry.noise.weight, 0.0)

    paper = ekf.paper_params()
    assert float(paper.adaptive_noise) == 0.0
    logger = _logger_drive(num_cycles=80)
    fallback = np.broadcast_to(np.exp(np.asarray(paper.log_fallback_std)), logger.gnss.z.shape)
    explicit = logger._replace(gnss=logger.gnss._replace(std=fallback.astype(np.float32)))
    _, out_nan = jitted_run(paper, ekf.init_carry(paper, logger.initial_state), _cycles(logger))
    _, out_explicit = jitted_run(paper, ekf.init_carry(paper, logger.initial_state),
                                 _cycles(explicit))
    np.testing.assert_allclose(out_nan.updated, out_explicit.updated, rtol=1e-6, atol=1e-6)


def test_adaptive_noise_is_finite_batched_on_garbage():
    drive = synthetic_drive(30, seed=23, batch=2)
    z = drive.gnss.z.copy()
    z[0, 5] = 1e30
    z[1, 7, :2] = -3e38
    std = np.full(z.shape, np.nan, np.float32)
    std[1, 10] = np.inf
    drive = drive._replace(gnss=drive.gnss._replace(z=z, std=std))
    params = ekf.tuned_initial_params()

    def one(initial_state, cycles):
        return ekf.run(params, ekf.init_carry(params, initial_state), cycles)

    carry, out = jax.jit(jax.vmap(one))(jnp.asarray(drive.initial_state), _cycles(drive))
    for leaf in jax.tree.leaves((carry, out)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float32)))


def test_gyro_bias_estimate_holds_the_heading_through_an_outage(jitted_run):
    """A gyro 0.004 rad/s off, 250 s of fixes, then 50 s without: the tuned EKF's bias
    estimate keeps the outage's heading drift to a fraction of the 0.2 rad it is without."""
    drive = synthetic_drive(1500, seed=14)
    imu = drive.frames.imu.copy()
    imu[..., schema.IMU_GZ] += 0.004
    std = drive.gnss.std.copy()
    std[..., 3] = 0.02
    available = drive.gnss.available.copy()
    available[1250:] = False
    drive = drive._replace(frames=drive.frames._replace(imu=imu),
                           gnss=drive.gnss._replace(std=std, available=available))
    errors = {}
    for switch in (0.0, 1.0):
        params = ekf.tuned_initial_params()._replace(yaw_rate_bias=jnp.asarray(switch))
        final, out = jitted_run(params, ekf.init_carry(params, drive.initial_state),
                                _cycles(drive))
        heading = physics.wrap_angle(out.updated[-1, 3] - drive.truth[-1, 3])
        errors[switch] = abs(float(heading))
        if switch:
            assert float(final.yaw_rate_bias) == pytest.approx(0.004, rel=0.1)
        else:
            assert float(final.yaw_rate_bias) == 0.0
    assert errors[0.0] > 0.15 and errors[1.0] < 0.3 * errors[0.0]


def test_speed_scale_estimate_holds_the_position_through_an_outage(jitted_run):
    """Wheels reading 3 % slow, 250 s of fixes, then 50 s without: the tuned EKF learns
    the scale from the GNSS speeds and the outage's along-track drift (12 m without the
    estimate) shrinks to a fraction."""
    drive = synthetic_drive(1500, seed=15)
    chassis = drive.frames.chassis.copy()
    chassis[..., schema.CHASSIS_SPEED] /= 1.03
    chassis[..., schema.CHASSIS_WHEELS] /= 1.03
    available = drive.gnss.available.copy()
    available[1250:] = False
    drive = drive._replace(frames=drive.frames._replace(chassis=chassis),
                           gnss=drive.gnss._replace(available=available))
    errors = {}
    for switch in (0.0, 1.0):
        params = ekf.tuned_initial_params()._replace(speed_scale=jnp.asarray(switch))
        final, out = jitted_run(params, ekf.init_carry(params, drive.initial_state),
                                _cycles(drive))
        errors[switch] = float(np.linalg.norm(out.updated[-1, :2] - drive.truth[-1, :2]))
        if switch:
            assert float(final.speed_scale) == pytest.approx(1.03, abs=0.003)
        else:
            assert float(final.speed_scale) == 1.0
    assert errors[0.0] > 8.0 and errors[1.0] < 0.3 * errors[0.0]


@pytest.mark.parametrize("legacy_format", sorted(ekf.LEGACY_FORMATS))
def test_legacy_params_record_loads_with_defaults(tmp_path, legacy_format):
    from jaxfuse import integrity

    lacking = ekf.LEGACY_FORMATS[legacy_format]
    params = ekf.tuned_initial_params()
    arrays = {k: np.asarray(v) for k, v in params._asdict().items() if k not in lacking}
    path = tmp_path / "old.json"
    integrity.write_json_record(path, legacy_format, arrays, {})
    loaded = ekf.load_params(path)
    # As it was fitted: no gyro bias estimate where the record lacks it; the adaptive
    # noise, the standstill hold and the speed scale estimate on, as tuned.
    expected = params._replace(yaw_rate_bias=jnp.asarray(
        0.0 if "yaw_rate_bias" in lacking else 1.0, jnp.float32))
    for a, b in zip(expected, loaded, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(integrity.DamagedFileError):
        ekf.load_params(path)


def test_the_tuned_ekfs_position_covariance_does_not_grow_at_a_standstill():
    """One cycle stopped: the position's process noise accrues only while moving with the
    standstill switch (the tuned EKF), over every frame without it (the paper's)."""
    drive = synthetic_drive(num_cycles=2, seed=4)
    chassis = np.array(drive.frames.chassis)
    chassis[:, :5] = 0.0
    frames = jax.tree.map(lambda a: jnp.asarray(a[:20]),
                          drive.frames._replace(chassis=chassis))
    growth = {}
    for switch in (0.0, 1.0):
        params = ekf.tuned_initial_params()._replace(standstill_hold=jnp.asarray(switch))
        carry = ekf.init_carry(params, jnp.asarray(drive.initial_state))
        _, cov = ekf.predict(params, carry, frames)
        growth[switch] = float(cov[0, 0] - carry.covariance[0, 0])
    assert growth[0.0] > 0.005 and 0.0 <= growth[1.0] < 0.1 * growth[0.0]


def test_a_course_pointing_backwards_while_reversing_is_turned_with_the_chassis_switch():
    """A single antenna's course over ground while the chassis says the car reverses at
    2 m/s points pi from the car's heading: the tuned EKF takes it as the heading, the
    paper's (no chassis speed) as a heading pi off."""
    gnss = schema.GnssEpochs(
        z=jnp.array([0.0, 0.0, 2.0, 0.3 + np.pi - 2 * np.pi]), std=jnp.full(4, jnp.nan),
        num_satellites=jnp.asarray(12.0), dop=jnp.asarray(1.0),
        solution_type=jnp.asarray(int(schema.SolutionType.SINGLE)),
        available=jnp.asarray(True), latency=jnp.zeros(()))
    x_pred = jnp.array([0.0, 0.0, -2.0, 0.3])
    cov = jnp.diag(jnp.array([1.0, 1.0, 0.1, 0.01]))
    headings = {}
    for switch in (0.0, 1.0):
        params = ekf.tuned_initial_params()._replace(chassis_speed=jnp.asarray(switch),
                                                     gate=jnp.full(4, ekf.GATE_OPEN))
        x, *_ = ekf.update(params, x_pred, cov, gnss, speed_reference=jnp.asarray(-2.0))
        headings[switch] = float(physics.wrap_angle(x[3] - 0.3))
    assert abs(headings[1.0]) < 1e-3 and abs(headings[0.0]) > 0.5


def test_position_share_is_the_gains_weight_on_the_position_fix():
    """r' K_pp r / r' r: with an uncorrelated prior of variance p and a fix of variance s
    it is p / (p + s) whatever the other components measured."""
    p, s = 4.0, 1.0
    gain = jnp.diag(jnp.array([p / (p + s)] * 2 + [0.9, 0.9])).at[0, 3].set(5.0)
    share = ekf.position_share(gain, jnp.array([1.0, -2.0, 0.3, 0.1]), jnp.ones(4))
    np.testing.assert_allclose(share, p / (p + s), rtol=1e-6)
    assert float(ekf.position_share(gain, jnp.array([1.0, -2.0, 0.3, 0.1]),
                                    jnp.array([1.0, 0.0, 1.0, 1.0]))) == 0.0
    # A full update: the share from the returned gain equals the one computed by hand.
    params = ekf.tuned_initial_params()
    cov = jnp.array([[4.0, 1.0, 0, 0.01], [1.0, 3.0, 0, 0.02], [0, 0, 0.04, 0],
                     [0.01, 0.02, 0, 0.01]])
    gnss = schema.GnssEpochs(
        z=jnp.array([11.0, 19.0, 5.1, 0.12]), std=jnp.array([1.0, 1.0, 0.1, 0.02]),
        num_satellites=jnp.array(12.0), dop=jnp.array(1.0),
        solution_type=jnp.array(int(schema.SolutionType.SINGLE)), available=jnp.array(True),
        latency=jnp.array(0.0))
    x_pred = jnp.array([10.0, 20.0, 5.0, 0.1])
    *_, share = ekf.update(params, x_pred, cov, gnss)
    variance = np.asarray(ekf.measurement_variance(params, gnss), np.float64)
    k = np.asarray(cov, np.float64) @ np.linalg.inv(np.asarray(cov, np.float64)
                                                   + np.diag(variance))
    r = np.array([1.0, -1.0])
    expected = r @ k[:2, :2] @ r / (r @ r)
    assert 0.5 < expected < 1.0
    np.testing.assert_allclose(share, expected, rtol=1e-4)


def test_position_gain_is_the_weight_given_each_accepted_fix(jitted_run):
    drive = synthetic_drive(30, seed=6)
    drive = drive._replace(gnss=drive.gnss._replace(latency=np.zeros(30, np.float32)))
    params = ekf.tuned_initial_params()
    cycles = _cycles(drive)
    _, out = jitted_run(params, ekf.init_carry(params, drive.initial_state), cycles)
    gain = np.asarray(out.position_gain)
    accepted = np.asarray(out.accepted[:, 0] & out.accepted[:, 1])
    assert accepted.sum() > 10 and np.all(gain[~accepted] == 0.0)
    assert 0.0 < gain[accepted].min() and gain.max() < 1.0
    np.testing.assert_allclose(
        ekf.position_gains(params, jnp.asarray(drive.initial_state), cycles), gain, atol=1e-6)
    # A start said to be 5 m off takes the first fixes harder.
    vague = params._replace(log_initial_std=jnp.log(jnp.array([5.0, 5.0, 0.3, 0.03])))
    uncertain = ekf.position_gains(vague, jnp.asarray(drive.initial_state), cycles)
    first = np.flatnonzero(accepted)[0]
    assert float(uncertain[first]) > gain[first] + 0.1
