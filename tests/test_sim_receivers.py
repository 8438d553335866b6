"""Receiver population: each profile's conventions, latencies, mixes, outliers, the trip."""

import collections

import numpy as np
import pytest

from jaxfuse import schema
from jaxfuse.schema import Environment, SolutionType
from jaxfuse.sim import config, datasets, gnss

N = 3000  # epochs per synthetic run (10 min at 5 Hz)
E = Environment
PROFILES = config.RECEIVER_PROFILES
COURSE = [p for p in PROFILES if p != "rtk_dual"]


def _speed_profile():
    """10 m/s, with a slow stretch (0.3 m/s) and a reversing stretch (-3 m/s)."""
    v = np.full(N, 10.0)
    v[1000:1300] = 0.3
    v[2000:2300] = -3.0
    return v


def _receive(profile, label=E.OPEN_SKY, speed=None, seed=0, **changes):
    """A profile's output for a drive along the x axis (heading 0) with no latency."""
    cfg = gnss.profile_config(config.get_data_config("tiny").gnss, profile)
    gnss.merge_overrides(cfg, changes)
    v = _speed_profile() if speed is None else np.broadcast_to(speed, (N,)).astype(float)
    t = 0.2 * (np.arange(N) + 1)
    x = np.cumsum(v * 0.2)
    zeros = np.zeros(N)
    truth = gnss.EpochTruth(
        t=t[None], x=x[None], y=zeros[None], v=v[None], psi=zeros[None],
        x_fix=x[None], y_fix=zeros[None], v_fix=v[None], psi_fix=zeros[None],
        distance=np.cumsum(np.abs(v) * 0.2)[None],
    )
    label = np.broadcast_to(np.asarray(label), (N,))
    env = gnss.EpochEnvironment(
        place=label[None], label=label[None], progress=np.ones((1, N)),
        severity=np.ones((1, N)), outage_epoch=np.full((1, N), -1),
    )
    out = gnss.receiver(truth, env, [np.random.default_rng(seed)], cfg, latency=0.05)
    return jax_free(out), x, v, cfg


def jax_free(out):
    return schema.GnssEpochs(*(np.asarray(a)[0] for a in out))


@pytest.fixture(scope="module")
def outputs():
    return {p: _receive(p) for p in PROFILES}


def test_profile_names_and_held_out():
    cfg = config.get_data_config("default")
    assert tuple(cfg.gnss.profiles.keys()) == tuple(sorted(PROFILES))
    assert cfg.gnss.held_out == config.HELD_OUT_PROFILE == "l1l5_module"
    assert datasets.PROFILE_NAMES == PROFILES


def test_logger_reports_position_speed_and_course_only(outputs):
    out, _, v, _ = outputs["logger"]
    ok = out.available
    assert ok.mean() > 0.9
    assert np.isnan(out.std).all() and np.isnan(out.dop).all()
    assert np.isnan(out.num_satellites).all()
    assert np.all(out.solution_type == SolutionType.UNKNOWN)
    assert np.isfinite(out.z[ok, :3]).all()
    # Course over ground above 0.5 m/s (the comma2k19 reader's threshold), NaN below.
    slow = ok & (np.abs(v) < 0.4)
    assert slow.any() and np.isnan(out.z[slow, 3]).all()
    fast = ok & (v > 5)
    assert np.isfinite(out.z[fast, 3]).all()


@pytest.mark.parametrize("profile", COURSE)
def test_single_antenna_receivers_report_course_and_ground_speed(outputs, profile):
    out, _, v, cfg = outputs[profile]
    ok = out.available
    psi, speed = out.z[:, 3], out.z[:, 2]
    fast = ok & (v > 5)
    assert np.percentile(np.abs(psi[fast]), 95) < np.radians(3.0)  # course = heading 0
    slow = ok & (np.abs(v) < 1.0)
    assert slow.any() and np.isnan(psi[slow]).all()  # no course below walking speed
    assert cfg.course_min_speed >= 0.5
    # Reversing: unsigned ground speed, course along the travel (heading + pi).
    back = ok & (v < -2) & np.isfinite(psi)
    assert back.any() and np.all(speed[back] > 0)
    assert np.all(np.abs(np.abs(psi[back]) - np.pi) < np.radians(10))
    # No dual-antenna heading: the reported std of a course is that of a Doppler angle.
    if cfg.reports.std:
        assert np.isnan(out.std[slow, 3]).all() and np.isfinite(out.std[fast, 3]).all()


def test_rtk_dual_keeps_the_dual_antenna_heading_and_signed_speed(outputs):
    out, _, v, cfg = outputs["rtk_dual"]
    ok = out.available
    assert cfg.heading_source == "dual_antenna"
    back = ok & (v < -2)
    assert np.median(out.z[back, 2]) < -2.5  # signed like the truth
    heading_ok = back & np.isclose(out.std[:, 3], cfg.heading.fixed_std_rad)
    assert np.all(np.abs(out.z[heading_ok, 3]) < np.radians(5))  # heading, not course
    types = set(np.unique(out.solution_type[ok]))
    assert SolutionType.RTK_FIXED in types
    assert np.isfinite(out.std[ok, :2]).all() and np.isfinite(out.dop[ok]).all()


def test_spp_sbas_is_single_or_sbas_metre_level(outputs):
    out, x, _, _ = outputs["spp_sbas"]
    ok = out.available
    assert set(np.unique(out.solution_type[ok])) <= {SolutionType.SINGLE, SolutionType.DGNSS}
    assert np.isfinite(out.std[ok, :2]).all() and np.isfinite(out.num_satellites[ok]).all()
    assert np.isfinite(out.dop[ok]).all()
    err = np.hypot(out.z[ok, 0] - x[ok], out.z[ok, 1])
    assert 1.0 < np.sqrt(np.mean(err[err < 20] ** 2)) < 5.0  # metre-level open sky
    c_out, cx, _, _ = _receive("spp_sbas", label=E.URBAN_CANYON, outliers={"enabled": False})
    c_ok = c_out.available
    c_err = np.hypot(c_out.z[c_ok, 0] - cx[c_ok], c_out.z[c_ok, 1])
    assert np.sqrt(np.mean(c_err**2)) > 10.0  # tens of metres in canyons


def test_phone_is_one_hertz_optimistic_and_slowly_wandering(outputs):
    out, x, _, _ = outputs["phone"]
    n = np.arange(N)
    assert not out.available[n % 5 != 4].any()  # 1 Hz: every 5th 5 Hz epoch
    assert out.available[n % 5 == 4].mean() > 0.9
    ok = out.available
    assert np.all(out.solution_type == SolutionType.UNKNOWN) and np.isnan(out.dop).all()
    assert np.isfinite(out.num_satellites[ok]).all() and np.isfinite(out.std[ok, :2]).all()
    err_x = out.z[ok, 0] - x[ok]
    std = out.std[ok, 0]
    assert np.median(np.abs(err_x) / std) > 0.9  # optimistic: the error exceeds its std
    # Long multipath: the error 10 s apart is still strongly alike.
    lag = 10  # fixes, 10 s at 1 Hz
    clean = np.abs(err_x) < 30
    both = clean[lag:] & clean[:-lag]
    assert np.corrcoef(err_x[lag:][both], err_x[:-lag][both])[0, 1] > 0.5


def test_l1l5_module_has_other_conventions(outputs):
    out, _, _, cfg = outputs["l1l5_module"]
    ok = out.available
    types = out.solution_type[ok]
    assert SolutionType.RTK_FIXED not in set(types)
    assert np.mean((types == SolutionType.DGNSS) | (types == SolutionType.RTK_FLOAT)) > 0.8
    assert 25 <= np.median(out.num_satellites[ok]) <= 35  # four constellations
    one_sigma, _, _, _ = _receive("l1l5_module", std_scale=1.0, dop_scale=1.0)
    # Same draws: the std is reported as a 2-sigma figure and the DOP is PDOP.
    np.testing.assert_allclose(out.std[ok], 2.0 * one_sigma.std[ok])
    np.testing.assert_allclose(out.dop[ok], cfg.dop_scale * one_sigma.dop[ok])
    assert cfg.dop_scale > 1.5


def test_every_profile_fills_latency_and_keeps_the_schema(outputs):
    for out, _, _, _ in outputs.values():
        np.testing.assert_array_equal(out.latency, 0.05)
        batched = schema.GnssEpochs(*(np.asarray(a, np.float32) if a.dtype == np.float64
                                      else a for a in out))
        frames = schema.SensorFrames(
            np.zeros((N * 20, 6), np.float32), np.zeros((N * 20, 10), np.float32),
            np.full(N * 20, 0.01, np.float32))
        schema.validate_inputs(frames, batched)  # raises on anything out of range


@pytest.mark.parametrize("profile", PROFILES)
def test_outliers_are_wild_and_carry_the_best_flags(profile):
    out, x, _, cfg = _receive(profile, speed=10.0, env={"open_sky": {"outlier_rate": 0.01}})
    ok = out.available
    err = np.hypot(out.z[:, 0] - x, out.z[:, 1])
    wild = ok & (err > 20.0)
    assert 0.004 < wild.sum() / ok.sum() < 0.02 and err[ok].max() > 300
    assert np.all(schema.has_geometry(out)[wild])
    if cfg.reports.solution_type:
        assert np.all(out.solution_type[wild] == cfg.max_solution_type)
    if profile == "rtk_dual":
        assert np.all(out.solution_type[wild] == SolutionType.RTK_FIXED)
        assert np.median(np.hypot(out.std[wild, 0], out.std[wild, 1])) < 0.03  # ~2 cm
    if cfg.reports.std:  # as confident as its best clean fixes
        best = ok & ~wild & np.isfinite(out.std[:, 0])
        assert np.median(out.std[wild, 0]) <= 1.5 * np.percentile(out.std[best, 0], 50)


def test_outliers_appear_in_the_default_rates():
    cfg = config.get_data_config("tiny").gnss
    rates = [cfg.env[e].outlier_rate for e in ("open_sky", "urban_canyon", "dense_canopy")]
    assert all(1e-4 <= r <= 1e-3 for r in rates)
    assert tuple(cfg.outliers.magnitude_m) == (20.0, 2000.0)


@pytest.mark.parametrize("mode", ["stale", "dead_reckoning"])
@pytest.mark.parametrize("profile", PROFILES)
def test_tunnel_fills_follow_the_profile(profile, mode):
    label = np.where((np.arange(N) % 1000) > 700, E.TUNNEL, E.OPEN_SKY)
    probs = {"stale": (1.0, 0.0), "dead_reckoning": (0.0, 1.0)}[mode]
    out, _, _, cfg = _receive(
        profile, label=label, speed=10.0, tunnel={"p_stale": probs[0], "p_dead_reckoning": probs[1]}
    )
    inside = label == E.TUNNEL
    n = np.arange(N)
    on_rate = n % cfg.rate_divisor == cfg.rate_divisor - 1
    assert out.available[inside & on_rate].all() and not out.available[inside & ~on_rate].any()
    if cfg.reports.dop or cfg.reports.satellites:  # flagged as having no geometry
        assert not schema.has_geometry(out)[inside & on_rate].any()


def test_latency_per_route_within_its_profile_range():
    cfg = config.get_data_config("default")
    for name in PROFILES:
        lo, hi = gnss.profile_config(cfg.gnss, name).latency_range_s
        assert 0.0 <= lo <= hi <= 0.2, name
    for split in ("train_short", "test"):
        routes = range(0, 120)
        drawn = [datasets.route_receiver(cfg, split, r) for r in routes]
        by_profile = collections.defaultdict(list)
        for name, latency in drawn:
            by_profile[name].append(latency)
        for name, lats in by_profile.items():
            lo, hi = gnss.profile_config(cfg.gnss, name).latency_range_s
            assert lo <= min(lats) and max(lats) <= hi
            assert len(lats) < 3 or np.ptp(lats) > 0  # drawn per route
    # The field in a generated segment is the route's latency, constant in time.
    tiny = config.get_data_config("tiny")
    tiny.test.num_segments = 12
    d = datasets.generate_split(tiny, "test")
    lat = datasets.segment_vehicles(tiny, "test")["latency_s"]
    assert d.gnss.latency.dtype == np.float32
    np.testing.assert_allclose(d.gnss.latency, np.broadcast_to(lat[:, None], d.gnss.latency.shape),
                               rtol=1e-6)


def test_held_out_profile_only_in_test():
    cfg = config.get_data_config("default")
    held = cfg.gnss.held_out
    for split in ("train_short", "train_long"):
        names = datasets.segment_receivers(cfg, split)
        assert names.shape == (cfg[split].num_segments,)
        assert held not in set(names)
        assert set(names) == set(PROFILES) - {held}
    test = collections.Counter(datasets.segment_receivers(cfg, "test"))
    assert set(test) == set(PROFILES) and min(test.values()) >= 25
    assert set(datasets.segment_receivers(cfg, "trip")) == {"rtk_dual"}
    bad = config.get_data_config("tiny")
    bad.train_long.receiver_mix[held] = 0.5
    with pytest.raises(ValueError, match="held out"):
        datasets.segment_receivers(bad, "train_long")
    bad.train_long.receiver_mix = {"gps_from_mars": 1.0}
    with pytest.raises(ValueError, match="unknown profile"):
        datasets.generate_split(bad, "train_long", 0, 1)


def test_segment_receivers_are_pure_and_indexable():
    cfg = config.get_data_config("default")
    whole = datasets.segment_receivers(cfg, "test")
    np.testing.assert_array_equal(datasets.segment_receivers(cfg, "test", [7, 0, 150]),
                                  whole[[7, 0, 150]])
    keep = cfg.test.segments_per_route
    assert all(len(set(whole[r * keep : (r + 1) * keep])) == 1 for r in range(len(whole) // keep))
    other = cfg.copy_and_resolve_references()
    other.seed = 3
    assert not np.array_equal(datasets.segment_receivers(other, "test"), whole)


def test_trip_tunnels_emit_fixes_flagged_as_without_geometry():
    cfg = config.get_data_config("tiny")
    cfg.trip.duration_s = 600.0
    trip = datasets.generate_split(cfg, "trip")
    g = trip.gnss
    tunnel = trip.environment[0] == E.TUNNEL
    emitted = tunnel & g.available[0]
    assert emitted.sum() >= 10
    assert np.all(g.dop[0][emitted] >= 99.0) and np.all(g.num_satellites[0][emitted] < 4)
    assert not np.asarray(schema.has_geometry(g))[0][emitted].any()
    # Stale: they repeat an RTK-looking fix with its small std.
    assert np.all(g.solution_type[0][emitted] >= SolutionType.SINGLE)
