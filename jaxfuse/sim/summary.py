"""Dataset summary: driving totals, environment shares and GNSS error statistics.

Errors are horizontal: |z_xy - truth_xy| against the truth at the epoch's own step (what a
filter sees, latency included) and, as ``*_fix_time``, against the truth each epoch's
``latency`` earlier (the receiver's own error, which is what its reported std describes).
The reported std is the horizontal one, sqrt(std_x^2 + std_y^2), comparable to an RMS
error; receivers that report none (NaN) are left out of the std figures. Given each
segment's receiver profile, the statistics are also broken down per profile.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.schema import Environment, SolutionType


def _lagged(truth: np.ndarray, r: int, lag_steps) -> np.ndarray:
    """Truth ``[B, N, 4]`` interpolated ``lag_steps`` (scalar or ``[B, N]``) before each
    epoch's step."""
    idx = np.arange(r - 1, truth.shape[1], r)
    lag = np.broadcast_to(np.asarray(lag_steps, np.float64), (truth.shape[0], idx.size))
    whole = np.floor(lag).astype(int)
    frac = (lag - whole)[..., None]
    k0 = np.clip(idx - whole, 0, None)
    k1 = np.clip(k0 - 1, 0, None)

    def take(k):
        return np.take_along_axis(truth, k[..., None], axis=1)

    return (1.0 - frac) * take(k0) + frac * take(k1)


def epoch_records(
    drive: schema.Drive,
    cfg: ml_collections.ConfigDict,
    receivers: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Flat per-epoch records of a batch of drives (available or not); ``receivers``:
    optional profile name per segment, recorded per epoch as ``receiver``."""
    r = schema.predictions_per_update(drive)
    truth = np.asarray(drive.truth, np.float64)
    at_step = truth[:, r - 1 :: r]
    g = drive.gnss
    at_fix = _lagged(truth, r, np.asarray(g.latency, np.float64) * cfg.imu_rate_hz)
    z = np.asarray(g.z, np.float64)
    heading_err = np.mod(z[..., 3] - at_step[..., 3] + np.pi, 2 * np.pi) - np.pi
    out = {
        "env": np.asarray(drive.environment).ravel(),
        "type": np.asarray(g.solution_type).ravel(),
        "available": np.asarray(g.available).ravel(),
        "err": np.linalg.norm(z[..., :2] - at_step[..., :2], axis=-1).ravel(),
        "err_fix": np.linalg.norm(z[..., :2] - at_fix[..., :2], axis=-1).ravel(),
        "std": np.linalg.norm(np.asarray(g.std[..., :2], np.float64), axis=-1).ravel(),
        "speed_err": (z[..., 2] - at_step[..., 2]).ravel(),
        "heading_err": heading_err.ravel(),
    }
    if receivers is not None:
        names = np.asarray(receivers, dtype=str)
        out["receiver"] = np.repeat(names, g.available.shape[-1])
    return out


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
    reported = np.isfinite(std)
    speed_err = rec["speed_err"][ok]
    speed_err = speed_err[np.isfinite(speed_err)]
    out.update(
        position_rmse_m=float(np.sqrt(np.mean(err**2))),
        position_p95_m=float(np.percentile(err, 95)),
        position_median_m=float(np.median(err)),
        position_rmse_fix_time_m=float(np.sqrt(np.mean(err_fix**2))),
        position_p95_fix_time_m=float(np.percentile(err_fix, 95)),
        reported_std_median_m=float(np.median(std[reported])) if reported.any() else None,
        median_error_over_std=(
            float(np.median(err_fix[reported] / std[reported])) if reported.any() else None
        ),
        speed_rmse_mps=float(np.sqrt(np.mean(speed_err**2))) if speed_err.size else None,
        heading_valid=float(heading.size / ok.sum()),
    )
    p95 = np.degrees(np.percentile(np.abs(heading), 95)) if heading.size else None
    out["heading_p95_deg"] = None if p95 is None else float(p95)
    return out


def summarize(
    drives: Iterable[schema.Drive],
    cfg: ml_collections.ConfigDict,
    receivers: Sequence[str] | None = None,
) -> dict:
    """Summary of a dataset given as an iterable of stacked drives (chunks).

    Args:
      drives: the dataset's chunks, in segment order.
      cfg: the data config.
      receivers: optional profile name of every segment, in the same order
        (:func:`jaxfuse.sim.datasets.segment_receivers`): adds ``"receivers"``.

    Returns:
      ``{"segments", "hours", "km", "environments": {name: stats}, "solution_types":
      {name: stats}, "all": stats}`` (and ``"receivers": {name: stats}`` given
      ``receivers``); stats hold ``share_of_time`` (of epochs),
      ``availability``, and over available epochs ``position_rmse_m``, ``position_p95_m``,
      ``position_median_m``, their ``*_fix_time`` versions, ``reported_std_median_m``,
      ``median_error_over_std`` (fix-time error / reported std), ``speed_rmse_mps``,
      ``heading_valid`` and ``heading_p95_deg`` (None where there are no fixes or,
      for the std figures, no reported std).
    """
    parts, segments, seconds, metres = [], 0, 0.0, 0.0
    for drive in drives:
        count = drive.truth.shape[0]
        names = None if receivers is None else receivers[segments : segments + count]
        parts.append(epoch_records(drive, cfg, names))
        segments += count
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
    out = {
        "segments": segments,
        "hours": seconds / 3600.0,
        "km": metres / 1000.0,
        "environments": envs,
        "solution_types": {k: v for k, v in types.items() if v["epochs"]},
        "all": _stats(rec, np.ones(total, bool), total),
    }
    if "receiver" in rec:
        out["receivers"] = {
            str(name): _stats(rec, rec["receiver"] == name, total)
            for name in dict.fromkeys(np.asarray(receivers, dtype=str).tolist())
        }
    return out


def format_table(summary: dict) -> str:
    """Human-readable tables of a :func:`summarize` result."""
    head = (
        f"{'':16s} {'share':>6s} {'avail':>6s} {'rmse m':>8s} {'p95 m':>8s} {'med m':>7s} "
        f"{'rep.std m':>9s} {'rmse@fix':>8s} {'p95@fix':>8s} {'err/std':>7s} {'v rmse':>7s} "
        f"{'hdg ok':>6s} {'hdg p95':>7s}"
    )

    def num(value):
        return float("nan") if value is None else value

    def row(name, s):
        if s["position_rmse_m"] is None:
            return f"{name:16s} {s['share_of_time']:6.1%} {s['availability']:6.1%}   (no fixes)"
        return (
            f"{name:16s} {s['share_of_time']:6.1%} {s['availability']:6.1%} "
            f"{s['position_rmse_m']:8.2f} {s['position_p95_m']:8.2f} "
            f"{s['position_median_m']:7.2f} {num(s['reported_std_median_m']):9.3f} "
            f"{s['position_rmse_fix_time_m']:8.2f} {s['position_p95_fix_time_m']:8.2f} "
            f"{num(s['median_error_over_std']):7.1f} {num(s['speed_rmse_mps']):7.2f} "
            f"{s['heading_valid']:6.1%} {num(s['heading_p95_deg']):6.1f}d"
        )

    lines = [
        f"segments {summary['segments']}, {summary['hours']:.2f} h, {summary['km']:.1f} km",
        "",
        "per environment " + head[16:],
    ]
    lines += [row(k, v) for k, v in summary["environments"].items()]
    lines += [row("all", summary["all"]), "", "per solution    " + head[16:]]
    lines += [row(k, v) for k, v in summary["solution_types"].items()]
    if "receivers" in summary:
        lines += ["", "per receiver    " + head[16:]]
        lines += [row(k, v) for k, v in summary["receivers"].items()]
    return "\n".join(lines)
