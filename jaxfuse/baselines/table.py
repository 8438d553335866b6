"""The baselines' Table II on the simulator's test set.

``python -m jaxfuse.baselines.table --config configs/default.py [--ekf-params PATH]
[--agrobot DIR]``

Prints position, speed and heading RMSE over all frames of all test segments (see
:mod:`jaxfuse.metrics`) for GNSS, EKF (paper), EKF (tuned) and Agrobot, then the other
metrics and the position RMSE per environment. A row whose parameters were not given
(``--ekf-params``, ``--agrobot``) is left out and said so.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from jaxfuse import metrics, schema
from jaxfuse.baselines import Method, agrobot, ekf, gnss, load_split, run_method


def _cell(value: float | None) -> str:
    return "---" if value is None else f"{value:.4f}"


def evaluate(methods: Sequence[Method], drive: schema.Drive) -> dict[str, metrics.Metrics]:
    """:func:`jaxfuse.metrics.compute_metrics` of each method on ``drive``."""
    return {
        m.name: metrics.compute_metrics(run_method(m, drive), drive, m.has_heading)
        for m in methods
    }


def format_table(results: dict[str, metrics.Metrics]) -> str:
    """Markdown tables: the RMSE columns of Table II, then the other statistics and the
    position RMSE per environment."""
    lines = [
        "| Method | Position (m) | Speed (m/s) | Heading (rad) |",
        "|---|---|---|---|",
    ]
    for name, m in results.items():
        lines.append(
            f"| {name} | {_cell(m.position_rmse)} | {_cell(m.speed_rmse)} "
            f"| {_cell(m.heading_rmse)} |"
        )
    lines += [
        "",
        "| Method | median (m) | p95 (m) | max (m) | longitudinal (m) | lateral (m) |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in results.items():
        cells = (m.position_median, m.position_p95, m.position_max, m.longitudinal_rmse,
                 m.lateral_rmse)
        lines.append(f"| {name} | " + " | ".join(_cell(c) for c in cells) + " |")
    environments = list(next(iter(results.values())).per_environment)
    lines += [
        "",
        "| Position RMSE (m) | " + " | ".join(environments) + " |",
        "|---" * (len(environments) + 1) + "|",
    ]
    for name, m in results.items():
        cells = [m.per_environment[e].position_rmse for e in environments]
        lines.append(f"| {name} | " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv):
    """Evaluate the baselines on the test split and print the tables."""
    del argv
    start = time.time()
    drive = load_split(FLAGS.config.data, FLAGS.split, FLAGS.cache_dir, FLAGS.segments)
    methods = [gnss.method(), ekf.paper_method()]
    ekf_params = FLAGS["ekf-params"].value
    if ekf_params:
        methods.append(ekf.tuned_method(ekf.load_params(ekf_params)))
    else:
        print("EKF (tuned): no --ekf-params given, row left out")
    if FLAGS.agrobot:
        methods.append(agrobot.method(agrobot.load(FLAGS.agrobot)))
    else:
        print("Agrobot: no --agrobot given, row left out")
    results = evaluate(methods, drive)
    num_segments, num_steps = drive.truth.shape[:2]
    print(f"\n{FLAGS.split}: {num_segments} segments x {num_steps} frames "
          f"({FLAGS.config.data.scale} data), {time.time() - start:.0f} s\n")
    print(format_table(results))


if __name__ == "__main__":
    from absl import app, flags
    from ml_collections import config_flags

    FLAGS = flags.FLAGS
    config_flags.DEFINE_config_file("config", None, "configs/default.py", lock_config=True)
    flags.DEFINE_string("ekf-params", None, "tuned EKF params JSON (from fit_ekf)")
    flags.DEFINE_string("agrobot", None, "Agrobot directory (from agrobot training)")
    flags.DEFINE_string("split", "test", "split to evaluate")
    flags.DEFINE_string("cache_dir", "data_cache", "dataset cache")
    flags.DEFINE_integer("segments", None, "first segments only (None: all)")
    flags.mark_flags_as_required(["config"])
    app.run(main)
