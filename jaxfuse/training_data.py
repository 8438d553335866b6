"""What training sees: the simulator's splits, windows of recorded drives, or both.

:func:`load` gives the learned filter (:mod:`jaxfuse.training`) and the baselines fitted
beside it (:mod:`jaxfuse.baselines.prepare`) the same data:

* no ``config.logs.train``: the simulator's ``train_short`` and ``train_long`` splits,
  the last ``config.train.validation_segments`` long segments held out for validation;
* with logs: each stage's segments are windows of the recorded drives
  (:mod:`jaxfuse.io.segments`: 5 s and 20 s as the simulator's, ``config.logs.overlap``
  shared between neighbours), plus simulated segments making up ``config.logs.sim_share``
  of the stage (0: logs only). Validation is on held-out log drives, the data the
  fine-tuned filter is meant for.

A stage is a :class:`Segments`: a length and ``take(rows)``, so that log windows are cut
from memory-mapped drives only when a batch needs them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple, Protocol

import jax
import ml_collections
import numpy as np

from jaxfuse import batching, schema
from jaxfuse.io import segments as log_segments


class Segments(Protocol):
    """Training segments of one shape, gathered by index."""

    def __len__(self) -> int: ...

    def take(self, rows) -> schema.Drive:
        """Segments ``rows``, stacked ``[len(rows), ...]`` (numpy)."""
        ...


class ArraySegments:
    """Segments already in memory: a stacked :class:`jaxfuse.schema.Drive` ``[S, ...]``."""

    def __init__(self, drive: schema.Drive):
        self.drive = drive

    def __len__(self) -> int:
        return int(self.drive.truth.shape[0])

    def take(self, rows) -> schema.Drive:
        rows = np.asarray(rows, int)
        return jax.tree.map(lambda a: np.asarray(a)[rows], self.drive)


class Mixture:
    """Several :class:`Segments` of one shape as one: rows ``0 .. len(parts[0]) - 1`` are
    the first part's, and so on."""

    def __init__(self, parts):
        self.parts = [p for p in parts if len(p)]
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def take(self, rows) -> schema.Drive:
        rows = np.asarray(rows, int)
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        taken = [self.parts[i].take(rows[part == i] - self.offsets[i])
                 for i in range(len(self.parts)) if np.any(part == i)]
        if len(taken) == 1:
            return taken[0]
        return jax.tree.map(lambda *parts: np.concatenate(parts), *taken)


def as_segments(stage) -> Segments:
    """A stacked drive as :class:`ArraySegments`; any :class:`Segments` as itself."""
    return ArraySegments(stage) if isinstance(stage, schema.Drive) else stage


class TrainingData(NamedTuple):
    """The two stages' segments (5 s, 20 s) and the validation segments.

    Attributes:
      stages: (short, long) :class:`Segments` (a stacked :class:`jaxfuse.schema.Drive`
        is accepted too).
      validation: stacked :class:`jaxfuse.schema.Drive` ``[V, ...]``.
      digest: SHA-256 naming the data (saved with checkpoints); "" where not known.
      summary: what was loaded (counts per source), for the log and the report.
    """

    stages: tuple
    validation: schema.Drive
    digest: str = ""
    summary: dict | None = None


def rates(config: ml_collections.ConfigDict) -> tuple[float, int]:
    """The model's prediction rate (Hz) and R: what every drive is brought to."""
    from jaxfuse.sim import datasets  # R and window layout: the simulator's, by definition

    return float(config.data.imu_rate_hz), datasets.steps_per_epoch(config.data)


def _window(config: ml_collections.ConfigDict, split: str) -> int:
    from jaxfuse.sim import datasets

    return datasets.layout(config.data, split).window


def simulated(config: ml_collections.ConfigDict) -> TrainingData:
    """The simulator's training splits (deterministic from ``config.data.seed``)."""
    from jaxfuse.sim import datasets

    short = datasets.generate_split(config.data, "train_short")
    long_ = datasets.generate_split(config.data, "train_long")
    num_val = config.train.validation_segments
    if num_val >= long_.truth.shape[0]:
        raise ValueError(
            f"config.train.validation_segments: expected fewer than the "
            f"{long_.truth.shape[0]} train_long segments, got {num_val}")
    train_long = ArraySegments(long_).take(np.arange(long_.truth.shape[0] - num_val))
    validation = ArraySegments(long_).take(np.arange(long_.truth.shape[0] - num_val,
                                                     long_.truth.shape[0]))
    return TrainingData((ArraySegments(short), ArraySegments(train_long)), validation,
                        datasets.config_hash(config.data),
                        {"simulated": [len(short.truth), len(train_long.truth)]})


class LogDrives(NamedTuple):
    """Recorded drives, cached and memory-mapped, with their names and cache keys."""

    drives: list
    names: list
    keys: list


def read_logs(paths, cache_dir: str | Path, config: ml_collections.ConfigDict) -> LogDrives:
    """Find, read (once) and cache the drives under ``paths`` at the model's rates."""
    rate_hz, r = rates(config)
    sources = log_segments.find_drives(list(paths))
    drives, keys = [], []
    for source in sources:
        drive, key = log_segments.cache_drive(source, cache_dir, rate_hz, r)
        drives.append(drive)
        keys.append(key)
    return LogDrives(drives, log_segments.name_drives(sources), keys)


def _spread(count: int, cap: int) -> np.ndarray:
    """``min(count, cap)`` indices spread evenly over ``range(count)``."""
    if count <= cap:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, cap).round().astype(int))


def from_logs(config: ml_collections.ConfigDict, cache_dir: str | Path) -> TrainingData:
    """Windows of ``config.logs.train``'s drives, with the simulator at
    ``config.logs.sim_share`` of each stage (see the module docstring)."""
    lc = config.logs
    share = float(lc.sim_share)
    if not 0.0 <= share < 1.0:
        raise ValueError(f"config.logs.sim_share: expected a share in [0, 1) with logs "
                         f"(1 would be the simulator alone: give no logs), got {share}")
    logs = read_logs(lc.train, cache_dir, config)
    r = rates(config)[1]
    split = log_segments.split_by_drive([d.truth.shape[0] for d in logs.drives],
                                        lc.validation_fraction, config.seed)
    stages, counts, dropped = [], {}, 0
    from jaxfuse.sim import datasets

    sim_used = False
    for split_name in ("train_short", "train_long"):
        window = _window(config, split_name)
        stride = log_segments.stride_of(window, lc.overlap, r)
        windows = log_segments.window_starts(logs.drives, window, stride, split.train)
        dropped += windows.dropped
        recorded = log_segments.LogSegments(logs.drives, windows, window, logs.names)
        if len(recorded) == 0:
            raise ValueError(
                f"config.logs.train: the training drives hold no {window // r} s window "
                f"with a complete truth")
        wanted = round(share / (1.0 - share) * len(recorded))
        available = config.data[split_name].num_segments
        if wanted > available:
            print(f"config.logs.sim_share: {split_name} has {available} simulated "
                  f"segments, fewer than the {wanted} the share asks for; using them all")
        count = min(wanted, available)
        parts = [recorded]
        if count:
            sim_used = True
            parts.append(ArraySegments(datasets.generate_split(config.data, split_name, 0,
                                                               count)))
        stages.append(Mixture(parts))
        counts[split_name] = {"logs": len(recorded), "simulated": count}
    validation = _validation(config, logs, split)
    dropped += validation[1]
    summary = {
        "drives": len(logs.drives),
        "validation_drives": [n for n, (lo, hi) in zip(logs.names, split.validation,
                                                       strict=True) if hi > lo],
        "segments": counts, "validation_segments": int(validation[0].truth.shape[0]),
        "dropped_for_truth_gaps": dropped,
    }
    held = (f"its last {lc.validation_fraction:.0%} for validation" if len(logs.drives) == 1
            else f"{len(summary['validation_drives'])} for validation")
    print(f"Logs: {len(logs.drives)} drives ({held}); segments {counts}; "
          f"{summary['validation_segments']} validation segments; {dropped} windows dropped "
          f"for gaps in the truth.")
    text = json.dumps({"logs": logs.keys, "sim": datasets.config_hash(config.data)
                       if sim_used else None, "logs_config": lc.to_dict(),
                       "seed": config.seed}, sort_keys=True, default=repr)
    return TrainingData(tuple(stages), validation[0],
                        hashlib.sha256(text.encode()).hexdigest(), summary)


def _validation(config, logs: LogDrives, split) -> tuple[schema.Drive, int]:
    """Non-overlapping long windows of the validation drives (short ones where no long
    one fits), at most ``config.train.validation_segments`` spread over them."""
    r = rates(config)[1]
    for split_name in ("train_long", "train_short"):
        window = _window(config, split_name)
        windows = log_segments.window_starts(logs.drives, window, window, split.validation)
        if windows.start.size:
            segments = log_segments.LogSegments(logs.drives, windows, window, logs.names)
            rows = _spread(len(segments), config.train.validation_segments)
            return segments.take(rows), windows.dropped
    raise ValueError(
        f"config.logs.validation_fraction: the validation part of the logs holds no "
        f"{_window(config, 'train_short') // r} s window with a complete truth")


def load(config: ml_collections.ConfigDict, cache_dir: str | Path) -> TrainingData:
    """The training data ``config`` asks for (see the module docstring); recorded drives
    are cached in ``cache_dir``."""
    if config.logs.train:
        return from_logs(config, cache_dir)
    return simulated(config)


def test_windows(config: ml_collections.ConfigDict, cache_dir: str | Path
                 ) -> tuple[schema.Drive, np.ndarray] | None:
    """Non-overlapping 20 s windows of ``config.logs.test``'s drives, stacked, and each
    window's drive name; None where no test logs are given."""
    if not config.logs.test:
        return None
    logs = read_logs(config.logs.test, cache_dir, config)
    window = _window(config, "train_long")
    windows = log_segments.window_starts(logs.drives, window, window)
    if windows.start.size == 0:
        raise ValueError(f"config.logs.test: no {window} step window with a complete "
                         f"truth in {list(config.logs.test)}")
    segments = log_segments.LogSegments(logs.drives, windows, window, logs.names)
    rows = np.arange(len(segments))
    return segments.take(rows), segments.drive_of(rows)


def materialize(stages, cap: int, seed: int) -> list[schema.Drive]:
    """At most ``cap`` segments of each stage, in memory (a seeded subset where a stage
    is larger): what the baselines are fitted on."""
    out = []
    for i, stage in enumerate(stages):
        stage = as_segments(stage)
        n = len(stage)
        rows = np.arange(n) if n <= cap else np.sort(batching.epoch_order(seed, i, 0, n)[:cap])
        out.append(stage.take(rows))
    return out


def baseline_drives_of(config: ml_collections.ConfigDict, data: TrainingData
                       ) -> list[schema.Drive]:
    """:func:`baseline_drives` from the training data already loaded by :func:`load`:
    nothing read or simulated again. For the simulator, ``train_long`` is its training
    rows followed by the validation rows that :func:`simulated` took off its end."""
    if config.logs.train:
        return materialize(data.stages[::-1], config.logs.baseline_segments, config.seed)
    short, long_ = (as_segments(stage) for stage in data.stages)
    whole_long = Mixture([long_, ArraySegments(data.validation)])
    return [whole_long.take(np.arange(len(whole_long))), short.take(np.arange(len(short)))]


def baseline_drives(config: ml_collections.ConfigDict, log_cache: str | Path
                    ) -> list[schema.Drive]:
    """What the tuned EKF and Agrobot are fitted on: the learned filter's training data,
    long segments first. The simulator's ``train_long`` and ``train_short`` splits whole;
    with ``config.logs.train``, at most ``config.logs.baseline_segments`` of each stage
    (:func:`materialize`; recorded drives cached in ``log_cache``)."""
    if config.logs.train:
        return baseline_drives_of(config, from_logs(config, log_cache))
    from jaxfuse.sim import datasets

    return [datasets.generate_split(config.data, split)
            for split in ("train_long", "train_short")]
