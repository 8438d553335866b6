"""Datasets: determinism, rates and shapes, selection, cache."""

import json
import os

import jax
import numpy as np
import pytest

from configs import tiny
from jaxfuse import schema, training_data
from jaxfuse.sim import config, datasets


def _equal(a: schema.Drive, b: schema.Drive) -> bool:
    return all(
        x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


@pytest.fixture(scope="module")
def cfg():
    return config.get_data_config("tiny")


@pytest.fixture(scope="module")
def test_split(cfg):
    return datasets.generate_split(cfg, "test")


def test_same_seed_gives_bit_identical_data_however_sliced(cfg, test_split):
    assert _equal(test_split, datasets.generate_split(cfg, "test"))
    assert _equal(
        jax.tree.map(lambda a: a[1:3], test_split), datasets.generate_split(cfg, "test", 1, 2)
    )
    # Route 1 of train_short simulated alone equals it simulated beside route 0.
    both = datasets.generate_split(cfg, "train_short")
    alone = datasets.generate_split(cfg, "train_short", 5, 2)
    assert _equal(jax.tree.map(lambda a: a[5:7], both), alone)
    shuffled = datasets.segments(cfg, "test", [3, 0, 2])
    assert _equal(jax.tree.map(lambda a: a[[3, 0, 2]], test_split), shuffled)
    other = cfg.copy_and_resolve_references()
    other.seed = 1
    assert not np.array_equal(datasets.generate_split(other, "test").truth, test_split.truth)


def test_train_and_test_routes_never_share_a_seed(cfg):
    assert len(set(datasets.SPLIT_IDS.values())) == len(datasets.SPLIT_IDS)
    long = datasets.generate_split(cfg, "train_long")
    test = datasets.generate_split(cfg, "test")
    assert not np.array_equal(long.frames.imu, test.frames.imu)


def test_rates_shapes_and_dtypes(cfg, test_split):
    d = test_split
    b, t = 4, 2000  # 20 s at 100 Hz
    assert d.truth.shape == (b, t, 4) and d.frames.imu.shape == (b, t, schema.IMU_DIM)
    assert d.frames.chassis.shape == (b, t, schema.CHASSIS_DIM)
    assert d.gnss.z.shape == (b, 100, 4) and d.environment.shape == (b, 100)  # 5 Hz
    assert schema.predictions_per_update(d) == 20
    assert d.truth.dtype == np.float32 and d.gnss.solution_type.dtype == np.int32
    assert d.environment.dtype == np.int32 and d.gnss.available.dtype == bool
    np.testing.assert_allclose(d.frames.dt, 0.01)
    assert np.all((d.truth[..., 3] >= -np.pi) & (d.truth[..., 3] < np.pi))
    short = datasets.generate_split(cfg, "train_short", 0, 2)
    assert short.truth.shape == (2, 500, 4) and short.gnss.z.shape == (2, 25, 4)
    slow = cfg.copy_and_resolve_references()
    slow.gnss_rate_hz = 2.5
    assert datasets.generate_split(slow, "test", 0, 1).gnss.z.shape == (1, 50, 4)


def test_initial_state_is_the_truth_one_step_before(test_split):
    d = test_split
    np.testing.assert_array_equal(d.initial_state[:, :2], 0.0)  # re-centred
    x0, v0, psi0 = d.initial_state[:, 0], d.initial_state[:, 2], d.initial_state[:, 3]
    step = d.truth[:, 0, 0] - x0
    np.testing.assert_allclose(step, v0 * np.cos(psi0) * 0.01, atol=2e-3)

def test_gnss_lives_in_the_segment_frame(cfg):
    # GNSS z lives in the same frame: the RTK receiver's fixed fixes sit on the truth.
    rtk = cfg.copy_and_resolve_references()
    rtk.test.receiver_mix = {"rtk_dual": 1.0}
    d = datasets.generate_split(rtk, "test")
    ok = d.gnss.available & (d.gnss.solution_type == schema.SolutionType.RTK_FIXED)
    err = np.linalg.norm(d.gnss.z[..., :2] - schema.epoch_truth(d)[..., :2], axis=-1)
    assert ok.any() and np.median(err[ok]) < 2.0


def test_jitter_option_keeps_dt_as_data(cfg):
    jit = cfg.copy_and_resolve_references()
    jit.dt_jitter = 0.1
    d = datasets.generate_split(jit, "test", 0, 1)
    assert 0.005 < np.std(d.frames.dt) / 0.01 * 0.1 < 0.02 and np.all(d.frames.dt > 0)


def test_train_short_is_drawn_where_gnss_is_poor(cfg):
    many = cfg.copy_and_resolve_references()
    many.train_short.num_segments = 48
    many.train_long.num_segments = 48
    poor = {
        split: datasets.poor_epochs(
            datasets.generate_split(many, split), many, datasets.segment_receivers(many, split)
        ).mean()
        for split in ("train_short", "train_long")
    }
    assert poor["train_short"] > poor["train_long"] + 0.1 and 0.3 < poor["train_short"] < 0.8


def test_cache_round_trip_and_invalidation(cfg, tmp_path):
    first = datasets.load_or_generate(cfg, "test", str(tmp_path))
    manifest = json.loads((tmp_path / "test.json").read_text())
    assert manifest["config_hash"] == datasets.config_hash(cfg) and manifest["segments"] == 4
    mtime = os.path.getmtime(tmp_path / "test.npz")
    assert _equal(first, datasets.load_or_generate(cfg, "test", str(tmp_path)))
    assert os.path.getmtime(tmp_path / "test.npz") == mtime  # read, not rewritten
    changed = cfg.copy_and_resolve_references()
    changed.gnss.doppler.reported_std = 0.05
    regenerated = datasets.load_or_generate(changed, "test", str(tmp_path))
    assert not _equal(first, regenerated)
    (tmp_path / "test.npz").write_bytes(b"half-written")  # a torn file is never read
    assert _equal(regenerated, datasets.load_or_generate(changed, "test", str(tmp_path)))
    whole = (tmp_path / "test.npz").read_bytes()
    (tmp_path / "test.npz").write_bytes(whole[: len(whole) // 2])  # truncated on disk
    assert _equal(regenerated, datasets.load_or_generate(changed, "test", str(tmp_path)))
    damaged = bytearray(whole)
    damaged[len(whole) // 2] ^= 0xFF  # one flipped byte inside an (uncompressed) array
    (tmp_path / "test.npz").write_bytes(bytes(damaged))
    assert _equal(regenerated, datasets.load_or_generate(changed, "test", str(tmp_path)))
    assert (tmp_path / "test.npz").read_bytes() == whole  # regenerated, bit for bit
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]


def test_trip_is_one_long_drive(cfg):
    trip = datasets.generate_split(cfg, "trip")
    assert trip.truth.shape == (1, 12000, 4)
    lay = datasets.layout(config.get_data_config("default"), "trip")
    assert lay.window == 180_000 and lay.keep == 1  # the 30 min trail trip


def test_paper_scale_counts():
    paper = config.get_data_config("paper")
    assert (
        paper.train_short.num_segments,
        paper.train_long.num_segments,
        paper.test.num_segments,
    ) == (10719, 18869, 1062)
    assert (paper.train_short.duration_s, paper.train_long.duration_s) == (5.0, 20.0)


def test_the_main_job_fits_baselines_on_the_splits_it_trained_on_without_simulating_again():
    cfg = tiny.get_config()
    got = training_data.baseline_drives_of(cfg, training_data.simulated(cfg))
    want = training_data.baseline_drives(cfg, "no_logs")  # simulated afresh
    assert len(got) == len(want) == 2
    for g, w in zip(got, want, strict=True):
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(w), strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
