"""Datasets: routes cut into segments, simulated splits, an evaluation cache.

Determinism: route r of a split draws every random number from
``SeedSequence([seed, SPLIT_IDS[split], r])`` (one child stream per module), and segment j
is slot ``j % K`` of route ``j // K`` (K = ``segments_per_route``). A segment is therefore a
pure function of (seed, split, j), whatever batch or slice produced it; train and test
routes never share a seed because the split id is part of it.

Receivers and cars: a route's receiver profile and latency (:func:`route_receiver`) and
its car (:func:`route_car`) are pure functions of (seed, split, route) too, computed
without simulating: :func:`segment_receivers` labels segments by profile (for per-receiver
evaluation), :func:`segment_vehicles` gives their cars and latencies. Training splits never
hold ``config.gnss.held_out``.

Layout of a route: ``warmup_s`` of driving (so delays, latency and re-acquisition have a
history), then candidate windows of the split's duration back to back. train_long, test and
trip keep all K windows; train_short simulates ``candidate_windows`` and keeps
``poor_per_route`` windows where GNSS is poorest plus the rest at random, which balances
good and poor samples as the paper does.

Each segment is re-centred: its world origin is the true position one step before step 0
(``initial_state`` has x = y = 0), headings stay absolute.

Cache format (:func:`load_or_generate`): ``<cache_dir>/<split>.npz`` holding one array per
:class:`jaxfuse.schema.Drive` leaf named by its path (``frames.imu``, ``gnss.z``, ...,
``truth``, ``initial_state``, ``environment``) plus ``config_hash``; and
``<cache_dir>/<split>.json``, the manifest ``{"format", "split", "config_hash",
"segments", "steps", "epochs", "arrays_sha256"}``. Both are written atomically
(:func:`jaxfuse.integrity.atomic_write`, npz first), and a cache is used only if both
config hashes match the config's and the arrays' digest matches the manifest's; a
truncated, damaged or stale cache is generated again. The config hash covers the
simulator's own source (:func:`source_digest`), so any change to the simulator
invalidates every cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import ml_collections
import numpy as np

from jaxfuse import integrity, schema
from jaxfuse.schema import Environment, SolutionType
from jaxfuse.sim import gnss, processes, scenarios, sensors, vehicle
from jaxfuse.sim.config import RECEIVER_PROFILES, SPLITS, TRAIN_SPLITS

SPLIT_IDS = {name: i + 1 for i, name in enumerate(SPLITS)}
CACHE_FORMAT = "jaxfuse-sim-cache-v2"  # names the file layout; validity is config_hash's
# Streams of a route, by spawn index: new ones are appended, so old ones never change.
_STREAMS = (
    "driving", "environment", "road", "imu", "chassis", "gnss", "misc", "selection",
    "receiver", "vehicle", "mix",
)
PROFILE_NAMES = RECEIVER_PROFILES  # the default config's receiver profiles
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0  # Weyl step of the receiver assignment
_SOURCE_ROOT = Path(__file__).resolve().parents[1]  # jaxfuse/
# The simulator's own source: any change to it invalidates cached splits.
_SOURCE_GLOBS = ("sim/*.py", "schema.py", "io/logformat.py")
_MAX_ROUTE_STEPS = 2_000_000  # steps simulated at once (bounds memory to ~1-2 GB)


class Layout(NamedTuple):
    """How a split's routes are laid out, in steps."""

    steps_per_epoch: int  # R
    warmup: int
    window: int
    candidates: int  # windows simulated per route
    keep: int  # segments kept per route (K)

    @property
    def route_steps(self) -> int:
        return self.warmup + self.candidates * self.window


def steps_per_epoch(cfg: ml_collections.ConfigDict) -> int:
    """R = imu_rate / gnss_rate, which must be a whole number."""
    ratio = cfg.imu_rate_hz / cfg.gnss_rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(f"gnss_rate_hz must divide imu_rate_hz, got ratio {ratio}")
    return round(ratio)


def layout(cfg: ml_collections.ConfigDict, split: str) -> Layout:
    """The step layout of a split's routes."""
    if split not in SPLIT_IDS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    r = steps_per_epoch(cfg)
    sc = cfg[split]

    def whole_epochs(seconds):
        return max(1, round(seconds * cfg.imu_rate_hz / r)) * r

    keep = sc.segments_per_route
    candidates = sc.get("candidate_windows", keep)
    return Layout(r, whole_epochs(cfg.warmup_s), whole_epochs(sc.duration_s), candidates, keep)


class RouteBatch(NamedTuple):
    """Whole simulated routes, ``[B, T]`` / ``[B, N]`` leading axes (float64)."""

    drive: schema.Drive
    route_truth: np.ndarray  # [B, T, 4] truth, psi wrapped


def _stream(cfg, split: str, route: int, name: str) -> np.random.Generator:
    """Route ``route``'s stream ``name``: child ``i`` of SeedSequence([seed, split, route])."""
    entropy = [cfg.seed, SPLIT_IDS[split], route]
    return np.random.default_rng(
        np.random.SeedSequence(entropy, spawn_key=(_STREAMS.index(name),))
    )


def _streams(cfg, split: str, route: int) -> dict[str, np.random.Generator]:
    return {name: _stream(cfg, split, route, name) for name in _STREAMS}


def receiver_mix(cfg: ml_collections.ConfigDict, split: str) -> dict[str, float]:
    """A split's receiver-profile weights, normalised, in ``cfg.gnss.profiles`` order.

    Raises:
      ValueError: unknown profile names, no positive weight, or the held-out profile
        (``cfg.gnss.held_out``) with a weight in a training split.
    """
    if split not in SPLIT_IDS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    mix = cfg[split].receiver_mix
    known = list(cfg.gnss.profiles.keys())
    unknown = sorted(set(mix.keys()) - set(known))
    if unknown:
        raise ValueError(f"config.{split}.receiver_mix: unknown profile(s) {unknown}; "
                         f"expected names from {known}")
    weights = np.array([float(mix.get(name, 0.0)) for name in known])
    if np.any(weights < 0) or weights.sum() <= 0:
        raise ValueError(f"config.{split}.receiver_mix: expected weights >= 0 with a "
                         f"positive sum, got {dict(mix)}")
    held_out = cfg.gnss.get("held_out", "")
    if split in TRAIN_SPLITS and held_out and mix.get(held_out, 0.0) > 0:
        raise ValueError(f"config.{split}.receiver_mix: {held_out!r} is held out "
                         f"(config.gnss.held_out) and must not be trained on")
    return dict(zip(known, weights / weights.sum(), strict=True))


def route_receiver(cfg: ml_collections.ConfigDict, split: str, route: int) -> tuple[str, float]:
    """The receiver profile and fix latency (s) of a route: a pure function of
    (seed, split, route), no simulation.

    Profiles follow a Weyl sequence over the routes (offset by the seed and split), so
    any run of routes holds each profile in proportion to the split's weights within a
    route or two; the latency is uniform in the profile's ``latency_range_s``.
    """
    mix = receiver_mix(cfg, split)
    names = list(mix)
    cum = np.cumsum(list(mix.values()))
    offset = _stream(cfg, split, 0, "mix").random()
    u = (offset + route * _GOLDEN) % 1.0
    name = names[min(int(np.searchsorted(cum, u, side="right")), len(names) - 1)]
    lo, hi = _profile_value(cfg.gnss, name, "latency_range_s")
    return name, float(lo + (hi - lo) * _stream(cfg, split, route, "receiver").random())


def _profile_value(gnss_cfg, name: str, key: str):
    profile = gnss_cfg.profiles[name]
    return profile[key] if key in profile else gnss_cfg[key]


def route_car(cfg: ml_collections.ConfigDict, split: str, route: int) -> vehicle.Car:
    """The car of a route (the config's own where variety is off for the split)."""
    if cfg.variety.enabled and cfg[split].get("vehicle_variety", True):
        return vehicle.sample_car(_stream(cfg, split, route, "vehicle"), cfg)
    return vehicle.nominal_car(cfg)


def _segment_routes(cfg, split: str, indices) -> np.ndarray:
    lay = layout(cfg, split)
    total = cfg[split].num_segments
    indices = np.arange(total) if indices is None else np.asarray(indices, int).reshape(-1)
    if np.any((indices < 0) | (indices >= total)):
        raise ValueError(f"indices: split {split!r} has segments 0..{total - 1}")
    return indices // lay.keep


def segment_receivers(
    cfg: ml_collections.ConfigDict, split: str, indices: Sequence[int] | None = None
) -> np.ndarray:
    """Each segment's receiver profile name, ``[len(indices)]`` str (default: the whole
    split), without simulating anything."""
    routes = _segment_routes(cfg, split, indices)
    names = {int(r): route_receiver(cfg, split, int(r))[0] for r in np.unique(routes)}
    return np.array([names[int(r)] for r in routes], dtype=str)


def segment_vehicles(
    cfg: ml_collections.ConfigDict, split: str, indices: Sequence[int] | None = None
) -> dict[str, np.ndarray]:
    """Each segment's car (:class:`jaxfuse.sim.vehicle.Car` fields) and receiver latency,
    as arrays ``[len(indices)]`` (default: the whole split), without simulating."""
    routes = _segment_routes(cfg, split, indices)
    cars = {int(r): route_car(cfg, split, int(r)) for r in np.unique(routes)}
    out = {k: np.asarray(v) for k, v in
           vehicle.stack_cars([cars[int(r)] for r in routes])._asdict().items()}
    latency = {int(r): route_receiver(cfg, split, int(r))[1] for r in np.unique(routes)}
    out["latency_s"] = np.array([latency[int(r)] for r in routes])
    return out


def simulate_routes(cfg: ml_collections.ConfigDict, split: str, routes: Sequence[int]):
    """Simulate whole routes of a split.

    Args:
      cfg: the data config.
      split: split name.
      routes: route indices.

    Returns:
      :class:`jaxfuse.schema.Drive` of the whole routes ``[B, T_route, ...]`` (float64; the
      world origin is each route's start), its ``initial_state`` the first sample.
    """
    lay = layout(cfg, split)
    sc = cfg[split]
    streams = [_streams(cfg, split, r) for r in routes]
    pick = {name: [s[name] for s in streams] for name in _STREAMS}
    steps = lay.route_steps
    nominal = 1.0 / cfg.imu_rate_hz
    dt = nominal * np.ones((len(routes), steps))
    if cfg.dt_jitter > 0:
        jitter = processes.normal(pick["misc"], (steps,))
        dt = np.maximum(dt * (1.0 + cfg.dt_jitter * jitter), 0.1 * nominal)
    psi0 = processes.uniform(pick["misc"], ()) * 2.0 * np.pi - np.pi
    duration = float(dt.sum(axis=-1).max()) + 1.0
    blocks = vehicle.stack_blocks(
        [scenarios.sample_blocks(r, duration, cfg.driving, sc.driving_mix) for r in pick["driving"]]
    )
    car = vehicle.stack_cars([route_car(cfg, split, r) for r in routes])
    traj = vehicle.simulate(blocks, dt, psi0, pick["road"], cfg, car)
    maps = [
        scenarios.sample_environment_map(
            r, d, cfg.environment, sc.environment_mix, sc.get("min_tunnels", 0)
        )
        for r, d in zip(pick["environment"], traj.distance[:, -1], strict=True)
    ]
    profiles, latency = zip(*(route_receiver(cfg, split, r) for r in routes), strict=True)
    latency = np.array(latency)
    epochs = gnss.epoch_truth(traj, lay.steps_per_epoch, latency, cfg.imu_rate_hz)
    env = gnss.environment_along(maps, epochs)
    receiver = gnss.receivers(
        epochs, env, pick["gnss"], cfg.gnss, profiles, latency, _tunnel_override(sc)
    )
    imu = sensors.imu(traj, pick["imu"], cfg.imu, cfg.imu_rate_hz, car)
    chassis = sensors.derive_absent(imu, sensors.chassis(traj, pick["chassis"], cfg, car), car)
    frames = schema.SensorFrames(imu=imu, chassis=chassis, dt=dt)
    truth = np.stack([traj.x, traj.y, traj.v, processes.wrap_angle(traj.psi)], axis=-1)
    return schema.Drive(
        frames=frames,
        gnss=receiver,
        truth=truth,
        initial_state=truth[:, 0],
        environment=env.label.astype(np.int32),
    )


_TUNNEL_MODES = {
    "silent": (0.0, 0.0),
    "stale": (1.0, 0.0),
    "dead_reckoning": (0.0, 1.0),
}


def _tunnel_override(sc) -> dict | None:
    """A split's forced tunnel behaviour as receiver overrides (None: the receiver's own)."""
    mode = sc.get("tunnel_mode", "")
    if not mode:
        return None
    if mode not in _TUNNEL_MODES:
        raise ValueError(f"tunnel_mode: expected '' or one of {sorted(_TUNNEL_MODES)}, "
                         f"got {mode!r}")
    p_stale, p_dr = _TUNNEL_MODES[mode]
    return {"tunnel": {"p_stale": p_stale, "p_dead_reckoning": p_dr}}


def poor_epochs(
    drive: schema.Drive,
    cfg: ml_collections.ConfigDict | None = None,
    profiles: Sequence[str] | None = None,
) -> np.ndarray:
    """Epochs where GNSS is poor ``[B, N]``: not under open sky, a fix without geometry,
    no fix where the receiver sends one, or a reported solution type worse than RTK
    float (worse than the receiver's best where that is below float).

    Args:
      drive: a batch of routes or segments.
      cfg, profiles: the data config and each drive's receiver profile, for the
        receivers' rates and best types; without them every receiver counts as 5 Hz RTK.
    """
    g = drive.gnss
    n = g.available.shape[-1]
    best = np.full(g.available.shape[:-1], int(SolutionType.RTK_FIXED))
    divisor = np.ones(g.available.shape[:-1], int)
    if profiles is not None:
        best = np.array([_profile_value(cfg.gnss, p, "max_solution_type") for p in profiles])
        divisor = np.array([_profile_value(cfg.gnss, p, "rate_divisor") for p in profiles])
    threshold = np.minimum(int(SolutionType.RTK_FLOAT), best)[..., None]
    on_rate = np.arange(n) % divisor[..., None] == divisor[..., None] - 1
    kind = np.asarray(g.solution_type)
    judged = g.available & (kind >= 0)  # an UNKNOWN type is not held against a fix
    return (
        (~g.available & on_rate)
        | ~np.asarray(schema.has_geometry(g))
        | (judged & (kind < threshold))
        | (drive.environment != Environment.OPEN_SKY)
    )


def _choose_windows(cfg, split: str, route: int, poor: np.ndarray, lay: Layout) -> np.ndarray:
    """Window indices kept from one route (all of them unless the split selects)."""
    if lay.candidates == lay.keep:
        return np.arange(lay.keep)
    rng = _streams(cfg, split, route)["selection"]
    first = lay.warmup // lay.steps_per_epoch
    per = lay.window // lay.steps_per_epoch
    score = poor[first : first + lay.candidates * per].reshape(lay.candidates, per).mean(-1)
    order = np.argsort(-(score + 1e-3 * rng.random(lay.candidates)), kind="stable")
    n_poor = min(cfg[split].poor_per_route, int(np.sum(score > 0)))
    rest = rng.permutation(order[n_poor:])
    return np.concatenate([order[:n_poor], rest[: lay.keep - n_poor]])


def _cut(route: schema.Drive, b: int, window: int, lay: Layout) -> schema.Drive:
    """Window ``window`` of route ``b``, re-centred on its initial position (float32)."""
    s0 = lay.warmup + window * lay.window
    steps = slice(s0, s0 + lay.window)
    r = lay.steps_per_epoch
    epochs = slice(s0 // r, (s0 + lay.window) // r)
    origin = route.truth[b, s0 - 1, :2]
    shift = np.concatenate([origin, [0.0, 0.0]])
    g = route.gnss
    f32 = np.float32
    return schema.Drive(
        frames=schema.SensorFrames(
            imu=route.frames.imu[b, steps].astype(f32),
            chassis=route.frames.chassis[b, steps].astype(f32),
            dt=route.frames.dt[b, steps].astype(f32),
        ),
        gnss=schema.GnssEpochs(
            z=(g.z[b, epochs] - shift).astype(f32),
            std=g.std[b, epochs].astype(f32),
            num_satellites=g.num_satellites[b, epochs].astype(f32),
            dop=g.dop[b, epochs].astype(f32),
            solution_type=g.solution_type[b, epochs].astype(np.int32),
            available=g.available[b, epochs].astype(bool),
            latency=g.latency[b, epochs].astype(f32),
        ),
        truth=(route.truth[b, steps] - shift).astype(f32),
        initial_state=(route.truth[b, s0 - 1] - shift).astype(f32),
        environment=route.environment[b, epochs].astype(np.int32),
    )


def segments(cfg: ml_collections.ConfigDict, split: str, indices: Sequence[int]) -> schema.Drive:
    """Segments by index, stacked ``[len(indices), ...]`` in the given order.

    Routes are simulated once each, in chunks that bound memory.
    """
    lay = layout(cfg, split)
    total = cfg[split].num_segments
    indices = [int(i) for i in indices]
    if any(i < 0 or i >= total for i in indices):
        raise ValueError(f"indices: split {split!r} has segments 0..{total - 1}")
    routes = sorted({i // lay.keep for i in indices})
    per_chunk = max(1, _MAX_ROUTE_STEPS // lay.route_steps)
    cut: dict[int, schema.Drive] = {}
    for c in range(0, len(routes), per_chunk):
        chunk = routes[c : c + per_chunk]
        batch = simulate_routes(cfg, split, chunk)
        poor = poor_epochs(batch, cfg, [route_receiver(cfg, split, r)[0] for r in chunk])
        for b, route in enumerate(chunk):
            windows = _choose_windows(cfg, split, route, poor[b], lay)
            for slot, w in enumerate(windows):
                j = route * lay.keep + slot
                if j < total:
                    cut[j] = _cut(batch, b, int(w), lay)
    return schema.stack_drives([cut[i] for i in indices])


def generate_split(
    cfg: ml_collections.ConfigDict, split: str, start: int = 0, count: int | None = None
) -> schema.Drive:
    """Segments ``start .. start + count - 1`` of a split, stacked ``[count, ...]``.

    Args:
      cfg: the data config.
      split: ``train_short``, ``train_long``, ``test`` or ``trip``.
      start: first segment index.
      count: number of segments (default: to the end of the split).

    Returns:
      :class:`jaxfuse.schema.Drive`, numpy float32 (int32 labels and types, bool
      availability); bit-identical for the same (seed, split, index) however sliced.
    """
    total = cfg[split].num_segments
    count = total - start if count is None else count
    return segments(cfg, split, range(start, start + count))


def drives_config(cfg: ml_collections.ConfigDict, receiver: str, count: int,
                  duration_s: float, seed: int) -> ml_collections.ConfigDict:
    """A data config whose ``test`` split is ``count`` whole drives of ``duration_s`` with
    one receiver profile, every other setting ``cfg``'s: drives to write as logs
    (:func:`write_logs`), for example of the held-out receiver."""
    if receiver not in cfg.gnss.profiles:
        raise ValueError(f"receiver: expected one of {list(cfg.gnss.profiles)}, got "
                         f"{receiver!r}")
    if count < 1 or duration_s <= 0:
        raise ValueError(f"count, duration_s: expected positive values, got {count}, "
                         f"{duration_s}")
    out = cfg.copy_and_resolve_references()
    out.seed = int(seed)
    out.test.num_segments = int(count)
    out.test.duration_s = float(duration_s)
    out.test.segments_per_route = 1
    out.test.receiver_mix = ml_collections.ConfigDict(
        {name: float(name == receiver) for name in cfg.gnss.profiles})
    return out


def write_logs(cfg: ml_collections.ConfigDict, out_dir: str | os.PathLike,
               split: str = "test", file_format: str = "csv") -> list[Path]:
    """Write each route of ``split`` (one segment per route) as an open-format log
    ``out_dir/drive_NNN`` (:func:`jaxfuse.io.logformat.write_drive`), truth included, the
    warm-up left out; returns the folders."""
    from jaxfuse.io.logformat import write_drive

    lay = layout(cfg, split)
    if lay.keep != 1 or lay.candidates != 1:
        raise ValueError(f"config.{split}.segments_per_route: expected one segment per "
                         f"route to write whole drives, got {lay.keep}")
    out, folders = Path(out_dir), []
    for route in range(cfg[split].num_segments):
        whole = simulate_routes(cfg, split, [route])
        drive = _cut(whole, 0, 0, lay)
        folders.append(write_drive(drive, out / f"drive_{route:03d}",
                                   file_format=file_format))
    return folders


def source_digest() -> str:
    """SHA-256 of the simulator's source (``jaxfuse/sim/*.py``, ``jaxfuse/schema.py`` and
    ``jaxfuse/io/logformat.py``, whose ``derive_missing_chassis`` it uses), hex."""
    return integrity.sources_digest(_SOURCE_ROOT, _SOURCE_GLOBS)


def config_hash(cfg: ml_collections.ConfigDict) -> str:
    """SHA-256 of the data config and of the simulator's source (:func:`source_digest`),
    hex: a change to either invalidates a cache."""
    text = json.dumps(cfg.to_dict(), sort_keys=True, default=repr) + source_digest()
    return hashlib.sha256(text.encode()).hexdigest()


def load_or_generate(cfg: ml_collections.ConfigDict, split: str, cache_dir: str) -> schema.Drive:
    """A whole split from the disk cache, generating (and caching) it when stale or absent.

    See the module docstring for the format. Safe against interrupted writes: a cache is
    read only when its manifest and its arrays both carry the current config's hash.
    """
    os.makedirs(cache_dir, exist_ok=True)
    npz_path = os.path.join(cache_dir, f"{split}.npz")
    manifest_path = os.path.join(cache_dir, f"{split}.json")
    digest = config_hash(cfg)
    try:
        if not os.path.exists(manifest_path):
            raise FileNotFoundError(manifest_path)
        with open(manifest_path) as f:
            manifest = json.load(f)
        if manifest.get("config_hash") == digest:
            with np.load(npz_path) as data:
                leaves = {k: data[k] for k in data.files if k != "config_hash"}
                if (str(data["config_hash"]) == digest
                        and integrity.tree_digest(leaves) == manifest.get("arrays_sha256")):
                    return schema.drive_from_arrays(leaves)
            print(f"{npz_path}: damaged or stale cache; generating it again")
    except FileNotFoundError:
        print(f"{npz_path}: not cached yet; generating it")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        print(f"{npz_path}: unreadable cache; generating it again")
    drive = generate_split(cfg, split)
    arrays = schema.drive_arrays(drive)
    integrity.atomic_write(npz_path, lambda f: np.savez(f, config_hash=np.array(digest), **arrays))
    manifest = {
        "format": CACHE_FORMAT,
        "split": split,
        "config_hash": digest,
        "segments": int(drive.truth.shape[0]),
        "steps": int(drive.truth.shape[1]),
        "epochs": int(drive.environment.shape[1]),
        "arrays_sha256": integrity.tree_digest(arrays),
    }
    text = json.dumps(manifest, indent=1).encode()
    integrity.atomic_write(manifest_path, lambda f: f.write(text))
    return drive
