"""Fit the tuned EKF and train Agrobot once, into a folder that several processes share.

:func:`prepare_baselines` fits the tuned EKF (:mod:`jaxfuse.baselines.fit_ekf`) and trains
Agrobot (:mod:`jaxfuse.baselines.agrobot`) on the same training data the learned filter
sees (the simulator's train_long + train_short mixture, every receiver of it), unless the
folder already holds valid files. Files are written atomically with a content digest
(:mod:`jaxfuse.integrity`), so a truncated or damaged file is detected on reading,
reported, and fitted again.

Only one process prepares a folder at a time: it holds ``DIR/.prepare.lock``, created with
``O_CREAT | O_EXCL`` and holding its pid and host. Another process waits for it (polling,
up to ``timeout_s``) and then finds the files ready. A lock left by a dead process (its
pid is gone on this host, or an empty lock file older than :data:`EMPTY_LOCK_STALE_S`) is
taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import ml_collections

from jaxfuse import integrity, schema
from jaxfuse.baselines import agrobot, ekf, fit_ekf

EKF_FILE = "ekf_tuned.json"
AGROBOT_DIR = "agrobot"
LOCK_FILE = ".prepare.lock"
EMPTY_LOCK_STALE_S = 30.0  # a lock file with no pid yet, older than this, is abandoned


class LockTimeout(TimeoutError):
    """Another live process held the folder's lock for longer than the timeout."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _holder(lock: Path) -> dict | None:
    """The lock's record, or None if it cannot be read (being written, or garbage)."""
    try:
        return json.loads(lock.read_text())
    except (OSError, ValueError):
        return None


def _is_stale(lock: Path, record: dict | None) -> bool:
    if record is None or not isinstance(record.get("pid"), int):
        try:
            return time.time() - lock.stat().st_mtime > EMPTY_LOCK_STALE_S
        except FileNotFoundError:
            return False
    if record.get("host") != socket.gethostname():
        return False  # a pid on another host cannot be checked: wait for it
    return not _pid_alive(record["pid"])


@contextlib.contextmanager
def directory_lock(directory: Path, timeout_s: float = 3600.0,
                   poll_s: float = 0.5) -> Iterator[Path]:
    """Hold ``directory/.prepare.lock`` for the ``with`` block (see the module doc).

    Raises:
      LockTimeout: a live process held it for ``timeout_s``.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lock = directory / LOCK_FILE
    mine = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "since": time.time()}).encode()
    deadline = time.monotonic() + timeout_s
    reported = False
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            record = _holder(lock)
            if _is_stale(lock, record):
                # Take it over: only one process's rename of the stale file succeeds; if
                # what it moved is not the stale record (a new holder came first), put
                # it back.
                aside = lock.with_name(f"{LOCK_FILE}.stale-{os.getpid()}")
                try:
                    os.rename(lock, aside)
                except FileNotFoundError:
                    continue
                if _holder(aside) != record:
                    with contextlib.suppress(OSError):
                        os.rename(aside, lock)
                    continue
                aside.unlink(missing_ok=True)
                print(f"{lock}: took over a stale lock of {record}")
                continue
            if time.monotonic() > deadline:
                raise LockTimeout(f"{lock}: held by {record} for over {timeout_s:.0f} s") from None
            if not reported:
                print(f"{lock}: held by {record}; waiting")
                reported = True
            time.sleep(poll_s)
            continue
        with os.fdopen(fd, "wb") as f:
            f.write(mine)
        break
    try:
        yield lock
    finally:
        if _holder(lock) == json.loads(mine):
            lock.unlink(missing_ok=True)


def _loads(load, path: Path, what: str) -> bool:
    """Whether ``load(path)`` reads a valid file; a damaged one is reported."""
    try:
        load(path)
    except FileNotFoundError:
        return False
    except integrity.DamagedFileError as e:
        print(f"{what}: {e}; fitting it again")
        return False
    return True


def ekf_ready(path: Path) -> bool:
    """Whether ``path`` holds valid tuned-EKF params; a damaged file is reported."""
    return _loads(ekf.load_params, path, "Tuned EKF")


def agrobot_ready(directory: Path) -> bool:
    """Whether ``directory`` holds valid Agrobot weights; a damaged file is reported."""
    return _loads(agrobot.load, directory, "Agrobot")


def prepare_baselines(
    config: ml_collections.ConfigDict,
    directory: Path,
    drives: Sequence[schema.Drive] | Callable[[], Sequence[schema.Drive]] | None = None,
    timeout_s: float = 3600.0,
) -> tuple[Path, Path]:
    """Fit the tuned EKF and train Agrobot into ``directory`` unless valid files are there.

    Args:
      config: uses ``baselines.ekf_fit_steps``, ``baselines.ekf_huber_delta``,
        ``baselines.agrobot_steps``, ``baselines.agrobot_max_windows``, ``loss`` and
        ``seed`` (and ``data`` when ``drives`` is None).
      directory: the folder (created if missing).
      drives: batched training drives, or a function returning them; None:
        :func:`jaxfuse.training_data.baseline_drives`. A function (and the default) is
        called only if something has to be fitted: a resumed job whose baselines are
        ready builds no copy of its training data.
      timeout_s: how long to wait for another process preparing the same folder.

    Returns:
      (the tuned EKF's params file, Agrobot's folder).

    Raises:
      LockTimeout: another live process held the folder for ``timeout_s``.
    """
    directory = Path(directory)
    ekf_path, agrobot_dir = directory / EKF_FILE, directory / AGROBOT_DIR
    if ekf_ready(ekf_path) and agrobot_ready(agrobot_dir):
        return ekf_path, agrobot_dir
    b = config.baselines
    with directory_lock(directory, timeout_s):
        # Checked again under the lock: another process may have just written them.
        need_ekf, need_agrobot = not ekf_ready(ekf_path), not agrobot_ready(agrobot_dir)
        if need_ekf or need_agrobot:
            if drives is None:
                from jaxfuse import training_data

                drives = training_data.baseline_drives(config, directory / "log_cache")
            elif callable(drives):
                drives = drives()
        if need_ekf:
            start = time.perf_counter()
            settings = fit_ekf.FitSettings(steps=b.ekf_fit_steps, seed=config.seed)
            loss_config = fit_ekf.ekf_loss_config(config)
            params, history = fit_ekf.fit(drives, loss_config, settings)
            ekf.save_params(params, ekf_path, {"loss": history, "settings": settings._asdict(),
                                               "huber_delta": loss_config.huber_delta,
                                               "wall_s": time.perf_counter() - start})
            print(f"Fitted the tuned EKF in {time.perf_counter() - start:.0f} s -> {ekf_path}")
        if need_agrobot:
            start = time.perf_counter()
            settings = agrobot.TrainSettings(
                steps=b.agrobot_steps, max_windows=b.agrobot_max_windows, seed=config.seed
            )
            inputs, targets = agrobot.training_windows(drives, settings.max_windows,
                                                       settings.seed)
            params, history = agrobot.train(inputs, targets, settings)
            agrobot.save(params, agrobot_dir, {"loss": history, "settings": settings._asdict(),
                                               "wall_s": time.perf_counter() - start,
                                               "num_windows": len(inputs)})
            print(f"Trained Agrobot in {time.perf_counter() - start:.0f} s -> {agrobot_dir}")
    return ekf_path, agrobot_dir


__all__ = ["AGROBOT_DIR", "EKF_FILE", "LockTimeout", "directory_lock", "prepare_baselines"]
