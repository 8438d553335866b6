"""Simulator throughput: segments per second, and the time for the paper's training set.

Usage: ``python benchmarks/simulate_speed.py [--segments 400] [--repeats 2] [--json PATH]``

Times ``generate_split`` on the default config for 5 s train-short segments (which simulate
16 candidate windows per 4 kept, so they are the expensive kind) and 20 s train-long
segments, single-threaded numpy, and extrapolates to the paper-scale counts (10,719 short +
18,869 long, about 120 h of driving).
"""

from __future__ import annotations

import time

import common

from jaxfuse import cli
from jaxfuse.sim import config, datasets

cli.uses(cli.SEGMENTS, cli.REPEATS, cli.JSON)


def _rate(cfg, split: str, count: int, repeats: int) -> tuple[float, int]:
    """Best-of-``repeats`` segments per second, and steps per segment."""
    datasets.generate_split(cfg, split, 0, min(count, 8))  # warm caches and imports
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        drive = datasets.generate_split(cfg, split, r * count, count)
        best = min(best, time.perf_counter() - start)
    return count / best, drive.truth.shape[1]


def main(argv) -> None:
    """Time the simulator; ``--segments`` (default 400) short and a quarter as many long
    segments per timing, best of ``--repeats`` (default 2)."""
    del argv
    segments, repeats = cli.value_or(cli.SEGMENTS, 400), cli.value_or(cli.REPEATS, 2)
    cfg = config.get_data_config("default")
    short_rate, short_steps = _rate(cfg, "train_short", segments, repeats)
    long_rate, long_steps = _rate(cfg, "train_long", segments // 4, repeats)
    paper = config.get_data_config("paper")
    paper_s = (
        paper.train_short.num_segments / short_rate + paper.train_long.num_segments / long_rate
    )
    hours = (
        paper.train_short.num_segments * paper.train_short.duration_s
        + paper.train_long.num_segments * paper.train_long.duration_s
    ) / 3600.0
    result = {
        "short_segments_per_s": short_rate,
        "short_steps_per_s": short_rate * short_steps,
        "long_segments_per_s": long_rate,
        "long_steps_per_s": long_rate * long_steps,
        "paper_train_hours": hours,
        "paper_train_generation_s": paper_s,
    }
    print(
        f"5 s segments (train_short): {short_rate:8.1f} segments/s, "
        f"{short_rate * short_steps:,.0f} steps/s"
    )
    print(
        f"20 s segments (train_long): {long_rate:8.1f} segments/s, "
        f"{long_rate * long_steps:,.0f} steps/s"
    )
    print(f"paper-scale training set ({hours:.0f} h of driving): ~{paper_s / 60:.1f} min")
    common.write_json(cli.JSON.value, {**common.environment(), **result})


if __name__ == "__main__":
    cli.run(main)
