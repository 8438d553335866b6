"""Training on recorded drives: finding, caching and windowing logs, the split by drive,
the simulator share and fine-tuning from a checkpoint (kill -9 and resume on logs:
``tests/test_training.py``)."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from configs import tiny
from jaxfuse import schema, training, training_data
from jaxfuse.io import logformat
from jaxfuse.io import segments as seg
from jaxfuse.sim import datasets

REPO = Path(__file__).resolve().parents[1]
RATE_HZ, R = 100.0, 20


def _config(logs=(), share=0.0):
    config = tiny.get_config()
    config.logs.train = tuple(str(p) for p in logs)
    config.logs.sim_share = share
    config.data.train_short.num_segments = 200  # a pool the share draws from
    return config


@pytest.fixture(scope="module")
def log_root(tmp_path_factory):
    """Six 60 s drives of the receiver no training split holds, as open-format logs."""
    root = tmp_path_factory.mktemp("logs")
    cfg = datasets.drives_config(tiny.get_config().data, "l1l5_module", 6, 60.0, seed=11)
    datasets.write_logs(cfg, root)
    return root


def test_find_drives_walks_folders_and_names_what_it_cannot_use(log_root, tmp_path):
    found = seg.find_drives([log_root])
    assert [s.kind for s in found] == ["log"] * 6
    assert seg.find_drives([log_root / "drive_003"])[0].paths == ((log_root / "drive_003"),)
    route = tmp_path / "dongle|2018-08-02--08-34-47"
    for number in (3, 4, 7):
        (route / str(number) / "processed_log").mkdir(parents=True)
    runs = seg.find_drives([tmp_path])
    assert [len(s.paths) for s in runs] == [2, 1]  # 3-4 share a clock; 7 does not
    with pytest.raises(FileNotFoundError, match="nowhere"):
        seg.find_drives([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no drive"):
        seg.find_drives([tmp_path / "empty"])


def test_windows_with_a_gap_in_the_truth_are_dropped_and_counted():
    from conftest import synthetic_drive

    drive = synthetic_drive(50)  # 1000 steps
    truth = np.array(drive.truth)
    truth[610:620] = np.nan
    windows = seg.window_starts([drive._replace(truth=truth)], 200, 100)
    assert windows.dropped == 2  # the windows starting at 500 and 600
    assert 500 not in windows.start and 600 not in windows.start and 700 in windows.start
    for s in windows.start:
        assert np.isfinite(truth[s : s + 200]).all()


def test_a_validation_window_never_shares_a_drive_or_steps_with_training():
    split = seg.split_by_drive([3000, 4000, 5000, 6000, 7000], 0.4, seed=0)
    trained = {i for i, (lo, hi) in enumerate(split.train) if hi > lo}
    held = {i for i, (lo, hi) in enumerate(split.validation) if hi > lo}
    assert len(held) == 2 and not trained & held and trained | held == set(range(5))
    single = seg.split_by_drive([6000], 0.2, seed=0)
    from conftest import synthetic_drive

    drive = synthetic_drive(300)
    train = seg.window_starts([drive], 1000, 500, single.train)
    validation = seg.window_starts([drive], 1000, 1000, single.validation)
    assert train.start.size and validation.start.size
    assert (train.start + 1000).max() <= validation.start.min()


def test_a_log_at_another_gnss_rate_is_resampled_exactly_or_refused():
    from conftest import synthetic_drive

    ten_hz = synthetic_drive(40, r=10)
    conformed = seg.conform(ten_hz, "ten_hz", RATE_HZ, R)
    assert schema.predictions_per_update(conformed) == R
    np.testing.assert_array_equal(conformed.gnss.z, np.asarray(ten_hz.gnss.z)[1::2])
    one_hz = synthetic_drive(8, r=100)
    conformed = seg.conform(one_hz, "one_hz", RATE_HZ, R)
    assert schema.predictions_per_update(conformed) == R
    np.testing.assert_array_equal(conformed.frames.imu, one_hz.frames.imu)
    np.testing.assert_array_equal(conformed.gnss.available[4::5], one_hz.gnss.available)
    assert not conformed.gnss.available.reshape(8, 5)[:, :4].any()
    for name in ("z", "std", "latency", "solution_type"):
        np.testing.assert_array_equal(getattr(conformed.gnss, name)[4::5],
                                      getattr(one_hz.gnss, name))
    assert np.isnan(conformed.gnss.z.reshape(8, 5, 4)[:, :4]).all()
    assert (conformed.gnss.solution_type.reshape(8, 5)[:, :4] == schema.SolutionType.NONE).all()
    np.testing.assert_array_equal(schema.decimate_gnss(conformed, 5).gnss.z, one_hz.gnss.z)
    with pytest.raises(ValueError, match="R = 20"):
        seg.conform(synthetic_drive(20, r=30), "slow", RATE_HZ, R)
    fast = synthetic_drive(20)
    fast = fast._replace(frames=fast.frames._replace(dt=fast.frames.dt * 0.5))
    with pytest.raises(ValueError, match=r"fast: cycles of 0\.1 s .* 1\.42 times"):
        seg.conform(fast, "fast", RATE_HZ, R)  # R = 20 steps, but of 5 ms


def test_a_log_is_read_once_then_served_from_its_cache(log_root, tmp_path, monkeypatch):
    source = seg.find_drives([log_root / "drive_000"])[0]
    first, key = seg.cache_drive(source, tmp_path, RATE_HZ, R)
    truth = np.array(first.truth)  # a copy: the memory map sees the damage below

    def refuse(path):
        raise AssertionError(f"read {path} again")

    monkeypatch.setattr(logformat, "read_log", refuse)
    again, key_again = seg.cache_drive(source, tmp_path, RATE_HZ, R)
    assert key_again == key and isinstance(again.truth, np.memmap)
    np.testing.assert_array_equal(again.truth, truth)
    monkeypatch.undo()
    damaged = next((tmp_path / key[:24]).glob("truth.npy"))
    data = bytearray(damaged.read_bytes())
    data[-3] ^= 0xFF
    damaged.write_bytes(bytes(data))
    reread, _ = seg.cache_drive(source, tmp_path, RATE_HZ, R)
    np.testing.assert_array_equal(reread.truth, truth)


@pytest.mark.parametrize("share", [0.0, 0.25])
def test_the_simulator_share_is_respected(log_root, tmp_path, share):
    data = training_data.load(_config([log_root], share), tmp_path)
    for stage in data.stages:
        simulated = len(stage) - len(stage.parts[0])
        assert simulated == round(share / (1 - share) * len(stage.parts[0]))
        assert abs(simulated / len(stage) - share) < 0.02
    assert data.summary["validation_drives"] and data.validation.truth.shape[1] == 2000


def test_fine_tuning_on_logs_lowers_the_loss_on_held_out_logs(log_root, main_job, tmp_path):
    """From the main job's checkpoint (a tiny model trained on the simulator)."""
    pretrained_dir = main_job[0]
    config = _config([log_root / f"drive_00{i}" for i in range(4)], 0.25)
    config.train.init = str(pretrained_dir)
    config.train.checkpoint_every = 1000  # saves (and validates) only at the end
    config.train.learning_rate = 3e-3
    config.train.long_epochs = 0  # the 5 s stage alone: one train step to compile
    config.logs.test = (str(log_root / "drive_004"), str(log_root / "drive_005"))
    held_out, names = training_data.test_windows(config, tmp_path / "cache")
    assert set(names) == {f"{log_root.name}/drive_004", f"{log_root.name}/drive_005"}
    model, before = training.restore_params(pretrained_dir / "best")
    loss = training.make_eval_loss(model, config.loss)
    _, state = training.train(config, tmp_path / "finetuned")
    assert float(loss(state.params, held_out).total) < float(loss(before, held_out).total)
    validated = [json.loads(line) for line in (tmp_path / "finetuned" / "metrics.jsonl")
                 .read_text().splitlines() if "validation_loss" in line]
    assert [entry["step"] for entry in validated] == [0, int(state.step)]


def test_a_fine_tune_that_only_hurts_returns_the_model_it_started_from(log_root, main_job,
                                                                      tmp_path):
    pretrained_dir = main_job[0]
    config = _config([log_root / f"drive_00{i}" for i in range(4)], 0.0)
    config.train.init = str(pretrained_dir)
    config.train.checkpoint_every = 1000
    config.train.learning_rate = 100.0  # every step overshoots
    config.train.long_epochs = 0
    _, before = training.restore_params(pretrained_dir / "best")
    training.train(config, tmp_path / "ruined")
    _, best = training.restore_params(tmp_path / "ruined" / "best")
    for got, start in zip(jax.tree.leaves(best), jax.tree.leaves(before), strict=True):
        np.testing.assert_array_equal(got, start)
