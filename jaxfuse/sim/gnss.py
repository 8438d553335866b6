"""Environment-driven model of a dual-antenna GNSS receiver at the update rate.

Per epoch, from slowly varying latent processes (unit Gauss-Markov, mapped to (0, 1)
scores), the receiver picks a solution type against the place's shares, drops epochs,
tracks satellites and reports HDOP. The position error is the sum of

* base noise: actual_std[type] x HDOP x the environment's noise factor, part correlated
  (Gauss-Markov) and part white;
* NLOS multipath: a Gauss-Markov bias in the along/cross-track frame whose std is the
  place's (x the stretch's severity) and whose correlation decays with time and distance
  driven; it grows in over its time constant as a canyon begins and fades after it;
  weighted by how much each solution type lets it through (none for RTK fixed);
* re-acquisition jumps after an outage: an offset per episode, decaying as the receiver
  climbs the ladder single -> DGNSS -> float -> fixed;
* wild outliers: rare, metres to kilometres, with unremarkable flags.

The reported std is reported_std[type] x HDOP: the receiver cannot see NLOS, so in canyons
it understates the error by a large factor. Positions, Doppler speed and heading describe
the vehicle ``latency_s`` before the epoch's time stamp. Doppler speed is reported signed,
like the truth: the ENU Doppler velocity projected on the vehicle's axis.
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


def epoch_truth(traj: Trajectory, steps_per_epoch: int, latency_s: float, rate_hz: float):
    """Sample the truth at epochs ``n`` (steps ``(n + 1) R - 1``) and ``latency_s`` earlier.

    The lag is interpolated linearly between samples using the nominal rate (the small
    jitter option does not matter at this scale).
    """
    idx = np.arange(steps_per_epoch - 1, traj.t.shape[1], steps_per_epoch)
    lag = latency_s * rate_hz
    whole = int(np.floor(lag))
    frac = lag - whole
    k0 = np.clip(idx - whole, 0, None)
    k1 = np.clip(k0 - 1, 0, None)

    def lagged(a):
        return (1.0 - frac) * a[:, k0] + frac * a[:, k1]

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


def _solution_type(score, place_p, progress, ladder) -> np.ndarray:
    """Solution type from a (0, 1) quality score against the place's shares."""
    p_fixed, p_float, p_dgnss = place_p
    kind = np.full(score.shape, int(SolutionType.SINGLE))
    kind = np.where(score > 1.0 - p_fixed - p_float - p_dgnss, int(SolutionType.DGNSS), kind)
    kind = np.where(score > 1.0 - p_fixed - p_float, int(SolutionType.RTK_FLOAT), kind)
    kind = np.where(score > 1.0 - p_fixed, int(SolutionType.RTK_FIXED), kind)
    ceiling = int(SolutionType.SINGLE) + np.sum(
        progress[..., None] >= np.asarray(ladder[1:]), axis=-1
    )
    return np.minimum(kind, ceiling)


def _hold_last(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the last valid epoch at or before each epoch (-1 if none), per route."""
    epochs = np.arange(valid.shape[-1])
    last = np.maximum.accumulate(np.where(valid, epochs, -1), axis=-1)
    return last, np.take_along_axis(values, np.maximum(last, 0), axis=-1)


def receiver(
    truth: EpochTruth,
    env: EpochEnvironment,
    rngs: Sequence[np.random.Generator],
    cfg: ml_collections.ConfigDict,
) -> schema.GnssEpochs:
    """Receiver output for a batch of routes.

    Args:
      truth: truth at the epochs.
      env: environment at the epochs.
      rngs: one generator per route for the receiver.
      cfg: ``config.gnss``.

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
    label, place = env.label, env.place

    def table(name, at=label):
        return _table(cfg.env, name)[at]

    def unit_gm(i, tau):
        return processes.gauss_markov(w[:, i], np.exp(-dt / tau), 1.0)

    q_sol = unit_gm(0, cfg.quality_tau_s)
    shares = tuple(table(k, place) for k in ("p_fixed", "p_float", "p_dgnss"))
    kind = _solution_type(
        processes.normal_cdf(q_sol), shares, env.progress, cfg.reacquisition.ladder
    )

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
    available = ~dropped & (sats >= _MIN_FIX_SATS)

    # Outliers first: they cap the flags at DGNSS (plausible-looking, not RTK).
    rate = table("outlier_rate") if cfg.outliers.enabled else np.zeros(shape)
    outlier = u[:, 0] < rate
    kind = np.where(outlier, np.minimum(kind, int(SolutionType.DGNSS)), kind)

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
        along = processes.gauss_markov(w[:, 8], coeff, table("nlos_along_m", place) * env.severity)
        cross = processes.gauss_markov(w[:, 9], coeff, table("nlos_cross_m", place) * env.severity)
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
    pos_std = np.asarray(cfg.reported_std_m)[kind] * hdop * np.exp(0.1 * w[:, 12])

    # Doppler speed, signed like the truth.
    v_err = table("doppler_std") * np.sqrt(0.5) * (unit_gm(13, cfg.doppler.tau_s) + w[:, 14])
    speed = truth.v_fix + v_err
    speed_std = cfg.doppler.reported_std * hdop

    heading, heading_std = _heading(truth, label, w[:, 15:17], u[:, 3:5], dt, cfg)

    z = np.concatenate([pos, speed[..., None], heading[..., None]], axis=-1)
    std = np.stack([pos_std, pos_std, speed_std, heading_std], axis=-1)
    kind, z, std, sats, hdop, available = _outages(
        truth, place, tunnel_mode, kind, z, std, sats, hdop, available, cfg.tunnel
    )
    nan = np.nan
    return schema.GnssEpochs(
        z=np.where(available[..., None], z, nan),
        std=np.where(available[..., None], std, nan),
        num_satellites=np.where(available, sats, nan),
        dop=np.where(available, hdop, nan),
        solution_type=np.where(available, kind, int(SolutionType.NONE)).astype(np.int32),
        available=available,
    )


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


def _outages(truth, place, mode_u, kind, z, std, sats, hdop, available, tunnel):
    """Tunnel behaviour of the receiver: silent, stale repeats, or dead reckoning."""
    in_tunnel = place == Environment.TUNNEL
    stale = mode_u < tunnel.p_stale
    dead_reckoning = ~stale & (mode_u < tunnel.p_stale + tunnel.p_dead_reckoning)
    good = available & ~in_tunnel
    last, held_kind = _hold_last(kind, good)
    held = last >= 0
    fill = in_tunnel & held & (stale | dead_reckoning)[:, None]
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
    hdop = np.where(fill, tunnel.stale_dop, hdop)
    sats = np.where(fill, np.minimum(sats, _MAX_OUTAGE_SATS), sats)
    return kind, z, std, sats, hdop, available | fill
