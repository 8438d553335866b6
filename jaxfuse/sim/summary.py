"""Dataset summary: driving totals, environment shares and GNSS error statistics.

Errors are horizontal: |z_xy - truth_xy| against the truth at the epoch's own step (what a
filter sees, latency included) and, as ``*_fix_time``, against the truth ``latency_s``
earlier (the receiver's own error, which is what its reported std describes). The
reported std is the horizontal one, sqrt(std_x^2 + std_y^2), comparable to an RMS error.
"""

from __future__ import annotations

from collections.abc import Iterable

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.schema import Environment, SolutionType


def _lagged(truth: np.ndarray, r: int, lag_steps: float) -> np.ndarray:
    """Truth ``[B, N, 4]`` interpolated ``lag_steps`` before each epoch's step."""
    idx = np.arange(r - 1, truth.shape[1], r)
    whole = int(np.floor(lag_steps))
    frac = lag_steps - whole
    k0 = np.clip(idx - whole, 0, None)
    k1 = np.clip(k0 - 1, 0, None)
    return (1.0 - frac) * truth[:, k0] + frac * truth[:, k1]


def epoch_records(drive: schema.Drive, cfg: ml_collections.ConfigDict) -> dict[str, np.ndarray]:
    """Flat per-epoch records of a batch of drives (available or not)."""
    r = schema.predictions_per_update(drive)
    truth = np.asarray(drive.truth, np.float64)
    at_step = truth[:, r - 1 :: r]
    at_fix = _lagged(truth, r, cfg.gnss.latency_s * cfg.imu_rate_hz)
    g = drive.gnss
    z = np.asarray(g.z, np.float64)
    heading_err = np.mod(z[..., 3] - at_step[..., 3] + np.pi, 2 * np.pi) - np.pi
    return {
        "env": np.asarray(drive.environment).ravel(),
        "type": np.asarray(g.solution_type).ravel(),
        "available": np.asarray(g.available).ravel(),
        "err": np.linalg.norm(z[..., :2] - at_step[..., :2], axis=-1).ravel(),
        "err_fix": np.linalg.norm(z[..., :2] - at_fix[..., :2], axis=-1).ravel(),
        "std": np.linalg.norm(np.asarray(g.std[..., :2], np.float64), axis=-1).ravel(),
        "speed_err": (z[..., 2] - at_step[..., 2]).ravel(),
        "heading_err": heading_err.ravel(),
    }


_FIX_KEYS = (
    "position_rmse_m",
    "position_p95_m",
    "position_median_m",
    "position_rmse_fix_time_m",
    "position_p95_fix_time_m",
    "reported_std_median_m",
    "median_error_over_std",
    "speed_rmse_mps",
    "heading_valid",
    "heading_p95_deg",
)


def _stats(rec: dict[str, np.ndarray], mask: np.ndarray, total: int) -> dict[str, float]:
    ok = mask & rec["available"]
    out = {
        "share_of_time": float(mask.sum() / max(total, 1)),
        "availability": float(ok.sum() / max(mask.sum(), 1)),
        "epochs": int(mask.sum()),
    }
    if not ok.any():
        return out | dict.fromkeys(_FIX_KEYS)
    err, err_fix, std = rec["err"][ok], rec["err_fix"][ok], rec["std"][ok]
    heading = rec["heading_err"][ok]
    heading = heading[np.isfinite(heading)]
    out.update(
        position_rmse_m=float(np.sqrt(np.mean(err**2))),
        position_p95_m=float(np.percentile(err, 95)),
        position_median_m=float(np.median(err)),
        position_rmse_fix_time_m=float(np.sqrt(np.mean(err_fix**2))),
        position_p95_fix_time_m=float(np.percentile(err_fix, 95)),
        reported_std_median_m=float(np.median(std)),
        median_error_over_std=float(np.median(err_fix / std)),
        speed_rmse_mps=float(np.sqrt(np.mean(rec["speed_err"][ok] ** 2))),
        heading_valid=float(heading.size / ok.sum()),
    )
    p95 = np.degrees(np.percentile(np.abs(heading), 95)) if heading.size else None
    out["heading_p95_deg"] = None if p95 is None else float(p95)
    return out


def summarize(drives: Iterable[schema.Drive], cfg: ml_collections.ConfigDict) -> dict:
    """Summary of a dataset given as an iterable of stacked drives (chunks).

    Returns:
      ``{"segments", "hours", "km", "environments": {name: stats}, "solution_types":
      {name: stats}, "all": stats}``; stats hold ``share_of_time`` (of epochs),
      ``availability``, and over available epochs ``position_rmse_m``, ``position_p95_m``,
      ``position_median_m``, their ``*_fix_time`` versions, ``reported_std_median_m``,
      ``median_error_over_std`` (fix-time error / reported std), ``speed_rmse_mps``,
      ``heading_valid`` and ``heading_p95_deg`` (None where there are no fixes).
    """
    parts, segments, seconds, metres = [], 0, 0.0, 0.0
    for drive in drives:
        parts.append(epoch_records(drive, cfg))
        segments += drive.truth.shape[0]
        dt = np.asarray(drive.frames.dt, np.float64)
        seconds += float(dt.sum())
        metres += float(np.sum(np.abs(np.asarray(drive.truth[..., 2], np.float64)) * dt))
    rec = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    total = rec["env"].size
    envs = {
        e.name.lower(): _stats(rec, rec["env"] == e, total)
        for e in Environment
        if e != Environment.UNKNOWN
    }
    types = {s.name.lower(): _stats(rec, rec["type"] == s, total) for s in SolutionType}
    return {
        "segments": segments,
        "hours": seconds / 3600.0,
        "km": metres / 1000.0,
        "environments": envs,
        "solution_types": {k: v for k, v in types.items() if v["epochs"]},
        "all": _stats(rec, np.ones(total, bool), total),
    }


def format_table(summary: dict) -> str:
    """Human-readable tables of a :func:`summarize` result."""
    head = (
        f"{'':16s} {'share':>6s} {'avail':>6s} {'rmse m':>8s} {'p95 m':>8s} {'med m':>7s} "
        f"{'rep.std m':>9s} {'rmse@fix':>8s} {'p95@fix':>8s} {'err/std':>7s} {'v rmse':>7s} "
        f"{'hdg ok':>6s} {'hdg p95':>7s}"
    )

    def row(name, s):
        if s["position_rmse_m"] is None:
            return f"{name:16s} {s['share_of_time']:6.1%} {s['availability']:6.1%}   (no fixes)"
        return (
            f"{name:16s} {s['share_of_time']:6.1%} {s['availability']:6.1%} "
            f"{s['position_rmse_m']:8.2f} {s['position_p95_m']:8.2f} "
            f"{s['position_median_m']:7.2f} {s['reported_std_median_m']:9.3f} "
            f"{s['position_rmse_fix_time_m']:8.2f} {s['position_p95_fix_time_m']:8.2f} "
            f"{s['median_error_over_std']:7.1f} {s['speed_rmse_mps']:7.2f} "
            f"{s['heading_valid']:6.1%} {s['heading_p95_deg'] or float('nan'):6.1f}d"
        )

    lines = [
        f"segments {summary['segments']}, {summary['hours']:.2f} h, {summary['km']:.1f} km",
        "",
        "per environment " + head[16:],
    ]
    lines += [row(k, v) for k, v in summary["environments"].items()]
    lines += [row("all", summary["all"]), "", "per solution    " + head[16:]]
    lines += [row(k, v) for k, v in summary["solution_types"].items()]
    return "\n".join(lines)
