"""The manoeuvre library, route composition and the environment along a route.

A route is a sequence of manoeuvres drawn from a mix; each manoeuvre expands into up to
three primitive *blocks*. A block first changes speed to its target (an S-curve whose length
:mod:`~jaxfuse.sim.vehicle` derives from the acceleration and jerk limits), then holds that
speed for ``hold`` seconds while its heading follows a shape (straight, turn, lane change,
nudge). Turn speeds are chosen so that the lateral acceleration at peak curvature stays
under the limit; block 0 of every manoeuvre holds at least 2 s, which bounds the number of
manoeuvres a route needs.

Environments are places: stretches along the route's distance (open sky, urban canyon,
dense canopy, tunnel, overpass) drawn from a mix; re-acquisition is a time window after a
tunnel or overpass and is labelled in :mod:`~jaxfuse.sim.gnss`.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import ml_collections
import numpy as np

from jaxfuse.schema import Environment

MIN_HOLD_S = 2.0  # every manoeuvre's first block lasts at least this long
TURN_RAMP = 0.25  # share of a turn spent ramping curvature in and again out
PEAK_CURVATURE = 1.0 / (1.0 - TURN_RAMP)  # peak / mean curvature of a turn


class Shape(enum.IntEnum):
    """Heading shape of a block's hold phase (see :func:`jaxfuse.sim.vehicle.shape_profile`)."""

    STRAIGHT = 0
    TURN = 1  # heading changes by ``amplitude`` rad, curvature ramps in and out
    LANE_CHANGE = 2  # lateral offset of amplitude * S metres (S = hold distance)
    NUDGE = 3  # out by amplitude * S metres and back


MANOEUVRES = (
    "cruise",
    "high_speed",
    "stop",
    "hard_brake",
    "standstill",
    "turn_left",
    "turn_right",
    "u_turn",
    "roundabout",
    "lane_change",
    "nudge",
    "creep",
    "reverse",
)
BLOCKS_PER_MANOEUVRE = 3
_NUM_PARAMS = 8


class Blocks(NamedTuple):
    """Primitive blocks of one route, ``[NB]`` each (``[B, NB]`` when stacked).

    Attributes:
      speed: target speed, m/s, signed (negative reversing).
      hold: seconds at the target speed after the speed change.
      shape: int :class:`Shape` of the hold phase.
      amplitude: turn angle (rad) for TURN; offset / hold distance for LANE_CHANGE/NUDGE.
      hard: bool, the speed change uses the hard acceleration and jerk limits.
      effort: in (0, 1], scales the limits (drivers differ).
    """

    speed: np.ndarray
    hold: np.ndarray
    shape: np.ndarray
    amplitude: np.ndarray
    hard: np.ndarray
    effort: np.ndarray


class EnvMap(NamedTuple):
    """Environment stretches along one route's distance, ``[K]`` each.

    Attributes:
      end_m: distance at which each stretch ends (increasing; the last covers the route).
      kind: int :class:`Environment` of each stretch (no REACQUISITION here).
      severity: multipath size factor of the stretch (lognormal, median 1).
      reacquisition_s: re-acquisition time after the stretch (tunnels, overpasses; else 0).
    """

    end_m: np.ndarray
    kind: np.ndarray
    severity: np.ndarray
    reacquisition_s: np.ndarray


def _lerp(p: np.ndarray, bounds) -> np.ndarray:
    lo, hi = bounds
    return lo + (hi - lo) * p


def _rows(*blocks) -> np.ndarray:
    """Stack per-block ``(speed, dist_or_wait, shape, param, hard)`` tuples to [M, 3, 5]."""
    m = max(np.size(x) for b in blocks for x in b)
    out = np.full((m, BLOCKS_PER_MANOEUVRE, 5), np.nan)
    out[:, :, 2:] = 0.0
    for i, b in enumerate(blocks):
        for j, x in enumerate(b):
            out[:, i, j] = x
    return out


def _turn_speed(v_wish: np.ndarray, radius: np.ndarray, lat_max: float) -> np.ndarray:
    """Speed that keeps v^2 * peak curvature under ``lat_max``."""
    return np.minimum(v_wish, np.sqrt(lat_max * radius / PEAK_CURVATURE))


def _manoeuvre_table(p: np.ndarray, d: ml_collections.ConfigDict) -> dict[str, np.ndarray]:
    """Blocks of every manoeuvre type for every draw: name -> [M, 3, 5].

    Columns: target speed (NaN = keep the previous one), distance for moving blocks or wait
    time for stopped ones, shape, shape parameter (turn angle rad, or lateral offset m),
    hard flag.
    """
    deg = np.pi / 180.0
    lat = d.lat_accel_max
    v_city = _lerp(p[:, 0], d.urban_speed)
    v_fast = _lerp(p[:, 0], d.high_speed)
    sign = np.where(p[:, 7] < 0.5, 1.0, -1.0)
    turn = Shape.TURN

    def gentle_curve(v):
        radius = np.maximum(_lerp(p[:, 3], (100.0, 400.0)), PEAK_CURVATURE * v**2 / lat)
        angle = sign * _lerp(p[:, 4], (0.0, 30.0 * deg))
        return (v, radius * np.abs(angle), turn, angle, 0)

    r_turn = _lerp(p[:, 1], d.turn_radius_m)
    v_turn = _turn_speed(_lerp(p[:, 2], d.turn_speed), r_turn, lat)
    r_u = _lerp(p[:, 1], d.u_turn_radius_m)
    v_u = _turn_speed(_lerp(p[:, 2], (2.0, 4.0)), r_u, lat)
    u_angle = np.where(p[:, 7] < 0.85, np.pi, -np.pi)  # right-hand traffic: mostly left
    r_rb = _lerp(p[:, 1], d.roundabout_radius_m)
    r_defl = _lerp(p[:, 3], (15.0, 30.0))
    v_rb = _turn_speed(_lerp(p[:, 2], (4.0, 8.0)), np.minimum(r_rb, r_defl), lat)
    deflect = _lerp(p[:, 4], (50.0, 65.0)) * deg
    exit_no = np.searchsorted([0.3, 0.7, 0.9], p[:, 5], side="right") + 1  # 1st..4th exit
    circulate = (exit_no - 2) * 90.0 * deg + 2.0 * deflect
    lane_off = sign * _lerp(p[:, 3], (3.0, 3.7))  # one lane width
    lane_len = np.maximum(
        _lerp(p[:, 4], (40.0, 100.0)),
        v_city * np.sqrt(2.0 * np.pi * np.abs(lane_off) / d.lane_change_lat_accel),
    )
    v_nudge = _lerp(p[:, 0], (3.0, 10.0))
    nudge_off = sign * _lerp(p[:, 3], (0.5, 1.5))
    nudge_len = np.maximum(
        _lerp(p[:, 4], (20.0, 50.0)),
        2.0 * np.pi * v_nudge * np.sqrt(np.abs(nudge_off) / d.lane_change_lat_accel),
    )
    v_rev = -_lerp(p[:, 2], d.reverse_speed)
    rev_angle = _lerp(p[:, 4], (-60.0, 60.0)) * deg
    hard = p[:, 6] < d.hard_fraction
    return {
        "cruise": _rows((v_city, _lerp(p[:, 1], (50.0, 300.0))), gentle_curve(v_city)),
        "high_speed": _rows((v_fast, _lerp(p[:, 1], (500.0, 2000.0))), gentle_curve(v_fast)),
        "stop": _rows(
            (v_city, _lerp(p[:, 1], (30.0, 150.0)), 0, 0, hard),
            (0.0, _lerp(p[:, 2], (2.0, 15.0)), 0, 0, hard),
        ),
        "hard_brake": _rows(
            (v_city + 5.0, _lerp(p[:, 1], (50.0, 200.0)), 0, 0, 1),
            (0.0, _lerp(p[:, 2], (2.0, 8.0)), 0, 0, 1),
        ),
        "standstill": _rows((0.0, _lerp(p[:, 1], (5.0, 40.0)))),
        "turn_left": _rows(
            (v_turn, _lerp(p[:, 3], (5.0, 15.0))),
            (
                v_turn,
                r_turn * _lerp(p[:, 4], (75.0, 105.0)) * deg,
                turn,
                _lerp(p[:, 4], (75.0, 105.0)) * deg,
                0,
            ),
        ),
        "turn_right": _rows(
            (v_turn, _lerp(p[:, 3], (5.0, 15.0))),
            (
                v_turn,
                r_turn * _lerp(p[:, 4], (75.0, 105.0)) * deg,
                turn,
                -_lerp(p[:, 4], (75.0, 105.0)) * deg,
                0,
            ),
        ),
        "u_turn": _rows((v_u, _lerp(p[:, 3], (3.0, 8.0))), (v_u, r_u * np.pi, turn, u_angle, 0)),
        "roundabout": _rows(
            (v_rb, r_defl * deflect, turn, -deflect, 0),
            (v_rb, r_rb * np.abs(circulate), turn, circulate, 0),
            (v_rb, r_defl * deflect, turn, -deflect, 0),
        ),
        "lane_change": _rows(
            (v_city, _lerp(p[:, 1], (20.0, 100.0))),
            (v_city, lane_len, Shape.LANE_CHANGE, lane_off, 0),
        ),
        "nudge": _rows(
            (v_nudge, _lerp(p[:, 1], (10.0, 40.0))),
            (v_nudge, nudge_len, Shape.NUDGE, nudge_off, 0),
        ),
        "creep": _rows(
            (_lerp(p[:, 2], d.creep_speed), _lerp(p[:, 1], (3.0, 15.0))),
            (0.0, _lerp(p[:, 3], (1.0, 5.0))),
        ),
        "reverse": _rows(
            (0.0, _lerp(p[:, 1], (1.0, 3.0))),
            (
                v_rev,
                np.maximum(_lerp(p[:, 3], (5.0, 15.0)), 8.0 * np.abs(rev_angle)),
                turn,
                rev_angle,
                0,
            ),
            (0.0, _lerp(p[:, 5], (1.0, 3.0))),
        ),
    }


def sample_blocks(
    rng: np.random.Generator, duration_s: float, driving: ml_collections.ConfigDict, mix: str
) -> Blocks:
    """Draw a route's manoeuvres and expand them to blocks covering ``duration_s``.

    Args:
      rng: the route's generator for driving.
      duration_s: seconds the blocks must cover at least.
      driving: ``config.driving``.
      mix: name of a manoeuvre mix in ``driving.mixes``.

    Returns:
      :class:`Blocks` with ``NB = 3 * M`` entries, M = ceil(duration / 2 s) + 2.
    """
    weights = driving.mixes[mix]
    probs = np.array([weights[name] for name in MANOEUVRES], np.float64)
    num = int(np.ceil(duration_s / MIN_HOLD_S)) + 2
    kinds = rng.choice(len(MANOEUVRES), size=num, p=probs / probs.sum())
    params = rng.random((num, _NUM_PARAMS))
    effort = np.repeat(0.5 + 0.5 * rng.random(num), BLOCKS_PER_MANOEUVRE)
    table = _manoeuvre_table(params, driving)
    rows = np.stack([table[name] for name in MANOEUVRES])[kinds, np.arange(num)]
    speed, dist, shape, param, hard = (rows[..., i] for i in range(5))
    moving = np.abs(np.nan_to_num(speed)) > 0
    hold = np.where(moving, dist / np.where(moving, np.abs(speed), 1.0), dist)
    hold[:, 0] = np.maximum(hold[:, 0], MIN_HOLD_S)
    hold = np.where(np.isnan(speed), 0.0, hold)
    span = np.abs(np.nan_to_num(speed)) * hold
    offset_shape = (shape == Shape.LANE_CHANGE) | (shape == Shape.NUDGE)
    amplitude = np.where(offset_shape, param / np.where(span > 0, span, 1.0), param)
    return Blocks(
        speed=speed.ravel(),
        hold=hold.ravel(),
        shape=shape.astype(np.int32).ravel(),
        amplitude=amplitude.ravel(),
        hard=hard.astype(bool).ravel(),
        effort=effort,
    )


_PLACES = (
    Environment.OPEN_SKY,
    Environment.URBAN_CANYON,
    Environment.DENSE_CANOPY,
    Environment.TUNNEL,
    Environment.OVERPASS,
)


def sample_environment_map(
    rng: np.random.Generator,
    distance_m: float,
    env_cfg: ml_collections.ConfigDict,
    mix: str,
    min_tunnels: int = 0,
) -> EnvMap:
    """Draw environment stretches covering ``distance_m`` of road.

    Args:
      rng: the route's generator for environments.
      distance_m: distance the route drives (the stretches cover at least this).
      env_cfg: ``config.environment``.
      mix: name of an environment mix in ``env_cfg.mixes``.
      min_tunnels: tunnels the route must contain (the trail trip has some); where too few
        occur by chance, early stretches are turned into tunnels.

    Returns:
      :class:`EnvMap`; the route starts at a random point inside its first stretch.
    """
    names = [e.name.lower() for e in _PLACES]
    weights = np.array([env_cfg.mixes[mix][n] for n in names], np.float64)
    shortest = min(env_cfg.length_m[n][0] for n, w in zip(names, weights, strict=True) if w)
    num = int(np.ceil(distance_m / shortest)) + 2
    which = rng.choice(len(_PLACES), size=num, p=weights / weights.sum())
    lo = np.array([env_cfg.length_m[n][0] for n in names])[which]
    hi = np.array([env_cfg.length_m[n][1] for n in names])[which]
    fraction = rng.random(num)
    length = lo + (hi - lo) * fraction
    start_in = rng.random() * length[0]
    tunnel = _PLACES.index(Environment.TUNNEL)
    driven = np.cumsum(length) - length - start_in < distance_m
    missing = min_tunnels - int(np.sum(driven & (which == tunnel)))
    if missing > 0:
        # Every other stretch from the third on becomes a tunnel (early ones are driven).
        slots = [i for i in range(2, num, 2) if which[i] != tunnel][:missing]
        which[slots] = tunnel
        t_lo, t_hi = env_cfg.length_m.tunnel
        length[slots] = t_lo + (t_hi - t_lo) * fraction[slots]
    kind = np.array([int(e) for e in _PLACES], np.int32)[which]
    severity = np.exp(env_cfg.canyon_severity_log_std * rng.standard_normal(num))
    reacq = np.zeros(num)
    for env, name in ((Environment.TUNNEL, "tunnel"), (Environment.OVERPASS, "overpass")):
        lo_s, hi_s = env_cfg.reacquisition_s[name]
        reacq = np.where(kind == env, lo_s + (hi_s - lo_s) * rng.random(num), reacq)
    return EnvMap(
        end_m=np.cumsum(length) - start_in, kind=kind, severity=severity, reacquisition_s=reacq
    )
