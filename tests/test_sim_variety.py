"""Vehicle and sensor variety per route, derived chassis channels, determinism, cache key."""

import warnings

import jax
import numpy as np
import pytest

from jaxfuse import schema
from jaxfuse.io.logformat import derive_missing_chassis
from jaxfuse.sim import config, datasets, sensors, vehicle


def _equal(a, b) -> bool:
    return all(
        x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


@pytest.fixture(scope="module")
def mixed():
    """A tiny config whose test split holds 6 routes (mixed receivers and cars)."""
    cfg = config.get_data_config("tiny")
    cfg.test.num_segments = 24
    cfg.test.duration_s = 5.0
    return cfg


def test_cars_differ_between_routes_within_their_ranges():
    cfg = config.get_data_config("default")
    cars = datasets.segment_vehicles(cfg, "train_long")
    var = cfg.variety
    for key in ("wheelbase_m", "steering_ratio", "mount_pitch_rad", "mount_roll_rad"):
        lo, hi = var[key]
        assert lo <= cars[key].min() and cars[key].max() <= hi, key
        assert np.ptp(cars[key]) > 0.5 * (hi - lo), key
    assert np.all(np.abs(cars["speed_scale"]) <= var.speed_scale)
    for key in ("imu_bias_mult", "imu_scale_mult"):
        lo, hi = var[key]
        assert lo <= cars[key].min() and cars[key].max() <= hi
    shares = {k: 1.0 - cars[k].mean() for k in ("has_wheels", "has_steering", "has_esc",
                                                 "has_stationary")}
    assert 0.05 < shares["has_wheels"] < 0.3 and 0.15 < shares["has_esc"] < 0.45
    # A route's segments share one car.
    keep = cfg.train_long.segments_per_route
    assert np.ptp(cars["wheelbase_m"][:keep]) == 0.0
    # The trip is the config's own car with every channel.
    trip = datasets.segment_vehicles(cfg, "trip")
    assert trip["wheelbase_m"][0] == cfg.vehicle.wheelbase_m
    assert trip["steering_ratio"][0] == cfg.vehicle.steering_ratio
    assert trip["has_wheels"].all() and trip["has_esc"].all()


def test_wheelbase_and_steering_ratio_reach_the_data():
    cfg = config.get_data_config("tiny")
    rngs = [np.random.default_rng(s) for s in range(2)]
    from jaxfuse.sim import scenarios

    blocks = vehicle.stack_blocks([scenarios.sample_blocks(r, 150.0, cfg.driving, "train")
                                   for r in rngs])
    dt = np.full((2, 15000), 0.01)
    car = vehicle.stack_cars([vehicle.nominal_car(cfg)._replace(wheelbase_m=2.5,
                                                                  steering_ratio=14.0),
                              vehicle.nominal_car(cfg)._replace(wheelbase_m=3.1,
                                                                  steering_ratio=19.0)])
    short = vehicle.simulate(blocks, dt, np.zeros(2), rngs, cfg, car)
    turning = (np.abs(short.steer) > 0.02) & (np.abs(short.v) > 0.5)
    assert turning.any(axis=1).all()
    # Bicycle: tan(delta) = L r / v; the steering wheel reads delta x ratio.
    np.testing.assert_allclose(
        np.tan(short.steer[turning]),
        (car.wheelbase_m[:, None] * short.yaw_rate / np.where(turning, short.v, 1.0))[turning],
        rtol=1e-9,
    )
    cfg.chassis.delay_steps = 0
    cfg.chassis.steering_offset_std = 0.0
    ch = sensors.chassis(short, [np.random.default_rng(9 + s) for s in range(2)], cfg, car)
    ratio = ch[..., schema.CHASSIS_STEERING][turning] / short.steer[turning]
    rows = np.broadcast_to(np.arange(2)[:, None], turning.shape)[turning]
    assert abs(np.median(ratio[rows == 0]) - 14.0) < 0.1
    assert abs(np.median(ratio[rows == 1]) - 19.0) < 0.1


def test_imu_mount_tilt_shows_gravity_in_ax():
    cfg = config.get_data_config("tiny")
    for key in cfg.imu:
        cfg.imu[key] = 0.0
    rngs = [np.random.default_rng(0)]
    dt = np.full((1, 500), 0.01)
    from jaxfuse.sim import scenarios

    blocks = vehicle.stack_blocks([scenarios.sample_blocks(rngs[0], 10.0, cfg.driving, "train")])
    cfg.road.grade_std = cfg.road.bank_std = cfg.road.crown_std = 0.0
    traj = vehicle.simulate(blocks, dt, np.zeros(1), rngs, cfg)
    pitch = np.radians(3.5)
    car = vehicle.stack_cars([vehicle.nominal_car(cfg)._replace(mount_pitch_rad=pitch)])
    level = sensors.imu(traj, [np.random.default_rng(1)], cfg.imu, 100.0)
    tilted = sensors.imu(traj, [np.random.default_rng(1)], cfg.imu, 100.0, car)
    still = traj.v[0] == 0.0
    if still.any():
        np.testing.assert_allclose(level[0, still, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(tilted[0, :, 0] - level[0, :, 0] * np.cos(pitch)),
                               schema.GRAVITY * np.sin(pitch), rtol=1e-6)


def test_absent_channels_are_derived_as_the_readers_derive_them(mixed):
    cfg = mixed.copy_and_resolve_references()
    cfg.variety.p_no_wheels = 0.5
    cfg.variety.p_no_steering = 0.5
    cfg.variety.p_no_esc = 0.5
    cfg.variety.p_no_stationary = 0.5
    d = datasets.generate_split(cfg, "test")
    cars = datasets.segment_vehicles(cfg, "test")
    car = vehicle.Car(*(cars[k] for k in vehicle.Car._fields))
    absent = sensors.absent_channels(car, d.truth.shape[0])
    assert absent.any() and (~absent).any()
    assert any(absent[i].any() and not absent[i].all() for i in range(absent.shape[0]))
    for i in range(d.truth.shape[0]):
        lacking = d.frames.chassis[i].copy()
        lacking[:, absent[i]] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", schema.InputWarning)
            derived = derive_missing_chassis(d.frames.imu[i], lacking, "test")
        np.testing.assert_array_equal(derived.astype(np.float32), d.frames.chassis[i])
        if absent[i, schema.CHASSIS_WHEELS].all():
            np.testing.assert_array_equal(
                d.frames.chassis[i, :, 1], np.abs(d.frames.chassis[i, :, schema.CHASSIS_SPEED]))
        if absent[i, schema.CHASSIS_YAW_RATE]:
            np.testing.assert_array_equal(d.frames.chassis[i, :, schema.CHASSIS_YAW_RATE],
                                          d.frames.imu[i, :, schema.IMU_GZ])
        elif not absent[i].any():
            assert not np.array_equal(d.frames.chassis[i, :, schema.CHASSIS_YAW_RATE],
                                      d.frames.imu[i, :, schema.IMU_GZ])
    schema.validate_drive(d)


def test_same_segment_whatever_the_slice_with_mixed_receivers_and_cars(mixed):
    whole = datasets.generate_split(mixed, "test")
    assert len(set(datasets.segment_receivers(mixed, "test"))) >= 3
    for start, count in ((5, 3), (16, 8), (0, 1)):
        part = datasets.generate_split(mixed, "test", start, count)
        window = slice(start, start + count)
        assert _equal(jax.tree.map(lambda a, w=window: a[w], whole), part)
    picked = datasets.segments(mixed, "test", [21, 2, 13])
    assert _equal(jax.tree.map(lambda a: a[[21, 2, 13]], whole), picked)


def test_variety_can_be_switched_off(mixed):
    off = mixed.copy_and_resolve_references()
    off.variety.enabled = False
    cars = datasets.segment_vehicles(off, "test")
    assert np.all(cars["wheelbase_m"] == off.vehicle.wheelbase_m) and cars["has_esc"].all()


def test_config_hash_follows_the_simulator_source(mixed, tmp_path, monkeypatch):
    before = datasets.config_hash(mixed)
    assert before == datasets.config_hash(mixed.copy_and_resolve_references())
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "gnss.py").write_text("x = 1\n")
    (tmp_path / "schema.py").write_text("y = 1\n")
    monkeypatch.setattr(datasets, "_SOURCE_ROOT", tmp_path)
    first = datasets.config_hash(mixed)
    assert first != before
    (tmp_path / "sim" / "gnss.py").write_text("x = 2\n")  # any edit of the source
    assert datasets.config_hash(mixed) != first
    (tmp_path / "sim" / "gnss.py").write_text("x = 1\n")
    assert datasets.config_hash(mixed) == first
    (tmp_path / "schema.py").write_text("y = 2\n")
    assert datasets.config_hash(mixed) != first


def test_vibration_differs_between_routes_and_scales_with_the_factor():
    cfg = config.get_data_config("default")
    cars = datasets.segment_vehicles(cfg, "train_long")
    for key in ("vibration_mult", "vibration_mount_hz", "vibration_body_hz"):
        lo, hi = cfg.variety[key]
        assert lo <= cars[key].min() and cars[key].max() <= hi, key
        assert np.ptp(cars[key]) > 0.5 * (hi - lo), key
    trip = datasets.segment_vehicles(cfg, "trip")
    assert np.all(trip["vibration_mult"] == 1.0)
    # Same route and random stream, factor 0.3 vs 3: every axis' vibration scales by 10.
    b, t = 2, 4000
    z = np.zeros((b, t))
    traj = vehicle.Trajectory(z + 0.01 * np.arange(t), z + 0.01, z, z, z + 17.0, z, z, z, z,
                              z, z, z, z, z)
    imu_cfg = cfg.imu.copy_and_resolve_references()
    imu_cfg.accel_noise_density = imu_cfg.gyro_noise_density = 0.0
    imu_cfg.accel_bias_rw = imu_cfg.gyro_bias_rw = 0.0
    base = vehicle.nominal_car(cfg)
    out = {}
    for mult in (0.3, 3.0):
        car = vehicle.stack_cars([base._replace(vibration_mult=mult)] * b)
        imu = sensors.imu(traj, [np.random.default_rng(s) for s in range(b)], imu_cfg, 100.0,
                          car)
        out[mult] = (imu - imu.mean(1, keepdims=True)).std(1)  # [B, 6]
    np.testing.assert_allclose(out[3.0] / out[0.3], 10.0, rtol=1e-3)
    # At the nominal factor the level is the config's (within the roughness scatter).
    az = out[0.3][:, 2] / 0.3
    assert np.all(np.abs(az / imu_cfg.vibration_az - 1.0) < 0.25)
    assert np.all(out[0.3][:, 3:] > 0.0)
