"""Training on recorded drives: reading and caching logs, memory, and steps/s against the
simulator's at the same batch.

Usage: ``python benchmarks/log_training.py [--hours 2] [--batch_size 64] [--steps 30]
[--json PATH] [--config configs/default.py]``

Writes ``--hours`` of simulated 10-minute drives as open-format CSV logs into a temporary
folder (the stand-in for a user's logs; not timed as training), then measures:

* the first read of the logs, which parses, resamples, validates and caches them
  (:mod:`jaxfuse.io.segments`), and a second read, served memory-mapped from the cache;
* the process's resident memory after reading and after training, against the logs'
  size on disk: windows are cut from the memory-mapped drives one batch at a time, so
  memory does not grow with the hours of logs;
* training steps per second (gathering the batch, sharding it and the jitted train step)
  on log windows and on simulated segments of the same shapes, 5 s and 20 s stages.
"""

from __future__ import annotations

import resource
import shutil
import tempfile
import time
from pathlib import Path

import common
import jax

from jaxfuse import batching, cli, nets, training, training_data
from jaxfuse import filter as jf
from jaxfuse.sim import datasets

cli.uses(cli.CONFIG, cli.BATCH_SIZE, cli.STEPS, cli.JSON)

_DRIVE_S = 600.0


def _rss_mb() -> float:
    """Peak resident memory of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _steps_per_s(train_step, state, stage, batch_size: int, steps: int, mesh):
    """Steps per second over ``steps`` batches of ``stage`` after one warm-up step, and
    the train state after them (the step donates its input state)."""
    def batch(i):
        rows = batching.epoch_order(0, 0, i, len(stage))[:batch_size]
        return training.shard_batch(stage.take(rows), mesh)

    state, terms = train_step(state, batch(0))
    jax.block_until_ready(terms)
    start = time.perf_counter()
    for i in range(1, steps + 1):
        state, terms = train_step(state, batch(i))
    jax.block_until_ready(terms)
    return steps / (time.perf_counter() - start), state


def main(argv):
    """Run the measurements (see the module doc) and print a table."""
    del argv
    config = cli.config_or("default")
    batch_size = cli.value_or(cli.BATCH_SIZE, config.train.batch_size)
    steps = cli.value_or(cli.STEPS, 30)
    drives = max(1, round(common.HOURS.value * 3600.0 / _DRIVE_S))
    root = Path(tempfile.mkdtemp(prefix="jaxfuse-logs-"))
    try:
        logs_cfg = datasets.drives_config(config.data, "spp_sbas", drives, _DRIVE_S,
                                          config.data.seed + 1)
        datasets.write_logs(logs_cfg, root / "logs")
        on_disk = sum(f.stat().st_size for f in (root / "logs").rglob("*") if f.is_file())
        config.logs.train, config.logs.sim_share = (str(root / "logs"),), 0.0
        rss_before = _rss_mb()
        start = time.perf_counter()
        logs = training_data.load(config, root / "cache")
        first_read = time.perf_counter() - start
        start = time.perf_counter()
        logs = training_data.load(config, root / "cache")
        cached_read = time.perf_counter() - start
        rss_read = _rss_mb()
        cache = sum(f.stat().st_size for f in (root / "cache").rglob("*") if f.is_file())

        model = nets.make_model(config.model)
        optimizer = training.make_optimizer(config.train, 10_000)
        params = jf.init_params(model, jax.random.key(0))
        state = training.init_state(params, optimizer)
        mesh = training.data_mesh()
        state = training.replicate(state, mesh)
        train_step = training.make_train_step(model, optimizer, config.loss, config.seed,
                                              config.augment, config.train.average_decay)
        rows = []
        for stage, split in enumerate(("train_short", "train_long")):
            simulated = training_data.ArraySegments(
                datasets.generate_split(config.data, split, 0, 2 * batch_size))
            rate_sim, state = _steps_per_s(train_step, state, simulated, batch_size, steps,
                                           mesh)
            rate_logs, state = _steps_per_s(train_step, state, logs.stages[stage], batch_size,
                                            steps, mesh)
            rows.append({"stage": split, "segments_from_logs": len(logs.stages[stage]),
                         "simulated_steps_per_s": rate_sim, "logs_steps_per_s": rate_logs,
                         "logs_over_simulated": rate_logs / rate_sim})
        rss_trained = _rss_mb()
    finally:
        shutil.rmtree(root, ignore_errors=True)
    result = {
        "hours": drives * _DRIVE_S / 3600.0, "drives": drives, "batch_size": batch_size,
        "logs_on_disk_mb": on_disk / 1e6, "cache_on_disk_mb": cache / 1e6,
        "first_read_s": first_read, "cached_read_s": cached_read,
        "peak_rss_before_reading_mb": rss_before, "peak_rss_after_reading_mb": rss_read,
        "peak_rss_after_training_mb": rss_trained, "stages": rows,
    }
    print(f"{result['hours']:.1f} h of logs ({drives} drives, {on_disk / 1e6:.0f} MB of CSV, "
          f"{cache / 1e6:.0f} MB cached): first read {first_read:.1f} s, cached "
          f"{cached_read:.2f} s")
    print(f"peak RSS: {rss_before:.0f} MB before reading, {rss_read:.0f} MB after, "
          f"{rss_trained:.0f} MB after training")
    print("| stage | log segments | simulated steps/s | logs steps/s | logs / simulated |")
    print("|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['stage']} | {row['segments_from_logs']} | "
              f"{row['simulated_steps_per_s']:.2f} | {row['logs_steps_per_s']:.2f} | "
              f"{row['logs_over_simulated']:.2f} |")
    common.write_json(cli.JSON.value, {**common.environment(), **result})


if __name__ == "__main__":
    cli.run(main, huge_pages=True)
