"""GNSS receiver: each effect visible where switched on, absent where off; labels match."""

import numpy as np
import pytest

from jaxfuse.schema import Environment, SolutionType
from jaxfuse.sim import config, datasets, gnss, summary

N = 15000  # epochs per synthetic run (50 min at 5 Hz)
SPEED = 10.0
E = Environment


def _receiver(label, place=None, progress=None, speed=SPEED, seed=0, **changes):
    """Receive a straight east-bound drive with the given per-epoch environment."""
    cfg = config.get_data_config("tiny").gnss
    for key, value in changes.items():
        node = cfg
        *path, last = key.split("__")
        for p in path:
            node = node[p]
        node[last] = value
    t = 0.2 * (np.arange(N) + 1)
    x = speed * t
    zeros = np.zeros(N)
    truth = gnss.EpochTruth(
        t=t[None],
        x=x[None],
        y=zeros[None],
        v=np.full((1, N), speed),
        psi=zeros[None],
        x_fix=x[None],
        y_fix=zeros[None],
        v_fix=np.full((1, N), speed),
        psi_fix=zeros[None],
        distance=np.abs(x)[None],
    )
    label = np.broadcast_to(np.asarray(label), (N,))
    env = gnss.EpochEnvironment(
        place=np.broadcast_to(label if place is None else place, (N,))[None],
        label=label[None],
        progress=(np.ones(N) if progress is None else progress)[None],
        severity=np.ones((1, N)),
        outage_epoch=np.full((1, N), -1),
    )
    out = gnss.receiver(truth, env, [np.random.default_rng(seed)], cfg)
    err = np.hypot(out.z[0, :, 0] - x, out.z[0, :, 1])
    return out, err, cfg


def _ok(out):
    return out.available[0]


@pytest.fixture(scope="module")
def canyon():
    return _receiver(E.URBAN_CANYON)


@pytest.fixture(scope="module")
def open_sky():
    return _receiver(E.OPEN_SKY)


def test_open_sky_is_rtk_fixed_and_honest(open_sky):
    out, err, _ = open_sky
    ok = _ok(out)
    fixed = ok & (out.solution_type[0] == SolutionType.RTK_FIXED)
    assert 0.8 < fixed.mean() < 0.95
    other = set(np.unique(out.solution_type[0][ok])) - {SolutionType.RTK_FIXED}
    assert {SolutionType.RTK_FLOAT, SolutionType.DGNSS} <= other  # episodes occur
    assert np.percentile(err[fixed], 50) < 0.03  # cm-level
    std = np.hypot(out.std[0, :, 0], out.std[0, :, 1])
    assert np.median(err[fixed] / std[fixed]) < 2.0
    assert np.median(out.num_satellites[0][ok]) >= 16 and np.median(out.dop[0][ok]) < 1.2


def test_canyon_reported_std_understates_the_error(canyon, open_sky):
    out, err, _ = canyon
    ok = _ok(out)
    std = np.hypot(out.std[0, :, 0], out.std[0, :, 1])
    rmse = np.sqrt(np.mean(err[ok] ** 2))
    assert rmse / np.median(std[ok]) > 3.0
    assert np.median(err[ok] / std[ok]) > 2.5
    assert np.mean(out.solution_type[0][ok] <= SolutionType.DGNSS) > 0.7
    o_out = open_sky[0]
    assert np.median(out.num_satellites[0][ok]) < np.median(o_out.num_satellites[0][_ok(o_out)])
    assert np.median(out.dop[0][ok]) > 2 * np.median(o_out.dop[0][_ok(o_out)])


def test_nlos_bias_is_slowly_varying_and_switchable(canyon):
    out, _, _ = canyon
    ok = _ok(out)
    std = np.hypot(out.std[0, :, 0], out.std[0, :, 1])[ok]
    clean = dict(outliers__enabled=False)  # keep the RMS about the NLOS term
    _, err_on, _ = _receiver(E.URBAN_CANYON, **clean)
    _, err_off, _ = _receiver(E.URBAN_CANYON, nlos__enabled=False, **clean)
    assert np.sqrt(np.mean(err_on[ok] ** 2)) > 1.5 * np.sqrt(np.mean(err_off[ok] ** 2))
    # The misreported covariance comes from NLOS: without it the std is nearly honest.
    assert np.median(err_on[ok] / std) > 2.5 > 1.8 > np.median(err_off[ok] / std)
    # Correlated over seconds: the cross-track error one second apart is alike.
    out, _, _ = _receiver(E.URBAN_CANYON, **clean)
    y = np.nan_to_num(out.z[0, :, 1])
    lag = 5
    both = ok[lag:] & ok[:-lag]
    assert np.corrcoef(y[lag:][both], y[:-lag][both])[0, 1] > 0.4
    # Cross-track (y, the heading is east) is worse than along-track.
    x_err = out.z[0, :, 0] - SPEED * 0.2 * (np.arange(N) + 1)
    assert np.std(y[ok]) > 1.5 * np.std(x_err[ok])


def test_outliers_are_rare_wild_and_plausibly_flagged():
    out, err, _ = _receiver(E.OPEN_SKY, env__open_sky__outlier_rate=0.01)
    ok = _ok(out)
    wild = ok & (err > 15.0)
    assert 0.005 < wild.mean() < 0.015 and err[ok].max() > 300
    assert np.all(out.solution_type[0][wild] >= SolutionType.SINGLE)
    assert np.median(out.num_satellites[0][wild]) >= 14  # looks like any open-sky epoch
    _, err_off, _ = _receiver(E.OPEN_SKY, outliers__enabled=False)
    assert np.nanmax(err_off) < 15.0


def test_canopy_drops_epochs_and_floats():
    out, _, _ = _receiver(E.DENSE_CANOPY)
    assert 0.75 < out.available.mean() < 0.95
    types = out.solution_type[0][_ok(out)]
    assert 0.25 < np.mean(types == SolutionType.RTK_FLOAT) < 0.55
    off, _, _ = _receiver(E.DENSE_CANOPY, env__dense_canopy__p_drop=0.0)
    assert off.available.mean() > 0.99


@pytest.mark.parametrize("mode", ["silent", "stale", "dead_reckoning"])
def test_tunnel_behaviour(mode):
    label = np.where((np.arange(N) % 3000) > 2000, E.TUNNEL, E.OPEN_SKY)
    probs = {"silent": (0.0, 0.0), "stale": (1.0, 0.0), "dead_reckoning": (0.0, 1.0)}[mode]
    out, err, cfg = _receiver(label, tunnel__p_stale=probs[0], tunnel__p_dead_reckoning=probs[1])
    inside = label == E.TUNNEL
    if mode == "silent":
        assert not out.available[0][inside].any()
        assert np.all(out.solution_type[0][inside] == SolutionType.NONE)
        return
    assert out.available[0][inside].all()
    assert np.all(out.dop[0][inside] == cfg.tunnel.stale_dop)
    assert np.all(out.num_satellites[0][inside] <= 3)
    z = out.z[0, :, 0]
    if mode == "stale":
        # The last fix before the tunnel, repeated with its flags; the car moves on.
        for start in range(2001, N, 3000):
            assert np.ptp(z[start : start + 999]) == 0.0
    else:
        # Extrapolated at the last speed: plausible first, then the error grows.
        assert np.all(out.solution_type[0][inside] == SolutionType.SINGLE)
        assert np.ptp(z[2100:2900]) > 100.0
    assert err[inside].max() > 5.0


def test_reacquisition_climbs_the_ladder_with_jumps():
    progress = (np.arange(N) % 150) / 150.0  # 30 s episodes
    out, err, cfg = _receiver(E.REACQUISITION, place=E.OPEN_SKY, progress=progress)
    ok = _ok(out)
    kind = out.solution_type[0]
    ladder = cfg.reacquisition.ladder
    assert np.all(kind[ok & (progress < ladder[1])] == SolutionType.SINGLE)
    assert np.all(kind[ok & (progress < ladder[3])] < SolutionType.RTK_FIXED)
    assert np.mean(kind[ok & (progress >= ladder[3])] == SolutionType.RTK_FIXED) > 0.5
    early, late = ok & (progress < 0.25), ok & (progress > 0.8)
    assert np.median(err[early]) > 5 * np.median(err[late])


def test_doppler_and_heading():
    o_out, _, cfg = _receiver(E.OPEN_SKY)
    c_out, _, _ = _receiver(E.URBAN_CANYON)
    v_open = o_out.z[0, :, 2][_ok(o_out)] - SPEED
    v_canyon = c_out.z[0, :, 2][_ok(c_out)] - SPEED
    assert np.sqrt(np.mean(v_open**2)) < 0.05 < 0.2 < np.sqrt(np.mean(v_canyon**2))
    psi = o_out.z[0, :, 3]
    fixed = np.isclose(o_out.std[0, :, 3], cfg.heading.fixed_std_rad)
    assert np.percentile(np.abs(psi[fixed]), 95) < np.radians(1.0)  # sub-degree
    psi_c = c_out.z[0, :, 3]
    valid = np.isfinite(psi_c)
    assert 0.2 < np.mean(~valid[_ok(c_out)]) < 0.6  # invalid when not fixed ...
    garbage = valid & (np.abs(psi_c) > np.radians(20))
    assert 0.01 < garbage.mean() < 0.2  # ... or garbage, with a plausible std
    assert np.all(c_out.std[0, garbage, 3] < np.radians(5))
    slow, _, _ = _receiver(E.OPEN_SKY, speed=0.2)
    fixed_slow = np.isclose(slow.std[0, :, 3], cfg.heading.fixed_std_rad)
    assert np.std(slow.z[0, fixed_slow, 3]) > 3 * np.std(psi[fixed])  # unreliable when slow


def test_latency_shifts_fixes_back_along_the_path():
    cfg = config.get_data_config("tiny")
    drive = datasets.generate_split(cfg, "trip")
    r = 20
    rec = summary.epoch_records(drive, cfg)
    fixed = rec["available"] & (rec["type"] == SolutionType.RTK_FIXED)
    v = np.abs(drive.truth[0, r - 1 :: r, 2])
    fast = fixed & (v > 5.0)
    latency = drive.gnss.latency[0]
    lo, hi = cfg.gnss.latency_range_s  # the trip's rtk_dual receiver
    assert np.ptp(latency) == 0.0 and lo <= latency[0] <= hi  # one latency per route
    assert np.median(rec["err"][fast] / v[fast]) == pytest.approx(latency[0], rel=0.15)
    assert np.median(rec["err_fix"][fast]) < 0.05
    cfg.gnss.latency_range_s = (0.0, 0.0)
    rec0 = summary.epoch_records(datasets.generate_split(cfg, "trip"), cfg)
    fixed0 = rec0["available"] & (rec0["type"] == SolutionType.RTK_FIXED) & (v > 5.0)
    assert np.median(rec0["err"][fixed0]) < 0.05


def test_environment_labels_match_the_effects():
    cfg = config.get_data_config("tiny")
    cfg.test.num_segments = 40
    cfg.test.tunnel_mode = "silent"
    drive = datasets.generate_split(cfg, "test")
    rec = summary.epoch_records(drive, cfg)
    env, ok = rec["env"], rec["available"]
    present = set(np.unique(env))
    assert {E.OPEN_SKY, E.URBAN_CANYON} <= present and len(present) >= 4
    if E.TUNNEL in present:
        assert not ok[env == E.TUNNEL].any()
    p95 = {
        e: np.percentile(rec["err_fix"][ok & (env == e)], 95)
        for e in present
        if (ok & (env == e)).sum() > 50
    }
    assert p95[E.URBAN_CANYON] > 5 * p95[E.OPEN_SKY]
    # Re-acquisition only follows an outage.
    lab = drive.environment
    for seg in range(lab.shape[0]):
        first = np.flatnonzero(lab[seg] == E.REACQUISITION)
        if first.size and first[0] > 0:
            assert lab[seg, first[0] - 1] in (E.TUNNEL, E.OVERPASS)
