"""Simulator throughput: segments per second, and the time for the paper's training set.

Usage: ``python benchmarks/simulate_speed.py [--segments 400] [--json PATH]``

Times ``generate_split`` on the default config for 5 s train-short segments (which simulate
16 candidate windows per 4 kept, so they are the expensive kind) and 20 s train-long
segments, single-threaded numpy, and extrapolates to the paper-scale counts (10,719 short +
18,869 long, about 120 h of driving).
"""

from __future__ import annotations

import argparse
import time

import common

from jaxfuse.sim import config, datasets


def _rate(cfg, split: str, count: int, repeats: int) -> tuple[float, int]:
    """Best-of-``repeats`` segments per second, and steps per segment."""
    datasets.generate_split(cfg, split, 0, min(count, 8))  # warm caches and imports
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        drive = datasets.generate_split(cfg, split, r * count, count)
        best = min(best, time.perf_counter() - start)
    return count / best, drive.truth.shape[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--segments", type=int, default=400, help="segments per timing")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    cfg = config.get_data_config("default")
    short_rate, short_steps = _rate(cfg, "train_short", args.segments, args.repeats)
    long_rate, long_steps = _rate(cfg, "train_long", args.segments // 4, args.repeats)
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
    common.write_json(args.json, {**common.environment(), **result})


if __name__ == "__main__":
    main()
