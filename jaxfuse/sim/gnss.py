"""Environment-driven model of a GNSS receiver at the update rate, and its population.

Per epoch, from slowly varying latent processes (unit Gauss-Markov, mapped to (0, 1)
scores), the receiver picks a solution type against the place's shares (capped at its
best type), drops epochs, tracks satellites and reports HDOP. The position error is the
sum of

* base noise: actual_std[type] x HDOP x the environment's noise factor, part correlated
  (Gauss-Markov) and part white;
* NLOS multipath: a Gauss-Markov bias in the along/cross-track frame whose std is the
  place's (x the stretch's severity x the receiver's ``nlos_scale``) and whose
  correlation decays with time and distance driven; it grows in over its time constant
  as a canyon begins and fades after it; weighted by how much each solution type lets it
  through (none for RTK fixed);
* re-acquisition jumps after an outage: an offset per episode, decaying as the receiver
  climbs the ladder single -> DGNSS -> float -> fixed;
* wild outliers: rare, 20 m to 2 km, flagged with the best type the receiver (and the
  ladder) allows and that type's small std.

The reported std is reported_std[type] x HDOP: the receiver cannot see NLOS, so in canyons
it understates the error by a large factor. Positions, speed and heading describe the
vehicle ``latency`` before the epoch's time stamp. A dual-antenna receiver reports the
Doppler velocity projected on the vehicle's axis (signed like the truth) and its
heading; a single-antenna one reports the norm of the Doppler velocity (unsigned) and its
direction, the course over ground.

Receiver profiles (``config.gnss.profiles``) override this model and its reporting
conventions (:func:`profile_config`); :func:`receivers` runs a batch of routes whose
receivers differ.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.schema import Environment, SolutionType
from jaxfuse.sim import processes
from jaxfuse.sim.config import ENV_NAMES
from jaxfuse.sim.scenarios import EnvMap
from jaxfuse.sim.vehicle import Trajectory

_OPEN_SKY_SATS = 18.0  # HDOP scales as (open-sky satellites / tracked satellites)
_MIN_FIX_SATS = 4  # no position fix with fewer satellites
_MAX_OUTAGE_SATS = 3  # what a receiver still tracks in a tunnel


class EpochTruth(NamedTuple):
    """Truth at the epochs of a batch of routes, ``[B, N]`` each.

    Attributes:
      t: epoch time stamps, s.
      x, y, v, psi: truth at the time stamp (psi unwrapped).
      x_fix, y_fix, v_fix, psi_fix: truth ``latency`` earlier, what the fix describes.
      distance: distance driven at the time stamp, m.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    x_fix: np.ndarray
    y_fix: np.ndarray
    v_fix: np.ndarray
    psi_fix: np.ndarray
    distance: np.ndarray


class EpochEnvironment(NamedTuple):
    """Environment at the epochs, ``[B, N]`` each.

    Attributes:
      place: int :class:`Environment` of the road stretch (never REACQUISITION).
      label: int :class:`Environment`: the place, or REACQUISITION after an outage.
      progress: re-acquisition progress in [0, 1) while re-acquiring, else 1.
      severity: multipath size factor of the stretch.
      outage_epoch: index of the last outage (tunnel/overpass) epoch so far, -1 if none.
    """

    place: np.ndarray
    label: np.ndarray
    progress: np.ndarray
    severity: np.ndarray
    outage_epoch: np.ndarray


def epoch_truth(traj: Trajectory, steps_per_epoch: int, latency_s, rate_hz: float):
    """Sample the truth at epochs ``n`` (steps ``(n + 1) R - 1``) and ``latency_s`` earlier.

    ``latency_s`` is a scalar or one value per route ``[B]``. The lag is interpolated
    linearly between samples using the nominal rate (the small jitter option does not
    matter at this scale).
    """
    idx = np.arange(steps_per_epoch - 1, traj.t.shape[1], steps_per_epoch)
    lag = np.broadcast_to(np.asarray(latency_s, np.float64) * rate_hz, traj.t.shape[:1])
    whole = np.floor(lag).astype(int)[:, None]
    frac = (lag - whole[:, 0])[:, None]
    k0 = np.clip(idx - whole, 0, None)
    k1 = np.clip(k0 - 1, 0, None)

    def lagged(a):
        return (1.0 - frac) * np.take_along_axis(a, k0, 1) + frac * np.take_along_axis(a, k1, 1)

    return EpochTruth(
        t=traj.t[:, idx],
        x=traj.x[:, idx],
        y=traj.y[:, idx],
        v=traj.v[:, idx],
        psi=traj.psi[:, idx],
        x_fix=lagged(traj.x),
        y_fix=lagged(traj.y),
        v_fix=lagged(traj.v),
        psi_fix=lagged(traj.psi),
        distance=traj.distance[:, idx],
    )


def environment_along(maps: Sequence[EnvMap], truth: EpochTruth) -> EpochEnvironment:
    """Label each epoch with its place and re-acquisition state."""
    outage_kinds = (Environment.TUNNEL, Environment.OVERPASS)
    fields = []
    for env_map, dist, t in zip(maps, truth.distance, truth.t, strict=True):
        stretch = np.minimum(
            np.searchsorted(env_map.end_m, dist, side="right"), env_map.kind.size - 1
        )
        place = env_map.kind[stretch]
        outage = np.isin(place, outage_kinds)
        epochs = np.arange(place.size)
        last = np.maximum.accumulate(np.where(outage, epochs, -1))
        since = t - t[np.maximum(last, 0)]
        duration = env_map.reacquisition_s[stretch[np.maximum(last, 0)]]
        reacq = ~outage & (last >= 0) & (since < duration)
        progress = np.where(reacq, since / np.where(duration > 0, duration, 1.0), 1.0)
        label = np.where(reacq, int(Environment.REACQUISITION), place)
        fields.append((place, label, progress, env_map.severity[stretch], last))
    return EpochEnvironment(*(np.stack(f) for f in zip(*fields, strict=True)))


def _table(env_cfg: ml_collections.ConfigDict, name: str) -> np.ndarray:
    """A per-environment parameter as an array indexed by :class:`Environment` value."""
    return np.array([env_cfg[e][name] for e in ENV_NAMES], np.float64)


def _ladder_ceiling(progress, ladder) -> np.ndarray:
    """Best solution type allowed at re-acquisition ``progress`` (RTK_FIXED at 1)."""
    return int(SolutionType.SINGLE) + np.sum(
        progress[..., None] >= np.asarray(ladder[1:]), axis=-1
    )


def _solution_type(score, place_p, progress, ladder) -> np.ndarray:
    """Solution type from a (0, 1) quality score against the place's shares."""
    p_fixed, p_float, p_dgnss = place_p
    kind = np.full(score.shape, int(SolutionType.SINGLE))
    kind = np.where(score > 1.0 - p_fixed - p_float - p_dgnss, int(SolutionType.DGNSS), kind)
    kind = np.where(score > 1.0 - p_fixed - p_float, int(SolutionType.RTK_FLOAT), kind)
    kind = np.where(score > 1.0 - p_fixed, int(SolutionType.RTK_FIXED), kind)
    return np.minimum(kind, _ladder_ceiling(progress, ladder))


def _hold_last(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the last valid epoch at or before each epoch (-1 if none), per route."""
    epochs = np.arange(valid.shape[-1])
    last = np.maximum.accumulate(np.where(valid, epochs, -1), axis=-1)
    return last, np.take_along_axis(values, np.maximum(last, 0), axis=-1)


def profile_config(cfg: ml_collections.ConfigDict, name: str) -> ml_collections.ConfigDict:
    """The receiver model of profile ``name``: ``cfg`` (``config.gnss``) with its overrides."""
    if name not in cfg.profiles:
        raise ValueError(f"profile: expected one of {sorted(cfg.profiles)}, got {name!r}")
    merged = cfg.copy_and_resolve_references()
    merge_overrides(merged, cfg.profiles[name])
    return merged


def merge_overrides(node: ml_collections.ConfigDict, overrides) -> None:
    """Apply nested ``overrides`` (a ConfigDict or dict) onto ``node`` in place."""
    for key, value in overrides.items():
        if isinstance(value, (ml_collections.ConfigDict, dict)):
            merge_overrides(node[key], value)
        else:
            node[key] = value


def receivers(
    truth: EpochTruth,
    env: EpochEnvironment,
    rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
    profiles: Sequence[str],
    latency: np.ndarray,
    overrides=None,
) -> schema.GnssEpochs:
    """Receiver output for a batch of routes, each with its own profile and latency.

    Routes are grouped by profile and each group goes through :func:`receiver` with the
    profile's merged config (then ``overrides``); the result is in route order. Every
    route draws from its own generator, so grouping does not change its numbers.

    Args:
      truth, env: as for :func:`receiver`, ``[B, N]``.
      rngs: one generator per route.
      cfg: ``config.gnss`` with its ``profiles``.
      profiles: ``[B]`` profile names.
      latency: ``[B]`` fix latency of each route, s (the lag ``truth`` was sampled with).
      overrides: optional nested overrides applied to every profile (a split's tunnel mode).
    """
    names = np.asarray(profiles)
    latency = np.asarray(latency, np.float64)
    parts = []
    for name in dict.fromkeys(profiles):
        idx = np.flatnonzero(names == name)
        pcfg = profile_config(cfg, name)
        if overrides:
            merge_overrides(pcfg, overrides)
        parts.append(
            (
                idx,
                receiver(
                    EpochTruth(*(a[idx] for a in truth)),
                    EpochEnvironment(*(a[idx] for a in env)),
                    [rngs[i] for i in idx],
                    pcfg,
                    latency[idx],
                ),
            )
        )
    fields = []
    for f in range(len(schema.GnssEpochs._fields)):
        first = parts[0][1][f]
        out = np.empty((names.size, *first.shape[1:]), first.dtype)
        for idx, g in parts:
            out[idx] = g[f]
        fields.append(out)
    return schema.GnssEpochs(*fields)


def receiver(
    truth: EpochTruth,
    env: EpochEnvironment,
    rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
    latency: np.ndarray | float = 0.0,
) -> schema.GnssEpochs:
    """Receiver output for a batch of routes with one receiver model.

    Args:
      truth: truth at the epochs.
      env: environment at the epochs.
      rngs: one generator per route for the receiver.
      cfg: ``config.gnss``, or one profile of it (:func:`profile_config`).
      latency: the routes' fix latency, s (scalar or ``[B]``), written to
        ``GnssEpochs.latency``; ``truth`` must have been sampled with it.

    Returns:
      :class:`jaxfuse.schema.GnssEpochs` ``[B, N, ...]`` (float64 / int32 / bool).
    """
    shape = truth.t.shape
    n = shape[-1]
    dt = np.diff(truth.t, axis=-1, prepend=truth.t[:, :1] - (truth.t[:, 1:2] - truth.t[:, :1]))
    ds = np.diff(truth.distance, axis=-1, prepend=truth.distance[:, :1])
    w = processes.normal(rngs, (17, n))  # rows: see the uses below, one row per use
    u = processes.uniform(rngs, (5, n))
    tunnel_mode = processes.uniform(rngs, ())
    w_course = processes.normal(rngs, (2, n))  # cross-track Doppler of course receivers
    label, place = env.label, env.place
    best = int(cfg.max_solution_type)

    def table(name, at=label):
        return _table(cfg.env, name)[at]

    def unit_gm(i, tau, rows=w):
        return processes.gauss_markov(rows[:, i], np.exp(-dt / tau), 1.0)

    q_sol = unit_gm(0, cfg.quality_tau_s)
    shares = tuple(table(k, place) for k in ("p_fixed", "p_float", "p_dgnss"))
    kind = _solution_type(
        processes.normal_cdf(q_sol), shares, env.progress, cfg.reacquisition.ladder
    )
    kind = np.minimum(kind, best)

    # Satellites and geometry, correlated with the solution quality.
    reacq_sats = table("sats_mean", int(Environment.REACQUISITION))
    sats_mean = np.where(
        label == Environment.REACQUISITION,
        reacq_sats + (table("sats_mean", place) - reacq_sats) * env.progress,
        table("sats_mean"),
    )
    sats_z = 0.6 * q_sol + 0.8 * unit_gm(1, cfg.sats_tau_s)
    sats = np.clip(np.round(sats_mean + table("sats_sd") * sats_z), 0.0, 40.0) + 0.0  # no -0
    hdop = (
        table("hdop_geometry")
        * _OPEN_SKY_SATS
        / np.maximum(sats, _MIN_FIX_SATS)
        * np.exp(0.1 * w[:, 2])
    )
    dropped = processes.normal_cdf(unit_gm(3, cfg.drop_tau_s)) < table("p_drop")
    on_rate = np.arange(n) % cfg.rate_divisor == cfg.rate_divisor - 1
    available = ~dropped & (sats >= _MIN_FIX_SATS) & on_rate

    # Outliers: wild errors that carry the receiver's best-looking flags.
    rate = table("outlier_rate") if cfg.outliers.enabled else np.zeros(shape)
    outlier = u[:, 0] < rate

    # Position error.
    actual = np.asarray(cfg.actual_std_m)[kind] * hdop * table("noise_mult")
    white_share = cfg.base_white_share
    base = [
        actual
        * (
            np.sqrt(1.0 - white_share) * unit_gm(4 + i, cfg.base_tau_s)
            + np.sqrt(white_share) * w[:, 6 + i]
        )
        for i in range(2)
    ]
    error = np.stack(base, axis=-1)
    if cfg.nlos.enabled:
        coeff = np.exp(-dt / cfg.nlos.tau_s - ds / cfg.nlos.decorrelation_m)
        size = env.severity * cfg.nlos_scale
        along = processes.gauss_markov(w[:, 8], coeff, table("nlos_along_m", place) * size)
        cross = processes.gauss_markov(w[:, 9], coeff, table("nlos_cross_m", place) * size)
        c, s = np.cos(truth.psi_fix), np.sin(truth.psi_fix)
        weight = np.asarray(cfg.nlos_weight)[kind]
        error += weight[..., None] * np.stack([along * c - cross * s, along * s + cross * c], -1)
    reacquiring = label == Environment.REACQUISITION
    episode = np.maximum(env.outage_epoch, 0)
    decay = np.where(reacquiring & (kind < SolutionType.RTK_FIXED), (1 - env.progress) ** 2, 0)
    jump = np.stack([np.take_along_axis(w[:, 10 + i], episode, -1) for i in range(2)], -1)
    error += cfg.reacquisition.jump_std_m * decay[..., None] * jump
    lo, hi = np.log(cfg.outliers.magnitude_m)
    magnitude = np.where(outlier, np.exp(lo + (hi - lo) * u[:, 1]), 0.0)
    direction = 2.0 * np.pi * u[:, 2]
    error += np.stack([magnitude * np.cos(direction), magnitude * np.sin(direction)], -1)
    pos = np.stack([truth.x_fix, truth.y_fix], -1) + error
    # What the receiver says it has: outliers claim its best type (as far as the
    # re-acquisition ladder allows).
    ceiling = _ladder_ceiling(env.progress, cfg.reacquisition.ladder)
    flag = np.where(outlier, np.minimum(best, ceiling), kind)
    pos_std = np.asarray(cfg.reported_std_m)[flag] * hdop * np.exp(0.1 * w[:, 12])

    # Doppler speed and the heading.
    doppler_std = table("doppler_std") * cfg.doppler_std_scale * np.sqrt(0.5)
    v_err = doppler_std * (unit_gm(13, cfg.doppler.tau_s) + w[:, 14])
    speed_std = cfg.doppler.reported_std * hdop
    if cfg.heading_source == "dual_antenna":
        speed = truth.v_fix + v_err  # signed like the truth: projected on the vehicle axis
        heading, heading_std = _heading(truth, label, w[:, 15:17], u[:, 3:5], dt, cfg)
    elif cfg.heading_source == "course":
        v_cross = doppler_std * (unit_gm(0, cfg.doppler.tau_s, w_course) + w_course[:, 1])
        speed, heading, heading_std = _course(truth, v_err, v_cross, speed_std, cfg)
    else:
        raise ValueError(
            f"heading_source: expected 'dual_antenna' or 'course', got {cfg.heading_source!r}"
        )

    z = np.concatenate([pos, speed[..., None], heading[..., None]], axis=-1)
    std = np.stack([pos_std, pos_std, speed_std, heading_std], axis=-1)
    sats_reported = np.round(sats * cfg.satellites_scale)
    flag, z, std, sats_reported, dop, available = _outages(
        truth, place, tunnel_mode, flag, z, std, sats_reported, hdop * cfg.dop_scale,
        available, on_rate, cfg.tunnel,
    )
    std = std * cfg.std_scale
    nan = np.nan
    reports = cfg.reports

    def reported(on, values):
        mask = available[(...,) + (None,) * (values.ndim - available.ndim)]
        return np.where(mask, values, nan) if on else np.full(values.shape, nan)

    if reports.solution_type:
        solution = np.where(available, flag, int(SolutionType.NONE))
    else:
        solution = np.full(shape, int(SolutionType.UNKNOWN))
    return schema.GnssEpochs(
        z=np.where(available[..., None], z, nan),
        std=reported(reports.std, std),
        num_satellites=reported(reports.satellites, sats_reported),
        dop=reported(reports.dop, dop),
        solution_type=solution.astype(np.int32),
        available=available,
        latency=np.broadcast_to(np.asarray(latency, np.float64).reshape(-1, 1), shape).copy(),
    )


def _course(truth, v_err, v_cross, speed_std, cfg):
    """Single-antenna speed and course over ground from the ENU Doppler velocity.

    The velocity is the truth along the direction of travel (the heading, or the heading
    + pi when reversing) plus along- and cross-track Doppler errors; speed is its norm
    (unsigned), the course its direction, NaN (with its std) below ``course_min_speed``.
    """
    along = np.abs(truth.v_fix) + v_err
    speed = np.hypot(along, v_cross)
    travel = truth.psi_fix + np.where(truth.v_fix < 0, np.pi, 0.0)
    course = processes.wrap_angle(travel + np.arctan2(v_cross, along))
    slow = speed < cfg.course_min_speed
    course_std = speed_std / np.maximum(speed, cfg.course_min_speed)
    return speed, np.where(slow, np.nan, course), np.where(slow, np.nan, course_std)


def _heading(truth, label, w, u, dt, cfg):
    """Dual-antenna heading and its reported std ``[B, N]`` (NaN where invalid).

    ``w``: ``[B, 2, N]`` normals (solution episodes, noise); ``u``: ``[B, 2, N]`` uniforms
    (garbage draw, garbage value).
    """
    h = cfg.heading
    fixed_std = h.fixed_std_rad / cfg.antenna_baseline_m
    score = processes.normal_cdf(processes.gauss_markov(w[:, 0], np.exp(-dt / h.tau_s), 1.0))
    p_fixed = _table(cfg.env, "heading_p_fixed")[label]
    p_float = _table(cfg.env, "heading_p_float")[label]
    slow = np.abs(truth.v_fix) < h.slow_speed
    fixed = score > 1.0 - p_fixed
    floating = ~fixed & (score > 1.0 - p_fixed - p_float)
    p_garbage = _table(cfg.env, "heading_p_garbage")[label] * np.where(
        slow, h.slow_garbage_boost, 1.0
    )
    garbage = ~fixed & (u[:, 0] < p_garbage)
    err_std = np.where(fixed, fixed_std * np.where(slow, h.slow_std_mult, 1.0), h.float_std_rad)
    value = np.where(garbage, 2.0 * np.pi * u[:, 1], truth.psi_fix + err_std * w[:, 1])
    reported = np.select(
        [garbage, fixed, floating],
        [h.reported_garbage_std_rad, fixed_std, h.reported_float_std_rad],
        np.nan,
    )
    valid = fixed | floating | garbage
    return np.where(valid, processes.wrap_angle(value), np.nan), reported


def _outages(truth, place, mode_u, kind, z, std, sats, dop, available, on_rate, tunnel):
    """Tunnel behaviour of the receiver: silent, stale repeats, or dead reckoning.

    Filled epochs (on the receiver's own rate) carry DOP ``stale_dop`` and at most three
    satellites; their solution type is the held one (stale) or SINGLE (dead reckoning).
    """
    in_tunnel = place == Environment.TUNNEL
    stale = mode_u < tunnel.p_stale
    dead_reckoning = ~stale & (mode_u < tunnel.p_stale + tunnel.p_dead_reckoning)
    good = available & ~in_tunnel
    last, held_kind = _hold_last(kind, good)
    held = last >= 0
    fill = in_tunnel & held & (stale | dead_reckoning)[:, None] & on_rate
    take = np.maximum(last, 0)[..., None]
    held_z = np.take_along_axis(z, take, axis=1)
    held_std = np.take_along_axis(std, take, axis=1)
    elapsed = truth.t - np.take_along_axis(truth.t, np.maximum(last, 0), axis=-1)
    heading = np.take_along_axis(truth.psi_fix, np.maximum(last, 0), axis=-1)
    step = held_z[..., 2] * elapsed
    dr = dead_reckoning[:, None]
    extrapolated = held_z.copy()
    extrapolated[..., 0] += np.where(dr, step * np.cos(heading), 0.0)
    extrapolated[..., 1] += np.where(dr, step * np.sin(heading), 0.0)
    grown = held_std.copy()
    grown[..., :2] += np.where(dr, tunnel.dr_std_growth * elapsed, 0.0)[..., None]
    z = np.where(fill[..., None], extrapolated, z)
    std = np.where(fill[..., None], grown, std)
    kind = np.where(fill, np.where(dr, int(SolutionType.SINGLE), held_kind), kind)
    dop = np.where(fill, tunnel.stale_dop, dop)
    sats = np.where(fill, np.minimum(sats, _MAX_OUTAGE_SATS), sats)
    return kind, z, std, sats, dop, available | fill
