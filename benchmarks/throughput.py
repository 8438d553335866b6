"""Training throughput: the jitted jaxfuse train step against the PyTorch reference's.

    python benchmarks/throughput.py [--config configs/paper.py] [--batches 64,256,1024]
        [--quick] [--json PATH] [--torch_threads N] [--data_parallel N]

One training step (forward over a batch of 5 s segments with dropout on, the loss,
backward, clipping and AdamW) at each batch size, for:

* jaxfuse on one device: ``training.make_train_step`` with the state replicated and the
  batch sharded over a 1-device ``data`` mesh, as ``training.train`` does;
* jaxfuse data parallel over N devices: every local device when there are several (GPUs,
  or host devices forced by the caller); on a CPU with one device, this script runs
  itself again in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
  (it must be set before jax is imported) and merges that run's rows;
* the PyTorch reference (the ``benchmarks/torch_reference`` package, on CUDA when torch
  sees a GPU), when torch is importable.

Neither side randomises the receiver's reports (``jaxfuse.augment``, which
``training.train`` applies before each step): the jaxfuse step is built with
``augment_config=None``, as the reference's step has no augmentation.

Segments are simulated train_short segments (``jaxfuse.sim.datasets.generate_split``, the
data the trainer loads); a batch is a random draw of rows from a pool of them, gathered and
placed on the mesh as ``training.train`` does per step. The simulator's own rate
(segments/s of ``generate_split``) is reported beside the training rates, and so is the
rate of that per-step gather (at the largest batch, one device).

Figures: segments/s and frames/s (frames = segments x prediction steps per segment, 500
at 100 Hz for 5 s) from the median step time over ``--repeats`` steps after one warm-up
step; the compile time (``lower().compile()`` of the jitted step) is reported apart.
Untrained weights, the same on both sides: the time does not depend on them.

torch's threads synchronise at every operation, so on cores shared with other work its
step can slow down many-fold: time on idle cores, or compare ``--torch_threads 1``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import common
import jax
import numpy as np
from absl import flags

from jaxfuse import cli, nets, schema, training
from jaxfuse import filter as jf
from jaxfuse.sim import datasets

TORCH_AVAILABLE = common.torch_available()
SCHEDULE_STEPS = 1000  # length of the learning-rate schedule (the rate does not change time)

_BATCHES = flags.DEFINE_list("batches", None,
                             "batch sizes (default 64,256,1024; 64 with --quick)")
_POOL = flags.DEFINE_integer(
    "pool", None, "simulated segments batches are drawn from (default 256; 64 with --quick)")
_DATA_PARALLEL = flags.DEFINE_integer(
    "data_parallel", 2, "forced host devices for the data-parallel rows on a CPU (0: none)")
_DEVICES = flags.DEFINE_integer(
    "throughput_devices", None, "internal: only jaxfuse over this many devices (the "
    "data-parallel subprocess)")
cli.uses(cli.CONFIG, cli.REPEATS, cli.QUICK, cli.JSON, cli.TORCH_THREADS)


def simulate_pool(config, size: int) -> tuple[schema.Drive, float]:
    """``size`` train_short segments (numpy, ``[size, ...]``) and the simulator's rate in
    segments per second (after a small warm-up call, so imports and caches are not timed)."""
    datasets.generate_split(config.data, "train_short", 0, min(size, 4))
    pool, seconds = common.timed_once(
        lambda: datasets.generate_split(config.data, "train_short", 0, size), wait=_no_wait)
    return pool, size / seconds


def _no_wait(_):
    """numpy results are ready when returned."""


def batch_rows(pool_size: int, batch: int, seed: int = 0) -> np.ndarray:
    """Random pool rows for a batch (with replacement where the batch outgrows the pool)."""
    return np.random.default_rng(seed).integers(0, pool_size, batch)


def _row(impl: str, batch: int, devices: int, step_s: np.ndarray, frames: int, compile_s):
    median = float(np.median(step_s))
    return {
        "impl": impl,
        "batch": batch,
        "devices": devices,
        "segments_per_s": batch / median,
        "frames_per_s": batch * frames / median,
        "step_s_median": median,
        "step_s_min": float(np.min(step_s)),
        "compile_s": compile_s,
    }


def bench_jaxfuse(config, pool, batches, repeats: int, devices) -> list[dict]:
    """jaxfuse train-step rows over a ``data`` mesh of ``devices``; each row also gives the
    rate (segments/s) of gathering its batch from the pool and placing it on the mesh."""
    model = nets.make_model(config.model)
    mesh = training.data_mesh(devices)
    optimizer = training.make_optimizer(config.train, SCHEDULE_STEPS)
    frames = pool.truth.shape[1]
    size = pool.truth.shape[0]
    rows = []
    for batch in batches:
        if batch % mesh.size:
            print(f"  jaxfuse: batch {batch} skipped, not a multiple of {mesh.size} devices")
            continue
        # Fresh parameters each time: the step donates its state, and replicating onto a
        # single device keeps the same buffers, so a reused tree would be deleted.
        params = jf.init_params(model, jax.random.key(config.seed))
        state = training.init_state(params, optimizer)
        state = training.replicate(state, mesh)
        picked = batch_rows(size, batch)
        data, gather_s = common.timed_once(
            lambda p=picked: training.shard_batch(jax.tree.map(lambda a: a[p], pool), mesh))

        # No augmentation: the torch reference's step has none (see the module docstring).
        train_step = training.make_train_step(model, optimizer, config.loss, config.seed,
                                              augment_config=None,
                                              average_decay=config.train.average_decay)
        compiled, compile_s = common.timed_once(
            lambda s=state, d=data, f=train_step: f.lower(s, d).compile(), wait=_no_wait)
        state, terms = compiled(state, data)  # warm-up
        jax.block_until_ready((state, terms))

        times = np.empty(repeats)
        for i in range(repeats):  # the step donates its state: each call takes the last's
            (state, terms), times[i] = common.timed_once(
                lambda s=state, f=compiled, d=data: f(s, d))
        row = _row("jaxfuse", batch, mesh.size, times, frames, compile_s)
        row["gather_segments_per_s"] = batch / gather_s
        rows.append(row)
        print(f"  jaxfuse devices={mesh.size} batch={batch}: {np.median(times):.3f} s/step, "
              f"compile {compile_s:.1f} s")
    return rows


def bench_torch(config, pool, batches, repeats: int, device) -> list[dict]:
    """PyTorch reference train-step rows (one device)."""
    import torch_reference as tr

    model = nets.make_model(config.model)
    frames = pool.truth.shape[1]
    rows = []
    for batch in batches:
        tm = tr.from_jaxfuse(model, jf.init_params(model, jax.random.key(config.seed)), device)
        train_step = tr.make_train_step(tm, config.train, config.loss, SCHEDULE_STEPS)
        picked = batch_rows(pool.truth.shape[0], batch)
        data = tr.to_torch(jax.tree.map(lambda a, p=picked: a[p], pool), device)

        def wait(_):
            tr.synchronize(device)

        # Warm-up: allocator and kernel selection.
        _, warmup_s = common.timed_once(lambda s=train_step, d=data: s(d), wait)
        times = common.timed(lambda s=train_step, d=data: s(d), repeats, wait)
        row = _row("torch", batch, 1, times, frames, None)
        row["warmup_step_s"] = warmup_s
        rows.append(row)
        print(f"  torch batch={batch}: {np.median(times):.3f} s/step")
    return rows


def data_parallel_subprocess(batches, repeats: int, pool: int, count: int):
    """This script again with ``count`` forced host devices; its rows and environment."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}".strip()
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rows.json"
        command = [sys.executable, __file__, *cli.config_args(), f"--repeats={repeats}",
                   f"--pool={pool}", f"--json={out}", f"--throughput_devices={count}",
                   f"--batches={','.join(map(str, batches))}"]
        subprocess.run(command, env=env, check=True)
        result = json.loads(out.read_text())
    return result["results"], {"data_parallel_xla_flags": env["XLA_FLAGS"]}


def main(argv):
    """Time the train steps (see the module doc) and print the table."""
    del argv
    quick = cli.QUICK.value
    batches = [int(b) for b in _BATCHES.value] if _BATCHES.value else (
        [64] if quick else [64, 256, 1024])
    repeats = cli.value_or(cli.REPEATS, 2 if quick else 3)
    pool_size = cli.value_or(_POOL, 64 if quick else 256)
    config = cli.config_or("paper")
    pool, data_rate = simulate_pool(config, pool_size)

    if _DEVICES.value is not None:  # the data-parallel subprocess
        if jax.device_count() < _DEVICES.value:
            raise SystemExit(f"--throughput_devices {_DEVICES.value}: only "
                             f"{jax.device_count()} devices")
        rows = bench_jaxfuse(config, pool, batches, repeats, jax.devices()[: _DEVICES.value])
        common.write_json(cli.JSON.value, {"results": rows}, indent=None)
        return

    torch_device = None
    if TORCH_AVAILABLE:
        import torch
        import torch_reference as tr

        torch.set_num_threads(cli.value_or(cli.TORCH_THREADS, os.cpu_count()))
        torch_device = tr.default_device()
    env = common.environment(torch_device)
    print(json.dumps(env))
    print(f"simulator: {data_rate:.1f} segments/s ({pool_size} train_short segments)")

    print("jaxfuse, one device:")
    rows = bench_jaxfuse(config, pool, batches, repeats, jax.devices()[:1])
    gather_rate = max(rows, key=lambda r: r["batch"])["gather_segments_per_s"]
    if jax.device_count() > 1:
        print(f"jaxfuse, data parallel over {jax.device_count()} devices:")
        rows += bench_jaxfuse(config, pool, batches, repeats, jax.devices())
    elif jax.default_backend() == "cpu" and _DATA_PARALLEL.value > 1:
        print(f"jaxfuse, data parallel over {_DATA_PARALLEL.value} forced host devices "
              f"(subprocess):")
        parallel_rows, extra = data_parallel_subprocess(batches, repeats, pool_size,
                                                        _DATA_PARALLEL.value)
        rows += parallel_rows
        env |= extra
    else:
        print("jaxfuse, data parallel: skipped (one device)")
    if TORCH_AVAILABLE:
        print(f"torch, {torch_device}, {torch.get_num_threads()} threads:")
        rows += bench_torch(config, pool, batches, repeats, torch_device)
    else:
        print("torch: not installed, rows skipped (pip install -e '.[torch]')")

    frames = pool.truth.shape[1]
    print(f"\nsimulator {data_rate:.1f} segments/s ({data_rate * frames:,.0f} frames/s); "
          f"per-step batch gather {gather_rate:,.0f} segments/s")
    print(f"{'impl':<8} {'devices':>7} {'batch':>6} {'segments/s':>11} {'frames/s':>11} "
          f"{'s/step':>8} {'compile s':>10}")
    for row in rows:
        compile_s = "" if row["compile_s"] is None else f"{row['compile_s']:.1f}"
        print(f"{row['impl']:<8} {row['devices']:>7} {row['batch']:>6} "
              f"{row['segments_per_s']:>11.1f} {row['frames_per_s']:>11,.0f} "
              f"{row['step_s_median']:>8.3f} {compile_s:>10}")
    jax_single = {r["batch"]: r for r in rows if r["impl"] == "jaxfuse" and r["devices"] == 1}
    ratios = {str(r["batch"]): jax_single[r["batch"]]["step_s_median"] / r["step_s_median"]
              for r in rows if r["impl"] == "torch" and r["batch"] in jax_single}
    for batch, ratio in ratios.items():
        print(f"torch : jaxfuse (one device) segments/s at batch {batch}: {ratio:.2f}")
    common.write_json(cli.JSON.value, {
        **env, "results": rows, "data_segments_per_s": data_rate,
        "data_gather_segments_per_s": gather_rate, "frames_per_segment": frames,
        "torch_to_jaxfuse_segments_per_s": ratios})


if __name__ == "__main__":
    cli.run(main, huge_pages=True)
