"""Training segments cut from recorded drives: found, read once, cached on disk, windowed.

``train.py --logs PATH[,PATH...]`` trains on drives in the open log format
(:mod:`jaxfuse.io.logformat`) and on comma2k19 segment or route folders
(:mod:`jaxfuse.io.comma2k19`). This module turns such paths into the segments that
training draws its batches from:

1. :func:`find_drives`: each path is an open-format log (a folder with ``meta.json``), a
   comma2k19 segment (a folder with ``processed_log/``), a comma2k19 route (numbered
   segment folders; each run of consecutive numbers is one drive, since segments that
   follow each other share a clock) or a folder holding any of these, searched
   recursively.
2. :func:`cache_drive`: a drive is read once, brought to the model's rates (see
   :func:`conform`), and stored in ``CACHE/<key>/`` as one ``.npy`` file per array with a
   ``manifest.json`` (written last, atomically, with the arrays' digest). The key is a
   digest of the source's files (paths, sizes, modification times), of the readers'
   source code and of the rates, so a changed log or reader is read again. Cached drives
   are memory-mapped: training holds only the batch it gathers, so tens of hours of logs
   fit in bounded memory.
3. :class:`LogSegments`: windows of ``W`` steps over the cached drives, starting on cycle
   boundaries every ``stride`` steps (``overlap`` of a window shared with the next). A
   window whose truth (or the state one step before it) has a gap is dropped and
   counted. Each window is re-centred on its initial position, as the simulator's
   segments are.
4. :func:`split_by_drive`: validation takes whole drives, so overlapping windows of one
   stretch never fall on both sides; a single drive is split in time instead, with no
   window crossing the boundary.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxfuse import batching, integrity, schema
from jaxfuse.io import comma2k19, logformat, resample

CACHE_FORMAT = "jaxfuse-log-cache-v1"
_MANIFEST = "manifest.json"
_READER_ROOT = Path(__file__).resolve().parents[1]  # jaxfuse/
# The readers' own source: a change to any of them invalidates cached drives.
_READER_SOURCES = ("io/*.py", "schema.py")


class DriveSource(NamedTuple):
    """A recorded drive to read.

    Attributes:
      kind: ``"log"`` (open format) or ``"comma2k19"``.
      paths: the log folder, or the comma2k19 segment folders of one route in order.
    """

    kind: str
    paths: tuple[Path, ...]

    @property
    def name(self) -> str:
        first = self.paths[0]
        if self.kind == "comma2k19" and len(self.paths) > 1:
            return f"{first.parent.name}/{first.name}-{self.paths[-1].name}"
        return f"{first.parent.name}/{first.name}"


def _is_log(folder: Path) -> bool:
    return (folder / "meta.json").is_file()


def _is_comma_segment(folder: Path) -> bool:
    return (folder / "processed_log").is_dir()


def _comma_route(folder: Path) -> list[DriveSource]:
    """The drives of a comma2k19 route folder (runs of consecutive segment numbers)."""
    numbered = sorted((int(p.name), p) for p in folder.iterdir()
                      if p.is_dir() and p.name.isdigit() and _is_comma_segment(p))
    runs: list[list[Path]] = []
    previous = None
    for number, path in numbered:
        if previous is None or number != previous + 1:
            runs.append([])
        runs[-1].append(path)
        previous = number
    return [DriveSource("comma2k19", tuple(run)) for run in runs]


def find_drives(paths: Sequence[str | os.PathLike]) -> list[DriveSource]:
    """The drives under ``paths`` (see the module docstring), in a stable order.

    Raises:
      FileNotFoundError: a path does not exist.
      ValueError: no paths, or a path holds no drive.
    """
    if not paths:
        raise ValueError("logs: expected at least one log folder")
    found: list[DriveSource] = []
    for given in paths:
        path = Path(given).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"logs: {path} does not exist")
        here = _search(path)
        if not here:
            raise ValueError(
                f"logs: {path} holds no drive: expected an open-format log folder (with "
                f"meta.json), a comma2k19 segment (with processed_log/) or route, or a "
                f"folder of them")
        found += here
    names = [s.paths for s in found]
    if len(set(names)) != len(names):
        raise ValueError("logs: a drive is given twice (directly and inside a folder)")
    return found


def _search(path: Path) -> list[DriveSource]:
    if _is_log(path):
        return [DriveSource("log", (path.absolute(),))]
    if _is_comma_segment(path):
        return [DriveSource("comma2k19", (path.absolute(),))]
    if not path.is_dir():
        return []
    route = _comma_route(path.absolute())
    if route:
        return route
    out = []
    for child in sorted(p for p in path.iterdir() if p.is_dir()):
        out += _search(child)
    return out


@functools.cache  # the source does not change while a process runs; read it once
def reader_digest() -> str:
    """SHA-256 of the readers' source (``jaxfuse/io/*.py`` and ``jaxfuse/schema.py``)."""
    return integrity.sources_digest(_READER_ROOT, _READER_SOURCES)


def source_key(source: DriveSource, rate_hz: float, predictions_per_update: int) -> str:
    """The cache key of a drive read at the model's rates (see the module docstring)."""
    stamp = []
    for folder in source.paths:
        for file in sorted(p for p in folder.rglob("*") if p.is_file()):
            st = file.stat()
            stamp.append([str(file), st.st_size, st.st_mtime_ns])
    text = json.dumps({"kind": source.kind, "files": stamp, "rate_hz": rate_hz,
                       "R": predictions_per_update, "readers": reader_digest()})
    return hashlib.sha256(text.encode()).hexdigest()


def conform(drive: schema.Drive, name: str, rate_hz: float,
            predictions_per_update: int) -> schema.Drive:
    """A drive with the model's R steps per cycle and cycles near the model's, or a clear
    refusal.

    A GNSS rate that is a whole multiple of the model's (R a divisor of the drive's R) is
    brought down exactly by keeping every k-th epoch (:func:`jaxfuse.schema.decimate_gnss`);
    one that is a whole fraction of it (a 1 Hz receiver for a 5 Hz model) is brought onto
    the model's R exactly, each fix in its own cycle and the cycles between with no
    message (:func:`jaxfuse.schema.expand_epochs`, as the simulator writes its 1 Hz phone).
    Other rates come from the readers with R steps per cycle already (a 4 Hz receiver's
    0.25 s cycles, :func:`jaxfuse.io.logformat.read_log`'s ``cycle``). The cycles must
    then lie within :data:`jaxfuse.io.resample.CYCLE_FACTOR_LIMIT` of the model's
    (R / ``rate_hz``): the steps' dt is data, but not an arbitrary one.

    Raises:
      ValueError: naming the drive, its R and cycle, and the model's R and cycle.
    """
    model_cycle_s = predictions_per_update / rate_hz
    r = schema.predictions_per_update(drive)
    if not resample.whole_ratio(r, predictions_per_update):
        raise ValueError(
            f"{name}: GNSS every {r} prediction steps; the model updates every R = "
            f"{predictions_per_update} steps, and a drive in memory is only brought to it "
            f"exactly (every k-th fix kept, or k - 1 cycles with no message between fixes); "
            f"read the log with the model's cycle (jaxfuse.io.read_drive(path, cycle)) to "
            f"resample it")
    if r > predictions_per_update:
        drive = schema.expand_epochs(drive, r // predictions_per_update)
    elif r < predictions_per_update:
        factor = predictions_per_update // r
        drive = schema.decimate_gnss(schema.trim_epochs(drive, factor), factor)
    cycle_s = schema.median_cycle_s(drive)
    factor = cycle_s / model_cycle_s
    if not 1.0 / resample.CYCLE_FACTOR_LIMIT <= factor <= resample.CYCLE_FACTOR_LIMIT:
        raise ValueError(
            f"{name}: cycles of {cycle_s:.4g} s (R = {predictions_per_update} steps at "
            f"{predictions_per_update / cycle_s:.4g} Hz); the model's are {model_cycle_s:.4g} "
            f"s (R = {predictions_per_update} at {rate_hz:.4g} Hz), and cycles more than "
            f"{resample.CYCLE_FACTOR_LIMIT} times longer or shorter are refused (meta.json's "
            f"rate_hz sets the prediction rate of a log that is resampled)")
    return drive


def read_source(source: DriveSource, rate_hz: float, predictions_per_update: int
                ) -> schema.Drive:
    """Read one drive with its reader and :func:`conform` it."""
    if source.kind == "log":
        drive = logformat.read_log(
            source.paths[0], (predictions_per_update, predictions_per_update / rate_hz)).drive
    else:
        native_r = round(rate_hz / comma2k19.NATIVE_GNSS_RATE_HZ)
        if predictions_per_update % native_r:
            raise ValueError(
                f"{source.name}: comma2k19 fixes come at {comma2k19.NATIVE_GNSS_RATE_HZ:g} Hz,"
                f" which no whole factor brings to the model's R = {predictions_per_update}")
        gnss_rate = rate_hz / predictions_per_update
        drive = comma2k19.read_comma2k19_route(list(source.paths), gnss_rate=gnss_rate,
                                               rate_hz=rate_hz).drive
    return conform(drive, source.name, rate_hz, predictions_per_update)


def _load_cached(folder: Path, key: str) -> schema.Drive | None:
    """A cached drive, memory-mapped, or None where absent, stale or damaged."""
    try:
        manifest = json.loads((folder / _MANIFEST).read_text())
        if manifest.get("format") != CACHE_FORMAT or manifest.get("key") != key:
            return None
        arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r")
                  for name in manifest["arrays"]}
        if integrity.tree_digest(arrays) != manifest["arrays_sha256"]:
            print(f"{folder}: damaged cache (its digest differs); reading the log again")
            return None
        return schema.drive_from_arrays(arrays)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError) as error:
        print(f"{folder}: unreadable cache ({type(error).__name__}); reading the log again")
        return None


def cache_drive(source: DriveSource, cache_dir: str | os.PathLike, rate_hz: float,
                predictions_per_update: int) -> tuple[schema.Drive, str]:
    """The drive, memory-mapped from ``cache_dir`` (read and cached first if needed), and
    its cache key.

    The arrays go to a temporary folder that is renamed into place once complete, so an
    interrupted read leaves no half-written cache and two processes never mix files.
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = source_key(source, rate_hz, predictions_per_update)
    folder = cache_dir / key[:24]
    cached = _load_cached(folder, key)
    if cached is not None:
        return cached, key
    drive = read_source(source, rate_hz, predictions_per_update)
    arrays = {k: np.asarray(v) for k, v in schema.drive_arrays(drive).items()}
    tmp = Path(tempfile.mkdtemp(dir=cache_dir, prefix=".tmp-"))
    try:
        for name, array in arrays.items():
            np.save(tmp / f"{name}.npy", array)
        manifest = {"format": CACHE_FORMAT, "key": key, "source": source.name,
                    "paths": [str(p) for p in source.paths], "arrays": sorted(arrays),
                    "steps": int(drive.truth.shape[0]),
                    "arrays_sha256": integrity.tree_digest(arrays)}
        text = json.dumps(manifest, indent=1).encode()
        integrity.atomic_write(tmp / _MANIFEST, lambda f: f.write(text))
        if folder.exists():
            shutil.rmtree(folder, ignore_errors=True)
        try:
            os.replace(tmp, folder)
        except OSError:  # another process put a complete copy there first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    cached = _load_cached(folder, key)
    if cached is None:
        raise integrity.DamagedFileError(folder, "the cache written just now reads back "
                                                 "differently")
    return cached, key


class Windows(NamedTuple):
    """Window starts over a list of drives.

    Attributes:
      drive: ``[W]`` index of each window's drive.
      start: ``[W]`` first step of each window (a multiple of R).
      dropped: windows left out because the truth has a gap in them.
    """

    drive: np.ndarray
    start: np.ndarray
    dropped: int


def _truth_ok(drive: schema.Drive) -> np.ndarray:
    """``[T + 1]``: whether the truth is finite one step before each step (index 0: the
    initial state) and at it."""
    truth = np.asarray(drive.truth)
    before = np.concatenate([np.asarray(drive.initial_state)[None], truth])
    return np.isfinite(before).all(axis=-1)


def window_starts(drives: Sequence[schema.Drive], window: int, stride: int,
                  step_range: Sequence[tuple[int, int]] | None = None) -> Windows:
    """Every ``stride``-th window of ``window`` steps inside each drive (or inside its
    ``step_range`` [lo, hi)), keeping those whose truth has no gap.

    Args:
      drives: cached drives, all with the same R.
      window: steps per window, a multiple of R.
      stride: steps between starts, a multiple of R.
      step_range: per drive, the steps a window must lie in (default the whole drive).
    """
    index, starts, dropped = [], [], 0
    for i, drive in enumerate(drives):
        ok = _truth_ok(drive)
        steps = drive.truth.shape[0]
        lo, hi = (0, steps) if step_range is None else step_range[i]
        candidates = np.arange(lo, hi - window + 1, stride)
        if candidates.size == 0:
            continue
        # A window [s, s + window) needs the truth at steps s - 1 .. s + window - 1, which
        # are ok[s : s + window + 1]; a cumulative count tells where one is missing.
        bad = np.concatenate([[0], np.cumsum(~ok)])
        good = (bad[candidates + window + 1] - bad[candidates]) == 0
        dropped += int(np.sum(~good))
        starts.append(candidates[good])
        index.append(np.full(int(good.sum()), i))
    if not starts:
        return Windows(np.zeros(0, int), np.zeros(0, int), dropped)
    return Windows(np.concatenate(index), np.concatenate(starts), dropped)


class LogSegments:
    """Windows of recorded drives as training segments, gathered on demand.

    ``take(rows)`` returns the stacked segments ``[len(rows), ...]`` as the simulator's
    are: float32 (int32 labels and types, bool availability), each window re-centred on
    its initial position, its initial state the truth one step before it.
    """

    def __init__(self, drives: Sequence[schema.Drive], windows: Windows, window: int,
                 names: Sequence[str] = ()):
        self.drives = list(drives)
        self.windows = windows
        self.window = window
        self.names = list(names)
        self.r = schema.predictions_per_update(self.drives[0]) if self.drives else 1

    def __len__(self) -> int:
        return int(self.windows.start.size)

    def take(self, rows) -> schema.Drive:
        rows = np.asarray(rows, int)
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows: expected indices in [0, {len(self)}), got {rows}")
        return schema.stack_drives([self._cut(int(self.windows.drive[i]),
                                              int(self.windows.start[i])) for i in rows])

    def drive_of(self, rows) -> np.ndarray:
        """The drive name of each row, ``[len(rows)]`` str."""
        return np.array([self.names[int(self.windows.drive[i])] for i in np.asarray(rows)],
                        dtype=str)

    def _cut(self, d: int, s0: int) -> schema.Drive:
        drive, r, w = self.drives[d], self.r, self.window
        steps, epochs = slice(s0, s0 + w), slice(s0 // r, (s0 + w) // r)
        initial = np.asarray(drive.initial_state if s0 == 0 else drive.truth[s0 - 1],
                             np.float64)
        shift = np.array([initial[0], initial[1], 0.0, 0.0])
        g, f, f32 = drive.gnss, drive.frames, np.float32
        return schema.Drive(
            frames=schema.SensorFrames(imu=np.asarray(f.imu[steps], f32),
                                       chassis=np.asarray(f.chassis[steps], f32),
                                       dt=np.asarray(f.dt[steps], f32)),
            gnss=schema.GnssEpochs(
                z=(np.asarray(g.z[epochs], np.float64) - shift).astype(f32),
                std=np.asarray(g.std[epochs], f32),
                num_satellites=np.asarray(g.num_satellites[epochs], f32),
                dop=np.asarray(g.dop[epochs], f32),
                solution_type=np.asarray(g.solution_type[epochs], np.int32),
                available=np.asarray(g.available[epochs], bool),
                latency=np.asarray(g.latency[epochs], f32)),
            truth=(np.asarray(drive.truth[steps], np.float64) - shift).astype(f32),
            initial_state=(initial - shift).astype(f32),
            environment=np.asarray(drive.environment[epochs], np.int32),
        )


def stride_of(window: int, overlap: float, r: int) -> int:
    """Steps between window starts for an ``overlap`` share of a window, in whole cycles."""
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"config.logs.overlap: expected a share in [0, 1), got {overlap}")
    return max(r, round(window * (1.0 - overlap) / r) * r)


class DriveSplit(NamedTuple):
    """Which drives (or which steps of a single drive) train and which validate.

    Attributes:
      train: per drive, the step range [lo, hi) training windows lie in (empty: none).
      validation: per drive, the same for validation windows.
    """

    train: list[tuple[int, int]]
    validation: list[tuple[int, int]]


def split_by_drive(steps: Sequence[int], fraction: float, seed: int) -> DriveSplit:
    """Hold out about ``fraction`` of the drives, whole, for validation (at least one,
    and at least one left to train on); a single drive gives its last ``fraction`` of
    steps instead. A window never lies on both sides.

    Args:
      steps: each drive's step count.
      fraction: the validation share, in (0, 1).
      seed: picks the held-out drives.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"config.logs.validation_fraction: expected a share in (0, 1), "
                         f"got {fraction}")
    n = len(steps)
    whole = [(0, int(s)) for s in steps]
    empty = [(0, 0)] * n
    if n == 1:
        cut = round(steps[0] * (1.0 - fraction))
        return DriveSplit([(0, cut)], [(cut, int(steps[0]))])
    count = min(n - 1, max(1, round(fraction * n)))
    held = set(batching.epoch_order(seed, n, 0, n)[:count].tolist())
    return DriveSplit([empty[i] if i in held else whole[i] for i in range(n)],
                      [whole[i] if i in held else empty[i] for i in range(n)])


def name_drives(sources: Sequence[DriveSource]) -> list[str]:
    """Unique, readable names for drives (the folder names, numbered where they clash)."""
    names, seen = [], {}
    for s in sources:
        base = re.sub(r"[^\w.|/-]", "_", s.name)
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}#{seen[base]}")
    return names
