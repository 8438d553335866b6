"""IMU and chassis models: physical consistency and each error on its own."""

import numpy as np
import pytest

from jaxfuse import schema
from jaxfuse.sim import config, scenarios, sensors, vehicle

RATE = 100.0
G = schema.GRAVITY


@pytest.fixture(scope="module")
def traj():
    cfg = config.get_data_config("tiny")
    rngs = [np.random.default_rng(s) for s in range(6)]
    blocks = vehicle.stack_blocks(
        [scenarios.sample_blocks(r, 150.0, cfg.driving, "train") for r in rngs]
    )
    dt = np.full((6, 15000), 1.0 / RATE)
    return vehicle.simulate(blocks, dt, np.zeros(6), rngs, cfg)


def _rngs(n=6, seed=10):
    return [np.random.default_rng(seed + i) for i in range(n)]


def _imu_cfg(**on):
    cfg = config.get_data_config("tiny").imu
    for key in cfg:
        cfg[key] = on.get(key, 0.0)
    return cfg


def _chassis_cfg(**on):
    cfg = config.get_data_config("tiny")
    for key in cfg.chassis:
        cfg.chassis[key] = on.get(key, 0)
    return cfg


def test_accelerometer_mean_at_standstill_shows_gravity(traj):
    stopped = traj.v == 0.0
    assert stopped.sum(1).max() > 1000
    noisy = _imu_cfg(accel_noise_density=120e-6 * G)
    # With every error on, turn-on bias and misalignment (3 sigma) bound the deviation.
    for cfg, tol in ((noisy, 0.01), (config.get_data_config("tiny").imu, 1.0)):
        imu = sensors.imu(traj, _rngs(), cfg, RATE)
        for b in np.flatnonzero(stopped.sum(1) > 500):
            f = imu[b, stopped[b], :3].mean(0)
            grade, bank = traj.grade[b, stopped[b]], traj.bank[b, stopped[b]]
            assert abs(np.linalg.norm(f) - G) < 0.05
            # The grade leaks into ax and the bank into ay (exactly without sensor errors).
            assert abs(f[0] - G * np.sin(grade).mean()) < tol
            assert abs(f[1] - G * (np.cos(grade) * np.sin(bank)).mean()) < tol
    assert np.std(G * np.sin(traj.grade[stopped])) > 0.1


def test_error_free_imu_reads_the_kinematics(traj):
    imu = sensors.imu(traj, _rngs(), _imu_cfg(), RATE)
    np.testing.assert_allclose(imu[..., 2], G * np.cos(traj.grade) * np.cos(traj.bank))
    np.testing.assert_allclose(
        imu[..., 5], traj.yaw_rate * np.cos(traj.grade) * np.cos(traj.bank), atol=1e-12
    )
    np.testing.assert_allclose(
        imu[..., 1], traj.v * traj.yaw_rate + G * np.cos(traj.grade) * np.sin(traj.bank)
    )


@pytest.mark.parametrize(
    "effect, value, check",
    [
        (
            "gyro_noise_density",
            0.008 * np.pi / 180,
            lambda d: np.isclose(
                np.std(np.diff(d[..., 5], axis=1)) / np.sqrt(2), 0.008 * np.pi / 180 * 10, rtol=0.05
            ),
        ),
        (
            "gyro_turn_on_bias",
            0.01,
            lambda d: 0.003 < np.std(d[..., 5].mean(1)) and np.ptp(d[..., 5], axis=1).max() < 1e-9,
        ),
        ("gyro_bias_rw", 1e-4, lambda d: np.std(d[:, -1, 5]) > 3 * np.std(d[:, 100, 5])),
        ("accel_scale_factor", 0.01, lambda d: 0.002 < np.std(d[:, 0, 2] / G - 1) < 0.03),
        ("misalignment_rad", 0.03, lambda d: 0.005 < np.std(d[:, 0, 0] / G) < 0.1),
    ],
)
def test_each_imu_error_shows_alone(traj, effect, value, check):
    clean = sensors.imu(traj, _rngs(), _imu_cfg(), RATE)
    noisy = sensors.imu(traj, _rngs(), _imu_cfg(**{effect: value}), RATE)
    diff = noisy - clean
    diff[..., 2] += clean[..., 2] * (effect in ("accel_scale_factor", "misalignment_rad"))
    diff[..., 0] += clean[..., 0] * (effect == "misalignment_rad")
    assert check(diff), effect


def test_error_free_wheels_follow_rigid_body_kinematics(traj):
    cfg = _chassis_cfg()
    ch = sensors.chassis(traj, _rngs(), cfg)
    wheels = ch[..., schema.CHASSIS_WHEELS]
    ground = np.abs(sensors.wheel_ground_speeds(traj, cfg.vehicle))
    np.testing.assert_allclose(wheels, ground, atol=1e-12)
    # Rear wheels differ by yaw rate x track width.
    rr_rl = wheels[..., 3] - wheels[..., 2]
    moving = traj.v > 1.0
    np.testing.assert_allclose(
        rr_rl[moving], (traj.yaw_rate * cfg.vehicle.track_width_m)[moving], atol=1e-9
    )
    # Nominal speed = signed mean of the wheels: the rear-axle speed when driving straight.
    straight = np.abs(traj.yaw_rate) < 1e-3
    np.testing.assert_allclose(ch[..., schema.CHASSIS_SPEED][straight], traj.v[straight], atol=1e-5)


def test_wheel_speeds_agree_with_truth_up_to_modelled_errors(traj):
    cfg = config.get_data_config("tiny")
    c = cfg.chassis
    ch = sensors.chassis(traj, _rngs(), cfg)
    wheels = ch[..., schema.CHASSIS_WHEELS]
    d = c.delay_steps
    ground = np.abs(sensors.wheel_ground_speeds(traj, cfg.vehicle))[:, :-d]
    wheels = wheels[:, d:]
    steady = (ground > 3.0) & (np.abs(traj.accel[:, :-d, None]) < 0.05)
    ratio = wheels[steady] / ground[steady] - 1.0
    assert np.max(np.abs(ratio)) < 0.06  # tyre radius errors, a few percent
    assert np.std(ratio) > 0.003
    # Zero below the tone-wheel threshold, quantised at 0.01 km/h.
    assert np.all(wheels[ground < 0.8 * c.wheel_speed_min] == 0.0)
    q = wheels / c.wheel_speed_quantum
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    # The delay alone shifts an otherwise error-free chassis by whole samples.
    delayed = sensors.chassis(traj, _rngs(), _chassis_cfg(delay_steps=d))
    clean = sensors.chassis(traj, _rngs(), _chassis_cfg())
    np.testing.assert_array_equal(delayed[:, d:], clean[:, :-d])


def test_slip_under_hard_acceleration_and_braking(traj):
    cfg = _chassis_cfg(slip_per_g=0.05)
    ch = sensors.chassis(traj, _rngs(), cfg)
    ground = np.abs(sensors.wheel_ground_speeds(traj, cfg.vehicle))
    moving = np.abs(traj.v) > 3.0
    front = ch[..., 1] / np.where(moving, ground[..., 0], 1.0) - 1.0
    rear = ch[..., 3] / np.where(moving, ground[..., 2], 1.0) - 1.0
    speeding = moving & (traj.accel * np.sign(traj.v) > 1.0)
    braking = moving & (traj.accel * np.sign(traj.v) < -1.0)
    assert speeding.any() and braking.any()
    assert np.all(front[speeding] > 0.004) and np.allclose(rear[speeding], 0.0)
    assert np.all(front[braking] < -0.004) and np.all(rear[braking] < -0.004)


def test_steering_sign_stationary_and_esc(traj):
    cfg = config.get_data_config("tiny")
    cfg.chassis.delay_steps = 0
    ch = sensors.chassis(traj, _rngs(), cfg)
    swa = ch[..., schema.CHASSIS_STEERING]
    offset = swa - traj.steer * cfg.vehicle.steering_ratio
    # A constant offset per route, within the steering quantum.
    assert np.max(np.ptp(offset, axis=1)) <= cfg.chassis.steering_quantum + 1e-9
    assert np.std(offset.mean(1)) > 1e-3
    speed = ch[..., schema.CHASSIS_SPEED]
    assert np.all(speed[traj.v < -0.5] < 0) and np.all(speed[traj.v > 0.5] > 0)
    assert (traj.v < -0.5).any()
    stationary = ch[..., schema.CHASSIS_STATIONARY] == 1
    np.testing.assert_array_equal(stationary, np.abs(traj.v) < cfg.chassis.stationary_speed)
    esc_ax = ch[..., schema.CHASSIS_ACCEL_FORWARD]
    expected = traj.accel + G * np.sin(traj.grade)
    resid = esc_ax - expected
    assert 0.01 < np.std(resid - resid.mean(1, keepdims=True)) < 0.06  # noise + quantum
    esc_r = ch[..., schema.CHASSIS_YAW_RATE]
    assert np.max(np.abs(esc_r - traj.yaw_rate)) < np.radians(2.0)


def test_vibration_is_resonant_and_grows_with_speed(traj):
    cfg = config.get_data_config("tiny").imu
    on = {k: cfg[k] for k in cfg if k.startswith("vibration_")}
    vib = _imu_cfg(**on)
    assert np.all(sensors.imu(traj, _rngs(), _imu_cfg(), RATE) != sensors.imu(traj, _rngs(), vib,
                                                                                 RATE))
    noise = sensors.imu(traj, _rngs(), vib, RATE) - sensors.imu(traj, _rngs(), _imu_cfg(), RATE)
    moving, still = traj.v > 10.0, traj.v == 0.0
    for ch in range(6):
        assert np.std(noise[..., ch][moving]) > 3.0 * np.std(noise[..., ch][still])
    # Unit variance, and most of the power near the resonance.
    x = sensors.resonant_noise(_rngs(), 8000, 15.0, 0.2, RATE)
    assert abs(x.std() - 1.0) < 0.05
    power = np.abs(np.fft.rfft(x, axis=1)) ** 2
    f = np.fft.rfftfreq(8000, 1.0 / RATE)
    band = (f > 10.0) & (f < 20.0)
    assert power[:, band].sum() > 0.6 * power.sum()
