"""The paper's equations against hand-computed values, and under jit / vmap / grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfuse import physics

TRANSFORMS = {"eager": lambda f: f, "jit": jax.jit}


@pytest.mark.parametrize("transform", TRANSFORMS.values(), ids=TRANSFORMS.keys())
def test_wrap_angle_to_half_open_interval(transform):
    a = jnp.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 7.0, 2 * np.pi])
    expected = np.array([0.0, -np.pi, -np.pi, -np.pi / 2, np.pi / 2, 7.0 - 2 * np.pi, 0.0])
    np.testing.assert_allclose(transform(physics.wrap_angle)(a), expected, atol=1e-6)


@pytest.mark.parametrize("transform", TRANSFORMS.values(), ids=TRANSFORMS.keys())
def test_motion_step_matches_hand_computation(transform):
    state = jnp.array([1.0, 2.0, 3.0, np.pi / 2])
    u = jnp.array([4.0, 0.5, 0.2])
    out = transform(physics.motion_step)(state, u, jnp.array(0.1))
    # x += cos(pi/2) 4 0.1 = 0; y += sin(pi/2) 4 0.1 = 0.4; v += 0.05; psi += 0.02.
    np.testing.assert_allclose(out, [1.0, 2.4, 3.05, np.pi / 2 + 0.02], atol=1e-6)


def test_motion_step_position_moves_with_control_speed_not_state_speed():
    state = jnp.array([0.0, 0.0, 100.0, 0.0])  # the state speed must not move x
    out = physics.motion_step(state, jnp.array([2.0, 0.0, 0.0]), jnp.array(0.5))
    np.testing.assert_allclose(out, [1.0, 0.0, 100.0, 0.0], atol=1e-6)


def test_motion_step_wraps_heading_and_broadcasts():
    states = jnp.array([[0.0, 0.0, 0.0, 3.1], [0.0, 0.0, 0.0, -3.1]])
    u = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    out = physics.motion_step(states, u, jnp.array([0.1, 0.1]))
    np.testing.assert_allclose(out[:, 3], [3.2 - 2 * np.pi, -3.2 + 2 * np.pi], atol=1e-5)


def test_rollout_equals_sequential_motion_steps():
    rng = np.random.default_rng(0)
    state = jnp.array([3.0, -2.0, 5.0, 3.0])  # near +pi, so the heading wraps inside
    u = jnp.asarray(rng.normal(size=(3, 40, 3)) * [5.0, 1.0, 0.5] + [8.0, 0.0, 0.3], jnp.float32)
    dt = jnp.asarray(rng.uniform(0.008, 0.012, (3, 40)), jnp.float32)

    def step(s, xs):
        s = physics.motion_step(s, *xs)
        return s, s

    _, sequential = jax.vmap(lambda u_, dt_: jax.lax.scan(step, state, (u_, dt_)))(u, dt)
    closed_form = physics.rollout(jnp.broadcast_to(state, (3, 4)), u, dt)
    np.testing.assert_allclose(closed_form, sequential, atol=2e-5)


def test_motion_jacobian_matches_jacfwd():
    state = jnp.array([1.0, 2.0, 3.0, 0.7])
    u, dt = jnp.array([4.0, 0.5, 0.2]), jnp.array(0.1)
    expected = jax.jacfwd(physics.motion_step)(state, u, dt)
    np.testing.assert_allclose(physics.motion_jacobian(state, u, dt), expected, atol=1e-6)


def test_state_difference_wraps_heading_signed():
    a = jnp.array([5.0, 1.0, 2.0, -3.1])
    b = jnp.array([1.0, 3.0, 2.5, 3.1])
    # -3.1 - 3.1 = -6.2 wraps to +0.0832: a small positive error, not ~2 pi.
    np.testing.assert_allclose(
        physics.state_difference(a, b), [4.0, -2.0, -0.5, -6.2 + 2 * np.pi], atol=1e-5
    )


def test_innovation_and_normalization():
    z = jnp.array([10.0, 0.0, 1.0, 0.1])
    x = jnp.array([0.0, 0.0, 1.5, -0.1])
    r = physics.innovation(z, x)
    np.testing.assert_allclose(r, [10.0, 0.0, -0.5, 0.2], atol=1e-6)
    c = jnp.array([5.0, 5.0, 1.0, 0.2])
    np.testing.assert_allclose(
        physics.normalize_innovation(r, c), np.tanh([2.0, 0.0, -0.5, 1.0]), atol=1e-6
    )


def test_gated_update_is_sigmoid_weighted_and_wrapped():
    x = jnp.array([0.0, 1.0, 2.0, 3.0])
    r = jnp.array([2.0, -2.0, 1.0, 0.5])
    o = jnp.array([0.0, 100.0, -100.0, 0.0])
    out = physics.gated_update(x, o, r)
    np.testing.assert_allclose(out, [1.0, -1.0, 2.0, 3.25 - 2 * np.pi], atol=1e-5)


def test_gradients_are_finite_through_every_function():
    def scalar(state, u):
        pred = physics.rollout(state, jnp.broadcast_to(u, (20, 3)), jnp.full(20, 0.01))
        r = physics.innovation(jnp.array([1.0, 1.0, 1.0, 3.14]), pred[-1])
        r_tilde = physics.normalize_innovation(r, jnp.array([5.0, 5.0, 1.0, 0.2]))
        return physics.gated_update(pred[-1], r_tilde, r).sum()

    grads = jax.grad(scalar, argnums=(0, 1))(jnp.array([0.0, 0.0, 5.0, -3.1]), jnp.ones(3))
    assert all(bool(jnp.isfinite(g).all()) for g in grads)
    assert float(jnp.abs(grads[1]).sum()) > 0


@pytest.mark.parametrize("transform", TRANSFORMS.values(), ids=TRANSFORMS.keys())
def test_yaw_rate_bias_integrates_heading_corrections_to_the_bias(transform):
    """A loop with the gyro biased by 0.004 rad/s and heading fixes corrected with gain
    w: the estimate settles on the bias in a few time constants."""
    update = transform(physics.yaw_rate_bias_update)
    bias, error, true_bias, w = 0.0, 0.0, 0.004, 0.4
    dt, speed, rate = np.full(20, 0.01), np.full(20, 10.0), np.zeros(20)
    for _ in range(int(5 * physics.YAW_BIAS_TAU_S / 0.2)):
        error += (true_bias - bias) * 0.2  # drift between fixes, less the estimate
        correction = -w * error
        error += correction
        bias = float(update(bias, correction, rate, speed, dt))
    assert bias == pytest.approx(true_bias, rel=0.02)


@pytest.mark.parametrize("transform", TRANSFORMS.values(), ids=TRANSFORMS.keys())
def test_speed_scale_learns_a_cars_wheel_scale_from_its_first_gnss_speeds(transform):
    """Wheels reading 2 % slow and Doppler speeds with 5 cm/s of noise: a running mean
    from the first fixes, so after 10 s of steady driving the estimate is within 0.2 %,
    and the evidence counts the seconds the update took."""
    update = transform(physics.speed_scale_update)
    rng = np.random.default_rng(0)
    dt, wheels = np.full(20, 0.01), np.full(20, 10.0 / 1.02)
    scale, evidence = 1.0, 0.0
    for _ in range(50):
        scale, evidence = update(scale, evidence, 10.0 + rng.normal(0, 0.05), 1.0, wheels, dt,
                                 0.1)
    assert float(scale) == pytest.approx(1.02, abs=0.002)
    assert float(evidence) == pytest.approx(10.0, rel=1e-5)
    np.testing.assert_allclose(physics.with_speed_scale(jnp.ones((2, 20, 3)),
                                                        jnp.array([1.1, 0.9]))[..., 0],
                               np.array([[1.1] * 20, [0.9] * 20]), rtol=1e-6)


def test_speed_scale_takes_only_steady_driving_and_bounded_ratios():
    dt, steady = np.full(20, 0.01), np.full(20, 10.0)
    update = physics.speed_scale_update
    first = physics.SPEED_SCALE_PRIOR_S
    # One fix with the prior: blend 0.2 / (prior + 0.2); weight 0 or no fix: nothing.
    scale, evidence = update(1.0, 0.0, 10.5, 1.0, steady, dt, 0.0)
    assert float(scale) == pytest.approx(1.0 + 0.05 * 0.2 / (first + 0.2), rel=1e-5)
    assert float(evidence) == pytest.approx(0.2)
    for weight, fix in ((0.0, 10.5), (1.0, np.nan)):
        assert update(1.0, 3.0, fix, weight, steady, dt, 0.0) == (1.0, 3.0)
    # A wild speed counts as at most SPEED_SCALE_LIMIT off.
    wild, _ = update(1.0, 0.0, 50.0, 1.0, steady, dt, 0.0)
    assert float(wild) == pytest.approx(1.0 + physics.SPEED_SCALE_LIMIT * 0.2 / (first + 0.2))
    # Slow or accelerating cycles are not evidence.
    assert update(1.0, 0.0, 2.1, 1.0, np.full(20, 2.0), dt, 0.0) == (1.0, 0.0)
    assert update(1.0, 0.0, 10.5, 1.0, np.linspace(9.0, 11.0, 20), dt, 0.0) == (1.0, 0.0)
    # A fix 0.15 s old is compared with the wheels 0.15 s ago, not at the epoch.
    ramp = np.linspace(10.0, 10.19, 20)
    matched, _ = update(1.0, 0.0, float(ramp[4]), 1.0, ramp, dt, 0.15)
    assert float(matched) == pytest.approx(1.0, abs=1e-6)
    # Past SPEED_SCALE_TAU_S of evidence, the mean forgets with that time constant.
    old, _ = update(1.0, 1e4, 10.5, 1.0, steady, dt, 0.0)
    assert float(old) == pytest.approx(
        1.0 + 0.05 * 0.2 / (physics.SPEED_SCALE_TAU_S + first + 0.2), rel=1e-5)


def test_yaw_rate_bias_ignores_large_corrections_and_takes_standstills():
    dt, moving, stopped = np.full(20, 0.01), np.full(20, 10.0), np.zeros(20)
    update = physics.yaw_rate_bias_update
    # A 1 rad correction (a wild fix, a reset) moves it no more than the largest bias
    # drifts in a cycle.
    step = float(update(0.0, 1.0, np.zeros(20), moving, dt))
    assert step == pytest.approx(-physics.YAW_BIAS_LIMIT * 0.2 / physics.YAW_BIAS_TAU_S)
    # Stopped, the gyro reads the bias: 0.003 rad/s pulls the estimate towards it...
    blend = 0.2 / physics.YAW_BIAS_STANDSTILL_TAU_S
    reading = np.full(20, 0.003)
    assert float(update(0.0, 0.0, reading, stopped, dt)) == pytest.approx(0.003 * blend)
    # ...but not while moving, nor when it reads a turn (creeping below the wheel sensors).
    assert float(update(0.0, 0.0, reading, moving, dt)) == 0.0
    assert float(update(0.0, 0.0, np.full(20, 0.2), stopped, dt)) == 0.0
    # Never beyond the limit, and the control loses exactly the estimate.
    assert float(update(0.0349, -0.5, np.zeros(20), moving, dt)) == pytest.approx(
        physics.YAW_BIAS_LIMIT)
    u = jnp.ones((2, 20, 3))
    np.testing.assert_allclose(physics.without_yaw_rate_bias(u, jnp.array([0.1, 0.2]))[..., 2],
                               np.array([[0.9] * 20, [0.8] * 20]), rtol=1e-6)
    grad = jax.grad(lambda b, c: update(b, c, np.zeros(20), moving, dt), argnums=(0, 1))(
        0.001, 0.001)
    assert np.all(np.isfinite(grad))


def test_speed_near_chassis_clips_to_the_band_and_passes_what_is_inside():
    chassis = jnp.array([0.0, 10.0, -2.0, 10.0])
    speed = jnp.array([0.5, 13.0, 1.0, 10.5])
    np.testing.assert_allclose(physics.speed_near_chassis(speed, chassis),
                               [0.5, 12.0, -0.8, 10.5], rtol=1e-6)
    grad = jax.grad(lambda v: physics.speed_near_chassis(v, chassis).sum())(speed)
    np.testing.assert_array_equal(grad, [1.0, 0.0, 0.0, 1.0])


def test_a_course_fix_while_reversing_is_turned_into_a_heading():
    heading = jnp.array([0.1, 0.1, 0.1, 3.1])
    fix = jnp.array([0.1 + np.pi, 0.12, 0.1 + np.pi, -3.1 + np.pi])
    speed = jnp.array([-2.0, -2.0, 2.0, -0.2])
    got = physics.heading_of_course(fix, heading, speed)
    # reversing: turned; a dual antenna's heading: kept; forward or creeping: kept.
    np.testing.assert_allclose(got, [0.1, 0.12, 0.1 + np.pi,
                                     -3.1 + np.pi], atol=1e-6)


def test_propagate_covariance_equals_the_step_by_step_recursion():
    """The closed form is P <- F P F^T + diag(q^2 dt) applied step by step."""
    rng = np.random.default_rng(3)
    r = 20
    start = jnp.array([1.0, -2.0, 8.0, 0.7])
    u = jnp.asarray(np.stack([8.0 + rng.normal(0, 1, r), rng.normal(0, 0.5, r),
                              rng.normal(0, 0.2, r)], axis=-1), jnp.float32)
    u = u.at[5:8, 0].set(0.0)  # a standstill: the position's noise holds there
    dt = jnp.asarray(rng.uniform(0.008, 0.012, r), jnp.float32)
    predicted = physics.rollout(start, u, dt)
    root = rng.normal(0, 1, (4, 4))
    cov = jnp.asarray(root @ root.T + np.eye(4), jnp.float32)
    q = jnp.array([0.2, 0.3, 0.5, 0.02])
    for hold in (True, False):
        expected = np.asarray(cov, np.float64)
        before = np.concatenate([np.asarray(start)[None], np.asarray(predicted)[:-1]])
        for k in range(r):
            f = np.asarray(physics.motion_jacobian(jnp.asarray(before[k]), u[k], dt[k]),
                           np.float64)
            moving = float(dt[k]) if (not hold or abs(float(u[k, 0])) > 0.01) else 0.0
            noise = np.square(np.asarray(q, np.float64)) * [moving, moving, dt[k], dt[k]]
            expected = f @ expected @ f.T + np.diag(noise)
        np.testing.assert_allclose(
            physics.propagate_covariance(cov, start, predicted, u, dt, q, hold), expected,
            rtol=1e-5, atol=1e-6)
