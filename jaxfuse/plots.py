"""The report's figures (matplotlib, headless Agg backend), labelled with units.

Each function takes ``{method key: (estimates, drive)}`` as :mod:`jaxfuse.evaluate`
produces it, a ``{key: label}`` map, and the PNG path to write.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import itertools

import matplotlib.pyplot as plt
import numpy as np

from jaxfuse import metrics, schema

POSITION_BINS_M = (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, np.inf)
HEADING_BINS_RAD = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, np.inf)
ENVIRONMENT_COLOURS = {
    schema.Environment.OPEN_SKY: "#ffffff",
    schema.Environment.URBAN_CANYON: "#f4a582",
    schema.Environment.DENSE_CANOPY: "#a6dba0",
    schema.Environment.TUNNEL: "#737373",
    schema.Environment.OVERPASS: "#bababa",
    schema.Environment.REACQUISITION: "#92c5de",
}
METHOD_COLOURS = {"gnss": "#999999", "ekf_paper": "#6a3d9a", "ekf_tuned": "#1f78b4",
                  "agrobot": "#33a02c", "ours_5hz": "#e31a1c", "ours_2.5hz": "#fb9a99",
                  "ours_1hz": "#ff7f00"}


def _errors(estimates, drive) -> dict[str, np.ndarray]:
    estimate = metrics.frame_estimates(estimates.predicted, estimates.updated)
    return metrics.frame_errors(estimate, drive.truth)


def _bin_labels(bins, unit: str) -> list[str]:
    return [f"< {hi:g} {unit}" if lo == 0 else (f"> {lo:g} {unit}" if np.isinf(hi)
            else f"{lo:g}-{hi:g} {unit}") for lo, hi in itertools.pairwise(bins)]


def error_distribution(results: dict, labels: dict[str, str], path: Path,
                       no_heading: tuple[str, ...] = ()):
    """Stacked columns: the share of frames per error bin, per method (Fig. 6); the
    methods in ``no_heading`` estimate no heading and get no heading column."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    for ax, field, bins, unit in ((axes[0], "position", POSITION_BINS_M, "m"),
                                  (axes[1], "heading", HEADING_BINS_RAD, "rad")):
        keys = [k for k in results if not (field == "heading" and k in no_heading)]
        shares = []
        for k in keys:
            error = np.abs(_errors(*results[k])[field]).ravel()
            counts, _ = np.histogram(error, bins=np.asarray(bins))
            shares.append(counts / error.size * 100)
        shares = np.array(shares)
        bottom = np.zeros(len(keys))
        colours = plt.cm.RdYlGn_r(np.linspace(0.05, 0.95, len(bins) - 1))
        for j, label in enumerate(_bin_labels(bins, unit)):
            ax.bar(range(len(keys)), shares[:, j], bottom=bottom, color=colours[j], label=label)
            bottom += shares[:, j]
        ax.set_xticks(range(len(keys)), [labels[k] for k in keys], rotation=30, ha="right")
        ax.set_ylabel("share of frames (%)")
        ax.set_title(f"{field} error distribution ({unit})")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _frame_environment(drive) -> np.ndarray:
    r = schema.predictions_per_update(drive)
    return metrics.frame_environment(drive.environment, r)[0]


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    """(start, stop) of the longest run of True, or None."""
    if not mask.any():
        return None
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    starts, stops = edges[::2], edges[1::2]
    i = int(np.argmax(stops - starts))
    return int(starts[i]), int(stops[i])


def hard_stretches(results: dict, window_s: float = 30.0) -> list[tuple[str, int, int]]:
    """Frames (title, start, stop) of the trip's hardest stretches: the longest tunnel, the
    urban-canyon window where GNSS errs most, the sharpest ~180 degree turn (a U-turn) and
    the window with the most turning (a roundabout)."""
    estimates, drive = results["gnss"]
    truth = np.asarray(drive.truth[0], np.float64)
    dt = float(np.median(drive.frames.dt))
    window = int(window_s / dt)
    env = _frame_environment(drive)
    stretches = []
    tunnel = _longest_run(env == schema.Environment.TUNNEL)
    if tunnel:
        pad = int(10 / dt)
        stretches.append(("longest tunnel", max(tunnel[0] - pad, 0), tunnel[1] + pad))
    gnss_error = _errors(estimates, drive)["position"][0]
    canyon = np.where(env == schema.Environment.URBAN_CANYON, gnss_error, 0.0)
    if canyon.any():
        centre = int(np.argmax(np.convolve(canyon, np.ones(window), "same")))
        stretches.append(("urban canyon, worst GNSS", max(centre - window // 2, 0),
                          centre + window // 2))
    heading = np.unwrap(truth[:, 3])
    turn_window = int(15 / dt)
    if heading.size > 2 * window:
        net = np.abs(heading[turn_window:] - heading[:-turn_window])
        u_turn = int(np.argmin(np.abs(net - np.pi)))
        if net[u_turn] > 2.5:  # only a real reversal of direction is called a U-turn
            stretches.append(("U-turn", u_turn, u_turn + turn_window))
        turning = np.convolve(np.abs(np.diff(heading)), np.ones(window), "valid")
        if stretches and stretches[-1][0] == "U-turn":
            turning[max(u_turn - window, 0) : u_turn + turn_window] = 0
        most = int(np.argmax(turning))
        title = "roundabout (most turning in 30 s)" if turning[most] > 4.0 else (
            "most turning in 30 s")
        stretches.append((title, most, most + window))
    return stretches


def _plot_paths(ax, results, labels, start=0, stop=None):
    _, drive = results["gnss"]
    truth = np.asarray(drive.truth[0])[start:stop]
    if np.isfinite(truth[:, :2]).any():
        ax.plot(truth[:, 0], truth[:, 1], color="black", lw=2.2, label="truth", zorder=1)
    for key, (est, _) in results.items():
        path = metrics.frame_estimates(est.predicted, est.updated)[0][start:stop]
        if key == "gnss":
            z = np.asarray(drive.gnss.z[0])
            r = schema.predictions_per_update(drive)
            epochs = slice(start // r, None if stop is None else stop // r)
            ax.scatter(z[epochs, 0], z[epochs, 1], s=6, color=METHOD_COLOURS[key],
                       label="GNSS fixes", zorder=2)
        else:
            ax.plot(path[:, 0], path[:, 1], color=METHOD_COLOURS.get(key, "C0"), lw=1.2,
                    label=labels[key], zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")


def trajectories(results: dict, labels: dict[str, str], path: Path, title: str):
    """Every method's trajectory over the GNSS fixes (and the truth where there is one)."""
    fig, ax = plt.subplots(figsize=(10, 9))
    _plot_paths(ax, results, labels)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trip(results: dict, labels: dict[str, str], path: Path, title: str = "trip"):
    """The trip's trajectories with zoomed panels on its hardest stretches (Fig. 8)."""
    stretches = hard_stretches(results)
    fig = plt.figure(figsize=(16, 9))
    grid = fig.add_gridspec(2, max(len(stretches), 1), height_ratios=(1.6, 1))
    overview = fig.add_subplot(grid[0, :])
    _plot_paths(overview, results, labels)
    _, drive = results["gnss"]
    truth = np.asarray(drive.truth[0])
    for i, (name, start, stop) in enumerate(stretches):
        centre = truth[(start + stop) // 2]
        overview.annotate(str(i + 1), centre[:2], fontsize=12, fontweight="bold",
                          color="darkred")
        ax = fig.add_subplot(grid[1, i])
        _plot_paths(ax, results, labels, start, stop)
        t0 = start * float(np.median(drive.frames.dt))
        ax.set_title(f"{i + 1}: {name}\n(from t = {t0:.0f} s)", fontsize=9)
        span = truth[start:stop, :2]
        lo, hi = span.min(0), span.max(0)
        pad = max(float((hi - lo).max()) * 0.15, 10.0)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    overview.legend(loc="best", fontsize=8)
    overview.set_title(f"{title}: trajectories (numbers mark the zoomed stretches below)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_over_time(results: dict, labels: dict[str, str], path: Path, title: str = "trip"):
    """Position error over the trip per method, environments shaded."""
    _, drive = results["gnss"]
    dt = np.asarray(drive.frames.dt[0], np.float64)
    t = np.cumsum(dt)
    env = _frame_environment(drive)
    fig, ax = plt.subplots(figsize=(15, 4.5))
    changes = np.flatnonzero(np.diff(env)) + 1
    bounds = np.concatenate([[0], changes, [env.size]])
    seen = set()
    for lo, hi in itertools.pairwise(bounds):
        e = schema.Environment(int(env[lo]))
        if e == schema.Environment.OPEN_SKY:
            continue
        ax.axvspan(t[lo], t[hi - 1], color=ENVIRONMENT_COLOURS.get(e, "#dddddd"), alpha=0.6,
                   lw=0, label=None if e in seen else e.name.lower().replace("_", " "))
        seen.add(e)
    for key, (est, d) in results.items():
        error = _errors(est, d)["position"][0]
        ax.plot(t, np.maximum(error, 1e-3), color=METHOD_COLOURS.get(key, "C0"),
                lw=0.8, label=labels[key])
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m)")
    ax.set_title(f"{title}: position error over time (shaded: GNSS environment)")
    ax.legend(fontsize=8, ncol=4, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
