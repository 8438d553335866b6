"""Generate a simulated dataset split, print its summary, plot one drive.

Usage::

  python -m jaxfuse.simulate --split test [--config configs/default.py] \
      [--out DIR] [--summary_json PATH] [--plot PATH]
  python -m jaxfuse.simulate --write_logs DIR --receiver l1l5_module --drives 20 \
      --duration_s 600 [--seed 2026] [--config configs/default.py]

``--config`` is a config file defining ``get_config()``: its ``.data`` field, or the
returned object itself if it has no ``.data``, is the data config (default: the packaged
``configs/default.py``). With ``--out`` the split is cached there (see
:func:`jaxfuse.sim.datasets.load_or_generate`) and ``summary.json`` and ``drive.png`` are
written beside it; without it the split is generated in chunks and only summarised. The
summary breaks the GNSS statistics down per environment, solution type and receiver
profile.

``--write_logs`` writes whole simulated drives of one receiver profile, truth included, as
open-format logs ``DIR/drive_NNN`` (:func:`jaxfuse.sim.datasets.write_logs`): data to try
``train.py --logs`` on, for example of the receiver that training holds out. ``--seed``
(default 1 + the config's) keeps them apart from the simulator's own splits.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
from absl import flags

from jaxfuse import cli, schema
from jaxfuse.schema import Environment
from jaxfuse.sim import datasets, summary

_SUMMARY_JSON = flags.DEFINE_string("summary_json", None, "write the summary JSON here")
_PLOT = flags.DEFINE_string("plot", None, "write a PNG of one drive here")
_WRITE_LOGS = flags.DEFINE_string("write_logs", None, "write simulated drives as open-format "
                                  "logs into this folder instead of a split")
_RECEIVER = flags.DEFINE_string("receiver", None, "the receiver profile of --write_logs")
_DURATION_S = flags.DEFINE_float("duration_s", 600.0, "length of each drive --write_logs "
                                 "writes, s")
cli.uses(cli.CONFIG, cli.SPLIT, cli.OUT, cli.SEED, cli.DRIVES)

_CHUNK = 256  # segments generated at once when not caching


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


def main(argv):
    """Generate (or load) ``--split``, print and write its summary, plot one drive."""
    del argv
    config = cli.config_or("default")
    cfg = config.data if "data" in config else config
    if _WRITE_LOGS.value:
        cli.require(_RECEIVER)
        logs_cfg = datasets.drives_config(cfg, _RECEIVER.value, cli.value_or(cli.DRIVES, 10),
                                          _DURATION_S.value, cli.value_or(cli.SEED, cfg.seed + 1))
        folders = datasets.write_logs(logs_cfg, _WRITE_LOGS.value)
        print(f"wrote {len(folders)} drives of {_RECEIVER.value} into {_WRITE_LOGS.value}")
        return
    cli.require(cli.SPLIT)
    split, out = cli.SPLIT.value, cli.OUT.value
    start = time.perf_counter()
    if out:
        drive = datasets.load_or_generate(cfg, split, out)
        chunks = [drive]
    else:
        total = cfg[split].num_segments
        chunks = (
            datasets.generate_split(cfg, split, s, min(_CHUNK, total - s))
            for s in range(0, total, _CHUNK)
        )
    first: list[schema.Drive] = []
    receivers = datasets.segment_receivers(cfg, split)
    result = summary.summarize(_keep_first(chunks, first), cfg, receivers)
    elapsed = time.perf_counter() - start
    result["split"] = split
    result["generation_s"] = elapsed
    print(f"split {split} (scale {cfg.get('scale', '?')}, seed {cfg.seed}), {elapsed:.1f} s")
    print(summary.format_table(result))
    paths = [_SUMMARY_JSON.value] + ([os.path.join(out, "summary.json")] if out else [])
    for path in filter(None, paths):
        with open(path, "w") as f:
            json.dump(result, f, indent=1)
    plots = [_PLOT.value] + ([os.path.join(out, "drive.png")] if out else [])
    # The first chunk's longest drive shows the most road.
    shown = int(np.argmax(np.sum(np.abs(first[0].truth[..., 2]) * first[0].frames.dt, axis=1)))
    for path in filter(None, plots):
        plot_drive(first[0], shown, path, f"{split} segment {shown} (seed {cfg.seed})")


def _keep_first(chunks, store: list):
    """Pass chunks through, keeping the first for the plot."""
    for chunk in chunks:
        if not store:
            store.append(chunk)
        yield chunk


if __name__ == "__main__":
    cli.run(main)
