"""Vehicle model, speed profiles and the manoeuvre library."""

import numpy as np
import pytest

from jaxfuse.sim import config, scenarios, vehicle
from jaxfuse.sim.scenarios import MANOEUVRES

DURATION_S = 120.0
RATE = 100.0


def _drive(mix_weights, seeds, duration_s=DURATION_S):
    cfg = config.get_data_config("tiny")
    cfg.driving.mixes.only = {name: mix_weights.get(name, 0.0) for name in MANOEUVRES}
    rngs = [np.random.default_rng(s) for s in seeds]
    blocks = vehicle.stack_blocks(
        [scenarios.sample_blocks(r, duration_s, cfg.driving, "only") for r in rngs]
    )
    steps = int(duration_s * RATE)
    dt = np.full((len(seeds), steps), 1.0 / RATE)
    return vehicle.simulate(blocks, dt, np.zeros(len(seeds)), rngs, cfg), cfg


@pytest.fixture(scope="module")
def mixed():
    return _drive(dict(config.get_data_config("tiny").driving.mixes.train), range(6))


def test_integrating_speed_and_yaw_rate_reproduces_path(mixed):
    traj, _ = mixed
    dt = traj.dt
    # Independent scheme (midpoint rule on the sample grid) against the model's trapezoid.
    yaw_mid = 0.5 * (traj.yaw_rate[:, 1:] + traj.yaw_rate[:, :-1])
    psi = traj.psi[:, :1] + np.concatenate(
        [np.zeros((len(dt), 1)), np.cumsum(yaw_mid * dt[:, 1:], axis=1)], axis=1
    )
    np.testing.assert_allclose(psi, traj.psi, atol=1e-9)
    v_mid = 0.5 * (traj.v[:, 1:] + traj.v[:, :-1])
    psi_mid = 0.5 * (psi[:, 1:] + psi[:, :-1])
    x = np.cumsum(v_mid * np.cos(psi_mid) * dt[:, 1:], axis=1)
    y = np.cumsum(v_mid * np.sin(psi_mid) * dt[:, 1:], axis=1)
    assert np.max(np.hypot(x - traj.x[:, 1:], y - traj.y[:, 1:])) < 0.05  # m over 120 s
    assert traj.distance[:, -1].min() > 100.0  # the routes actually drive


def test_speed_profile_respects_limits(mixed):
    traj, cfg = mixed
    d = cfg.driving
    assert np.max(np.abs(traj.accel)) <= max(d.accel_hard, d.decel_hard) + 1e-9
    np.testing.assert_allclose(np.gradient(traj.v, axis=1) * RATE, traj.accel, atol=0.05)
    jerk = np.diff(traj.accel, axis=1) * RATE
    assert np.max(np.abs(jerk)) <= d.jerk_hard * 1.01
    assert np.max(np.abs(traj.v * traj.yaw_rate)) <= d.lat_accel_max * 1.01
    assert np.max(np.abs(traj.steer)) <= cfg.vehicle.max_road_wheel_angle_rad
    # Kinematic bicycle: yaw rate = v tan(delta) / L.
    np.testing.assert_allclose(
        traj.yaw_rate, traj.v * np.tan(traj.steer) / cfg.vehicle.wheelbase_m, atol=1e-12
    )


def test_grade_and_bank_vary_within_limits(mixed):
    traj, cfg = mixed
    assert 0.005 < np.std(traj.grade) and np.max(np.abs(traj.grade)) <= cfg.road.grade_max
    assert np.max(np.abs(traj.bank)) <= cfg.road.bank_max
    np.testing.assert_allclose(np.gradient(traj.grade, axis=1) * RATE, traj.grade_rate, atol=2e-4)


def _heading_change(traj):
    return traj.psi[:, -1] - traj.psi[:, 0]


@pytest.mark.parametrize(
    "name, check",
    [
        ("reverse", lambda t: t.v.min() < -0.5),
        ("standstill", lambda t: np.mean(t.v == 0.0) > 0.5),
        ("high_speed", lambda t: t.v.max() > 22.0),
        ("creep", lambda t: 0.0 < np.percentile(np.abs(t.v[t.v != 0]), 50) < 1.6),
        ("stop", lambda t: np.mean(t.v == 0.0) > 0.05 and t.v.max() > 5.0),
        ("hard_brake", lambda t: t.accel.min() < -3.5),
        (
            "lane_change",
            lambda t: np.all(np.abs(np.mod(_heading_change(t) + 0.1, 2 * np.pi)) < 0.2),
        ),
    ],
)
def test_manoeuvre_shows_its_motion(name, check):
    traj, _ = _drive({name: 1.0}, [0])
    assert check(traj), name


@pytest.mark.parametrize("name, angle", [("turn_left", np.pi / 2), ("turn_right", -np.pi / 2)])
def test_turns_change_heading_by_a_right_angle(name, angle):
    cfg = config.get_data_config("tiny")
    cfg.driving.mixes.only = {n: float(n == name) for n in MANOEUVRES}
    blocks = scenarios.sample_blocks(np.random.default_rng(1), 10.0, cfg.driving, "only")
    per_turn = blocks.amplitude[blocks.shape == scenarios.Shape.TURN]
    assert np.all(np.abs(per_turn - angle) < np.radians(16))


def _turn_blocks(name, seed):
    """Each complete TURN block's planned angle and the heading change the model drove."""
    traj, cfg = _drive({name: 1.0}, [seed], duration_s=60.0)
    cfg.driving.mixes.only = {n: float(n == name) for n in MANOEUVRES}
    blocks = vehicle.stack_blocks(
        [scenarios.sample_blocks(np.random.default_rng(seed), 60.0, cfg.driving, "only")]
    )
    _, _, t_change, t_start, t_end = vehicle.block_timing(blocks, cfg.driving)
    done = (blocks.shape[0] == scenarios.Shape.TURN) & (t_end[0] < traj.t[0, -1])
    i0 = np.searchsorted(traj.t[0], (t_start + t_change)[0, done])
    i1 = np.searchsorted(traj.t[0], t_end[0, done])
    return blocks.amplitude[0, done], traj.psi[0, i1] - traj.psi[0, i0], blocks, done


def test_u_turns_turn_round():
    planned, driven, _, _ = _turn_blocks("u_turn", 2)
    assert planned.size >= 2
    np.testing.assert_allclose(np.abs(planned), np.pi)
    np.testing.assert_allclose(driven, planned, atol=0.03)


def test_roundabouts_exit_at_right_angles():
    planned, driven, blocks, done = _turn_blocks("roundabout", 3)
    np.testing.assert_allclose(driven, planned, atol=0.03)
    # Entry deflection right, circulation left, exit deflection right: a multiple of 90 deg.
    whole = np.flatnonzero(done)
    whole = whole[: 3 * (whole.size // 3)].reshape(-1, 3)
    assert whole.shape[0] >= 1
    net = blocks.amplitude[0, whole].sum(axis=1) / (np.pi / 2)
    np.testing.assert_allclose(net, np.round(net), atol=1e-9)
    assert np.all(blocks.amplitude[0, whole][:, 1] > 0)
    assert np.all(blocks.amplitude[0, whole][:, [0, 2]] < 0)
