"""Per-cycle latency of the filters (R predictions + 1 update), as an online localizer runs.

    python benchmarks/latency.py [--config configs/paper.py] [--json PATH] [--quick]

* streaming: one jitted call per cycle (a run over one cycle) from the host, each result
  ready (``block_until_ready``) before the next call; batch 1.
* scan: one jitted ``run`` over many cycles, time per cycle; batch 1.
* batched: cycles per second for 1, 64 and 1024 vehicles at once (``vmap`` of the scan).

Compile time is reported apart from the timed calls; figures are medians and 90th
percentiles over repetitions. Model widths default to the paper's (``configs/paper.py``).
Methods: the learned filter, both EKFs and Agrobot, each behind the baselines' ``Method``
interface (untrained weights: the timing does not depend on them).

When torch is importable, ``torch_ours`` rows time the PyTorch reference of the learned
filter (``benchmarks/torch_reference.py``, eager, on CUDA when torch sees a GPU) at the
same R: streaming (its ``step`` once per cycle, batch 1) and scan (its ``run`` over the
cycles in a Python loop, per cycle); "compile s" is 0 for them and the first call's time
is ``first_call_s``. Before timing, the reference's equality check against jaxfuse is
printed, and after the table the torch_ours : ours ratio of median times per R; the JSON
holds both (``torch_equality``, ``torch_ours_to_ours``) and torch's version and threads.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxfuse import evaluate, nets, schema
from jaxfuse import filter as jf
from jaxfuse.baselines import agrobot, ekf

TORCH_AVAILABLE = importlib.util.find_spec("torch") is not None


def load_config(path: str):
    spec = importlib.util.spec_from_file_location("config_module", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_model_config() if hasattr(module, "get_model_config") else (
        module.get_config().model
    )


def synthetic_cycles(num_cycles: int, r: int, batch: int | None = None, seed: int = 0):
    """Plausible inputs of the right shapes, within the validation's physical limits
    (values do not change the timing)."""
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    imu = rng.normal(0, 0.1, (*lead, num_cycles, r, schema.IMU_DIM)).astype(np.float32)
    chassis = rng.normal(0, 1, (*lead, num_cycles, r, schema.CHASSIS_DIM)).astype(np.float32)
    chassis[..., : schema.CHASSIS_STEERING] += 10.0  # speed and wheel speeds, m/s
    chassis[..., schema.CHASSIS_STATIONARY] = 0.0
    chassis[..., schema.CHASSIS_YAW_RATE] = imu[..., schema.IMU_GZ]
    dt = np.full((*lead, num_cycles, r), 0.01, np.float32)
    gnss = schema.GnssEpochs(
        z=rng.normal(0, 1, (*lead, num_cycles, 4)).astype(np.float32),
        std=np.ones((*lead, num_cycles, 4), np.float32),
        num_satellites=np.full((*lead, num_cycles), 15.0, np.float32),
        dop=np.ones((*lead, num_cycles), np.float32),
        solution_type=np.full((*lead, num_cycles), 4, np.int32),
        available=np.ones((*lead, num_cycles), bool),
        latency=np.full((*lead, num_cycles), 0.08, np.float32),
    )
    return schema.Cycles(schema.SensorFrames(imu, chassis, dt), gnss)


def _timed(fn, repeats: int) -> np.ndarray:
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times[i] = time.perf_counter() - start
    return times


def _row(method, mode, r, batch, per_cycle_s, compile_s):
    return {
        "method": method,
        "mode": mode,
        "R": r,
        "batch": batch,
        "ms_per_cycle_median": float(np.median(per_cycle_s) * 1e3),
        "ms_per_cycle_p90": float(np.percentile(per_cycle_s, 90) * 1e3),
        "compile_s": compile_s,
    }


def bench_method(name: str, method, r: int, num_cycles: int, repeats: int, batches):
    """Streaming (one jitted single-cycle call per cycle, each result ready before the
    next), scan (one call over ``num_cycles``) and batched (vmap) rows of one method."""
    rows = []
    cycles = jax.tree.map(jnp.asarray, synthetic_cycles(num_cycles, r))
    carry = method.init_carry(method.params, jnp.zeros(4))
    run = jax.jit(lambda c, x: method.run(method.params, c, x))

    one = jax.tree.map(lambda a: a[:1], cycles)
    start = time.perf_counter()
    jax.block_until_ready(run(carry, one))
    compile_s = time.perf_counter() - start

    def streaming():
        c = carry
        for _ in range(num_cycles):
            c, out = run(c, one)
            out.updated.block_until_ready()
        return c

    per_cycle = _timed(streaming, repeats) / num_cycles
    rows.append(_row(name, "streaming", r, 1, per_cycle, compile_s))

    start = time.perf_counter()
    jax.block_until_ready(run(carry, cycles))
    compile_s = time.perf_counter() - start
    per_cycle = _timed(lambda: run(carry, cycles), repeats) / num_cycles
    rows.append(_row(name, "scan", r, 1, per_cycle, compile_s))

    for batch in batches:
        batched = jax.tree.map(jnp.asarray, synthetic_cycles(num_cycles, r, batch))
        carries = jax.vmap(lambda s: method.init_carry(method.params, s))(jnp.zeros((batch, 4)))
        vrun = jax.jit(jax.vmap(lambda c, x: method.run(method.params, c, x)))
        start = time.perf_counter()
        jax.block_until_ready(vrun(carries, batched))
        compile_s = time.perf_counter() - start
        per_call = _timed(lambda vrun=vrun, c=carries, b=batched: vrun(c, b), max(repeats // 4, 3))
        row = _row(name, "batched", r, batch, per_call / num_cycles, compile_s)
        row["vehicle_cycles_per_s"] = float(batch * num_cycles / np.median(per_call))
        rows.append(row)
    return rows


def bench_torch_ours(model, params, r: int, num_cycles: int, repeats: int):
    """Streaming and scan rows of the PyTorch reference of the learned filter."""
    import torch
    import torch_reference as tr

    device = tr.default_device()
    tm = tr.from_jaxfuse(model, params, device)
    step, run = tr.make_step(tm), tr.make_run(tm)
    cycles = tr.to_torch(synthetic_cycles(num_cycles, r), device)
    one = jax.tree.map(lambda a: a[0], jf.CycleInputs(cycles.frames, cycles.gnss))
    carry = tr.init_carry(tm, torch.zeros(4, device=device))

    def timed(fn, count):
        times = np.empty(count)
        for i in range(count):
            start = time.perf_counter()
            fn()
            tr.synchronize(device)
            times[i] = time.perf_counter() - start
        return times

    def streaming():
        c = carry
        for _ in range(num_cycles):
            c, _ = step(c, one)
            tr.synchronize(device)  # each result ready before the next call, as for jax

    rows = []
    for mode, fn, first in (("streaming", streaming, lambda: step(carry, one)),
                            ("scan", lambda: run(carry, cycles), lambda: run(carry, cycles))):
        first_call_s = float(timed(first, 1)[0])
        row = _row("torch_ours", mode, r, 1, timed(fn, repeats) / num_cycles, 0.0)
        row["first_call_s"] = first_call_s
        rows.append(row)
    return rows


def torch_section(model_config, rates, num_cycles: int, repeats: int, threads: int):
    """The equality check (printed), the torch_ours rows at each R and the JSON extras."""
    import torch
    import torch_reference as tr

    torch.set_num_threads(threads)
    model = nets.make_model(model_config)
    equality = tr.check_equality(model, tr.perturbed_params(model))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{tr.default_device()}; equality with jaxfuse (20 cycles, R = 20, perturbed "
          f"untrained weights, missing epochs and NaN components):")
    print(tr.format_report(equality))
    params = jf.init_params(model, jax.random.key(0))  # the weights the "ours" rows time
    rows = [row for r in rates for row in bench_torch_ours(model, params, r, num_cycles,
                                                           repeats)]
    extras = {"torch_version": torch.__version__, "torch_threads": torch.get_num_threads(),
              "torch_device": str(tr.default_device()), "torch_equality": equality}
    return rows, extras


def methods(model_config) -> dict:
    """Every method behind the baselines' interface; untrained weights (same timing)."""
    model = nets.make_model(model_config)
    return {
        "ours": evaluate.learned_method(model, jf.init_params(model, jax.random.key(0))),
        "ekf_paper": ekf.paper_method(),
        "ekf_tuned": ekf.tuned_method(ekf.tuned_initial_params()),
        "agrobot": agrobot.method(agrobot.init_params(jax.random.key(0))),
    }


def environment() -> dict:
    return {
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "jax_version": jax.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).parents[1] / "configs/paper.py"))
    parser.add_argument("--json", default=None)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and rates")
    parser.add_argument("--torch-threads", type=int, default=os.cpu_count(),
                        help="torch intra-op threads for the torch_ours rows")
    args = parser.parse_args()

    rates = (20,) if args.quick else (20, 40, 100)
    repeats = 5 if args.quick else 20
    rows = []
    model_config = load_config(args.config)
    for name, method in methods(model_config).items():
        # Agrobot updates once per 20-frame window by design: R = 20 only.
        for r in rates if name != "agrobot" else (20,):
            full = (1, 64) if name == "agrobot" else (1, 64, 1024)  # its TCN: ~5 s a call
            batches = (1, 64) if args.quick else (full if r == 20 else ())
            rows += bench_method(name, method, r, num_cycles=100, repeats=repeats,
                                 batches=batches)

    env = environment()
    if TORCH_AVAILABLE:  # after the jax rows, so torch's threads never compete with them
        torch_rows, extras = torch_section(model_config, rates, 100, repeats,
                                           args.torch_threads)
        rows += torch_rows
        env |= extras
    else:
        print("torch is not installed: no torch_ours rows (pip install -e '.[torch]')")

    print(json.dumps({k: v for k, v in env.items() if k != "torch_equality"}))  # shown above
    print(f"{'method':<10} {'mode':<10} {'R':>4} {'batch':>6} {'median ms':>10} {'p90 ms':>9} "
          f"{'compile s':>10} {'veh-cycles/s':>13}")
    for row in rows:
        print(f"{row['method']:<10} {row['mode']:<10} {row['R']:>4} {row['batch']:>6} "
              f"{row['ms_per_cycle_median']:>10.4f} {row['ms_per_cycle_p90']:>9.4f} "
              f"{row['compile_s']:>10.2f} {row.get('vehicle_cycles_per_s', float('nan')):>13.0f}")
    if TORCH_AVAILABLE:
        median = {(r["method"], r["mode"], r["R"]): r["ms_per_cycle_median"]
                  for r in rows if r["batch"] == 1}
        ratios = {mode: {str(r): median["torch_ours", mode, r] / median["ours", mode, r]
                         for r in rates} for mode in ("streaming", "scan")}
        env["torch_ours_to_ours"] = ratios
        for r in rates:
            print(f"torch_ours : ours at R = {r}: streaming {ratios['streaming'][str(r)]:.2f}, "
                  f"scan {ratios['scan'][str(r)]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({**env, "results": rows}, indent=2))


if __name__ == "__main__":
    main()
