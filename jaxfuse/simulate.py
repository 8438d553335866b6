"""Generate a simulated dataset split, print its summary, plot one drive.

Usage::

  python -m jaxfuse.simulate --config configs/default.py --split test \
      [--out DIR] [--summary-json PATH] [--plot PATH]

``--config`` is a Python file defining ``get_config()`` (its ``.data`` field, or the
returned object itself if it has no ``.data``, is the data config) or one of the scale
names ``tiny``, ``default``, ``paper``. With ``--out`` the split is cached there (see
:func:`jaxfuse.sim.datasets.load_or_generate`) and ``summary.json`` and ``drive.png`` are
written beside it; without it the split is generated in chunks and only summarised. The
summary breaks the GNSS statistics down per environment, solution type and receiver
profile.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time

import ml_collections
import numpy as np

from jaxfuse import schema
from jaxfuse.schema import Environment
from jaxfuse.sim import config as sim_config
from jaxfuse.sim import datasets, summary

_CHUNK = 256  # segments generated at once when not caching


def load_data_config(spec: str) -> ml_collections.ConfigDict:
    """The data config named by a scale or found in a config file's ``get_config()``."""
    if spec in ("tiny", "default", "paper"):
        return sim_config.get_data_config(spec)
    module_spec = importlib.util.spec_from_file_location("_jaxfuse_config", spec)
    if module_spec is None or module_spec.loader is None:
        raise ValueError(f"--config: cannot load {spec!r}")
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    cfg = module.get_config()
    return cfg.data if "data" in cfg else cfg


def plot_drive(drive: schema.Drive, index: int, path: str, title: str) -> None:
    """Trajectory of one drive coloured by environment, with its GNSS fixes, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = np.asarray(drive.truth[index], np.float64)
    r = schema.predictions_per_update(drive)
    at_epoch = truth[r - 1 :: r]
    env = np.asarray(drive.environment[index])
    g = drive.gnss
    ok = np.asarray(g.available[index])
    fixes = np.asarray(g.z[index, :, :2], np.float64)[ok]
    fig, ax = plt.subplots(figsize=(9, 8))
    ax.plot(truth[:, 0], truth[:, 1], color="0.6", lw=0.8, zorder=1, label="truth")
    colours = plt.get_cmap("tab10")
    for e in Environment:
        sel = env == e
        if e != Environment.UNKNOWN and sel.any():
            ax.scatter(
                at_epoch[sel, 0],
                at_epoch[sel, 1],
                s=18,
                color=colours(int(e)),
                edgecolors="none",
                zorder=2,
                label=e.name.lower().replace("_", " "),
            )
    lo, hi = truth[:, :2].min(0), truth[:, :2].max(0)
    margin = max(10.0, 0.05 * float(np.max(hi - lo)))
    inside = np.all((fixes > lo - margin) & (fixes < hi + margin), axis=1)
    ax.scatter(
        fixes[inside, 0],
        fixes[inside, 1],
        s=2,
        marker=".",
        color="k",
        alpha=0.6,
        zorder=3,
        label=f"GNSS fixes ({int((~inside).sum())} off the plot)",
    )
    ax.set_xlim(lo[0] - margin, hi[0] + margin)
    ax.set_ylim(lo[1] - margin, hi[1] + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="config file or tiny/default/paper")
    parser.add_argument("--split", required=True, choices=sim_config.SPLITS)
    parser.add_argument("--out", help="cache the split here, with summary.json, drive.png")
    parser.add_argument("--summary-json", help="write the summary JSON here")
    parser.add_argument("--plot", help="write a PNG of one drive here")
    args = parser.parse_args(argv)
    cfg = load_data_config(args.config)
    start = time.perf_counter()
    if args.out:
        drive = datasets.load_or_generate(cfg, args.split, args.out)
        chunks = [drive]
    else:
        total = cfg[args.split].num_segments
        chunks = (
            datasets.generate_split(cfg, args.split, s, min(_CHUNK, total - s))
            for s in range(0, total, _CHUNK)
        )
    first: list[schema.Drive] = []
    receivers = datasets.segment_receivers(cfg, args.split)
    result = summary.summarize(_keep_first(chunks, first), cfg, receivers)
    elapsed = time.perf_counter() - start
    result["split"] = args.split
    result["generation_s"] = elapsed
    print(f"split {args.split} (scale {cfg.get('scale', '?')}, seed {cfg.seed}), {elapsed:.1f} s")
    print(summary.format_table(result))
    paths = [args.summary_json] + ([os.path.join(args.out, "summary.json")] if args.out else [])
    for path in filter(None, paths):
        with open(path, "w") as f:
            json.dump(result, f, indent=1)
    plots = [args.plot] + ([os.path.join(args.out, "drive.png")] if args.out else [])
    # The first chunk's longest drive shows the most road.
    shown = int(np.argmax(np.sum(np.abs(first[0].truth[..., 2]) * first[0].frames.dt, axis=1)))
    for path in filter(None, plots):
        plot_drive(first[0], shown, path, f"{args.split} segment {shown} (seed {cfg.seed})")
    return 0


def _keep_first(chunks, store: list):
    """Pass chunks through, keeping the first for the plot."""
    for chunk in chunks:
        if not store:
            store.append(chunk)
        yield chunk


if __name__ == "__main__":
    sys.exit(main())
