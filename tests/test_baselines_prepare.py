"""prepare_baselines: fits once, detects damaged files and fits them again, one process
at a time."""

import json
import os
import socket
import subprocess
import sys
import threading

import ml_collections
import pytest

from configs import default
from conftest import synthetic_drive
from jaxfuse import integrity
from jaxfuse.baselines import agrobot, ekf, prepare


def _config():
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.loss = default.get_loss_config()
    config.baselines = default.get_baselines_config()
    config.baselines.update(ekf_fit_steps=2, agrobot_steps=2, agrobot_max_windows=16)
    return config


@pytest.fixture(scope="module")
def drives():
    return [synthetic_drive(6, seed=1, batch=2), synthetic_drive(6, seed=2, batch=2)]


def test_fits_once_then_refits_a_truncated_file(tmp_path, drives, capsys):
    made = []  # drives may come from a function, called only when something is fitted
    ekf_path, agrobot_dir = prepare.prepare_baselines(_config(), tmp_path,
                                                      lambda: made.append(1) or drives)
    assert made == [1]
    ekf.load_params(ekf_path)
    agrobot.load(agrobot_dir)
    weights = (agrobot_dir / agrobot.PARAMS_FILE).stat().st_mtime_ns
    assert "Fitted the tuned EKF" in capsys.readouterr().out

    text = ekf_path.read_bytes()
    ekf_path.write_bytes(text[: len(text) // 3])  # an interrupted copy, say
    with pytest.raises(integrity.DamagedFileError):
        ekf.load_params(ekf_path)
    prepare.prepare_baselines(_config(), tmp_path, drives)
    out = capsys.readouterr().out
    assert "damaged" in out and "Fitted the tuned EKF" in out and "Agrobot" not in out
    ekf.load_params(ekf_path)  # valid again
    assert (agrobot_dir / agrobot.PARAMS_FILE).stat().st_mtime_ns == weights  # kept
    assert not (tmp_path / prepare.LOCK_FILE).exists()

    prepare.prepare_baselines(_config(), tmp_path, drives)  # all valid: nothing to do
    assert capsys.readouterr().out == ""
    # Nor is a function that makes the drives called: nothing needs them.
    prepare.prepare_baselines(_config(), tmp_path, lambda: pytest.fail("drives were made"))


def test_lock_keeps_a_second_preparation_out(tmp_path, drives):
    with prepare.directory_lock(tmp_path):
        with pytest.raises(prepare.LockTimeout, match="held by"):
            prepare.prepare_baselines(_config(), tmp_path, drives, timeout_s=0.3)
        assert not (tmp_path / prepare.EKF_FILE).exists()
    # A waiter gets the folder once the holder lets go, and then finds the files ready.
    entered = threading.Event()

    def hold():
        with prepare.directory_lock(tmp_path):
            entered.set()
            prepare.prepare_baselines(_config(), tmp_path / "inner", drives)
            threading.Event().wait(0.5)

    holder = threading.Thread(target=hold)
    holder.start()
    entered.wait()
    with prepare.directory_lock(tmp_path, timeout_s=60, poll_s=0.05):
        assert (tmp_path / "inner" / prepare.EKF_FILE).exists()
    holder.join()


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, drives):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = tmp_path / prepare.LOCK_FILE
    lock.write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    with prepare.directory_lock(tmp_path, timeout_s=5):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()
