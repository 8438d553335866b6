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
    )
    x, _, accepted, _ = ekf.update(params, x_pred, cov, gnss)
    np.testing.assert_array_equal(accepted, [True, False, True, True])
    assert abs(float(x[1]) - 20.0) < 1e-3  # uncorrelated prior: y untouched
    assert 10.0 < float(x[0]) < 10.3
    x_open, _, accepted_open, _ = ekf.update(ekf.paper_params(), x_pred, cov, gnss)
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


def test_fit_reduces_the_loss_and_is_reproducible():
    drive = synthetic_drive(25, seed=7, batch=8)
    settings = fit_ekf.FitSettings(steps=12, batch_size=4, learning_rate=0.05)
    loss_config = default.get_loss_config()
    fitted, history = fit_ekf.fit([drive], loss_config, settings, log_every=4)
    again, _ = fit_ekf.fit([drive], loss_config, settings, log_every=4)
    for a, b in zip(fitted, again, strict=True):
        np.testing.assert_array_equal(a, b)
    loss = jax.jit(fit_ekf.make_loss(loss_config, None))
    assert float(loss(fitted, drive)) < float(loss(ekf.tuned_initial_params(), drive))
    assert history[-1][1] < history[0][1]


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


def test_delayed_fix_innovation_uses_the_prediction_at_the_fix_time():
    """A fix that lags by L steps is compared with the prediction L steps before the epoch
    and its correction applied to the current state."""
    drive = synthetic_drive(3, r=20, seed=2)
    cycles = _cycles(drive)
    params = ekf.paper_params()
    carry = ekf.init_carry(params, jnp.asarray(drive.initial_state))
    one = jax.tree.map(lambda a: a[0], cycles)
    one = one._replace(gnss=one.gnss._replace(available=jnp.array(True)))
    predicted, _ = ekf.predict(params, carry, one.frames)
    lagged = predicted[20 - 1 - 8]
    one = one._replace(gnss=one.gnss._replace(z=lagged))  # a perfect, 8-step-old fix
    _, out = ekf.cycle(params, carry, one, delay_steps=8)
    np.testing.assert_allclose(out.updated, predicted[-1], atol=1e-4)  # zero innovation
    _, undelayed = ekf.cycle(params, carry, one)
    assert np.abs(np.asarray(undelayed.updated - predicted[-1]))[:2].max() > 1e-3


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
