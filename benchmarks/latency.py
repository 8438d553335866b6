"""Per-cycle latency of the filters (R predictions + 1 update), as an online localizer runs.

    python benchmarks/latency.py [--config configs/paper.py] [--json PATH] [--quick]
        [--torch_threads N] [--latency_methods ours,ours_exported,...] [--latency_core N]

* streaming: one jitted call per cycle (a run over one cycle) from the host, each result
  ready (``block_until_ready``) before the next call; batch 1.
* scan: one jitted ``run`` over many cycles, time per cycle; batch 1.
* batched: cycles per second for 1, 64 and 1024 vehicles at once (``vmap`` of the scan).

Compile time is reported apart from the timed calls; figures are medians and 90th
percentiles over repetitions. Model widths default to the paper's (``configs/paper.py``);
inputs are ``common.synthetic_cycles`` (fixes 80 ms old, interpolated by the filters that
compensate latency).
Methods: the learned filter, both EKFs and Agrobot, each behind the baselines' ``Method``
interface (untrained weights: the timing does not depend on them). ``ours_bf16`` is the
learned filter with the matmuls that read the inputs alone in bfloat16
(``model.feature_dtype``, ``nets.matmul_dtype``); the recurrence stays float32.

``ours_exported`` rows time the same learned filter (the same weights) exported with
:mod:`jaxfuse.export` and run by :mod:`jaxfuse.deploy`, in this process beside the ``ours``
rows: streaming calls ``step_compiled`` (the ahead-of-time compiled step on packed arrays,
the carry donated) once per cycle, each result ready before the next; scan calls
``scan_compiled`` over the cycles. Its "compile s" is ``deploy.load``'s (both artifacts),
and the JSON's ``ours_exported_equality`` gives the largest difference between its
outputs and the in-process scan's. Its rows are timed right after the ``ours`` rows of
the same R, and the ratios of median times (``ours_exported : ours``, ``torch_ours :
ours_exported``) are printed and kept in the JSON beside ``torch_ours : ours``.
``ours_exported_ceiling`` rows do the same for the export capped by the tuned EKF
(``python -m jaxfuse.export --ekf_params``: the EKF runs in the same program), timed right
after the ``ours_ceiling`` rows, its equality against them.

``--latency_core N`` runs the batch-1 jax rows (every method's streaming and scan) with
every thread of the process on core N and synchronous CPU dispatch, as a deployed
localizer would run (see :mod:`jaxfuse.deploy`); without it they run as a plain process
does, on every core with jax's asynchronous dispatch.

When torch is importable, ``torch_ours`` rows time the PyTorch reference of the learned
filter (the ``benchmarks/torch_reference`` package, eager, on CUDA when torch sees a GPU) at the
same R: streaming (its ``step`` once per cycle, batch 1) and scan (its ``run`` over the
cycles in a Python loop, per cycle); "compile s" is 0 for them and the first call's time
is ``first_call_s``. Before timing, the reference's equality check against jaxfuse is
printed, and after the table the torch_ours : ours ratio of median times per R; the JSON
holds both (``torch_equality``, ``torch_ours_to_ours``) and torch's version and threads.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from jaxfuse import cli, deploy, evaluate, export, nets
from jaxfuse import filter as jf
from jaxfuse.baselines import agrobot, ekf

TORCH_AVAILABLE = common.torch_available()
METHODS = ("ours", "ours_bf16", "ours_exported", "ours_ceiling", "ours_exported_ceiling",
           "ekf_paper", "ekf_tuned", "agrobot")

_METHODS = flags.DEFINE_list("latency_methods", list(METHODS),
                             f"which methods to time, of {', '.join(METHODS)} (torch_ours "
                             f"runs with ours when torch is installed)")
_CORE = flags.DEFINE_integer(
    "latency_core", None, "time the batch-1 jax rows (streaming and scan) on this one CPU "
    "core, with synchronous CPU dispatch (JAX_CPU_ENABLE_ASYNC_DISPATCH=false), as a "
    "deployed localizer would run; the batched and torch rows keep every core")
cli.uses(cli.CONFIG, cli.JSON, cli.QUICK, cli.TORCH_THREADS)


@contextlib.contextmanager
def on_core(core: int | None):
    """Every thread of this process on CPU ``core`` inside the block (nothing if None)."""
    if core is None:
        yield
        return
    threads = [int(t) for t in os.listdir("/proc/self/task")]
    before = {t: os.sched_getaffinity(t) for t in threads}
    try:
        for t in threads:
            os.sched_setaffinity(t, {core})
        yield
    finally:
        for t, cores in before.items():
            with contextlib.suppress(OSError):  # a thread that has ended since
                os.sched_setaffinity(t, cores)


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
    cycles = jax.tree.map(jnp.asarray, common.synthetic_cycles(num_cycles, r))
    carry = method.init_carry(method.params, jnp.zeros(4))
    run = jax.jit(lambda c, x: method.run(method.params, c, x))

    one = jax.tree.map(lambda a: a[:1], cycles)
    _, compile_s = common.timed_once(lambda: run(carry, one))

    def streaming():
        c = carry
        for _ in range(num_cycles):
            c, out = run(c, one)
            out.updated.block_until_ready()
        return c

    with on_core(_CORE.value):
        per_cycle = common.timed(streaming, repeats) / num_cycles
    rows.append(_row(name, "streaming", r, 1, per_cycle, compile_s))

    _, compile_s = common.timed_once(lambda: run(carry, cycles))
    with on_core(_CORE.value):
        per_cycle = common.timed(lambda: run(carry, cycles), repeats) / num_cycles
    rows.append(_row(name, "scan", r, 1, per_cycle, compile_s))

    for batch in batches:
        batched = jax.tree.map(jnp.asarray, common.synthetic_cycles(num_cycles, r, batch))
        carries = jax.vmap(lambda s: method.init_carry(method.params, s))(jnp.zeros((batch, 4)))
        vrun = jax.jit(jax.vmap(lambda c, x: method.run(method.params, c, x)))
        _, compile_s = common.timed_once(lambda vrun=vrun, c=carries, b=batched: vrun(c, b))
        per_call = common.timed(lambda vrun=vrun, c=carries, b=batched: vrun(c, b),
                                max(repeats // 4, 3))
        row = _row(name, "batched", r, batch, per_call / num_cycles, compile_s)
        row["vehicle_cycles_per_s"] = float(batch * num_cycles / np.median(per_call))
        rows.append(row)
    return rows


def bench_exported(name: str, model, method, model_config, r: int, num_cycles: int,
                   repeats: int, folder: Path, ekf_params=None):
    """Streaming and scan rows ``name`` of the in-process ``method`` (the learned filter
    of ``model``) exported (:mod:`jaxfuse.export`, capped by the tuned EKF
    ``ekf_params`` when given) and run by :mod:`jaxfuse.deploy`, and the largest
    difference from ``method``'s scan."""
    export.export(model, method.params, model_config, folder, r=r, scan_cycles=num_cycles,
                  ekf_params=ekf_params)
    exported, load_s = common.timed_once(lambda: deploy.load(folder, validate=False),
                                         wait=lambda _: None)
    cycles = common.synthetic_cycles(num_cycles, r)
    frames, gnss = export.pack_cycles(cycles)
    one_frames, one_gnss = jax.device_put(frames[0]), jax.device_put(gnss[0])
    carry = exported.init_carry(np.zeros(4))
    step, scan = exported.step_compiled, exported.scan_compiled

    def streaming():
        c = jnp.array(carry)  # a buffer of its own: each call donates the carry it is given
        for _ in range(num_cycles):
            c, out = step(c, one_frames, one_gnss)
            out.block_until_ready()
        return c

    step(jnp.array(carry), one_frames, one_gnss)[1].block_until_ready()
    with on_core(_CORE.value):
        per_cycle = common.timed(streaming, repeats) / num_cycles
    rows = [_row(name, "streaming", r, 1, per_cycle, load_s)]
    _, out = scan(jnp.array(carry), frames, gnss)
    with on_core(_CORE.value):
        per_cycle = common.timed(lambda: scan(jnp.array(carry), frames, gnss),
                                 repeats) / num_cycles
    rows.append(_row(name, "scan", r, 1, per_cycle, load_s))
    _, reference = jax.jit(method.run)(method.params,
                                       method.init_carry(method.params, jnp.zeros(4)),
                                       jax.tree.map(jnp.asarray, cycles))
    got = exported.unpack_outputs(out)
    difference = max(float(np.nanmax(np.abs(got[k] - np.asarray(getattr(reference, k)))))
                     for k in ("predicted", "updated", "gain", "validity_logits"))
    return rows, difference


def bench_torch_ours(model, params, r: int, num_cycles: int, repeats: int):
    """Streaming and scan rows of the PyTorch reference of the learned filter."""
    import torch
    import torch_reference as tr

    device = tr.default_device()
    tm = tr.from_jaxfuse(model, params, device)
    step, run = tr.make_step(tm), tr.make_run(tm)
    cycles = tr.to_torch(common.synthetic_cycles(num_cycles, r), device)
    one = jax.tree.map(lambda a: a[0], jf.CycleInputs(cycles.frames, cycles.gnss))
    carry = tr.init_carry(tm, torch.zeros(4, device=device))

    def wait(_):
        tr.synchronize(device)

    def streaming():
        c = carry
        for _ in range(num_cycles):
            c, _ = step(c, one)
            tr.synchronize(device)  # each result ready before the next call, as for jax

    rows = []
    for mode, fn, first in (("streaming", streaming, lambda: step(carry, one)),
                            ("scan", lambda: run(carry, cycles), lambda: run(carry, cycles))):
        _, first_call_s = common.timed_once(first, wait)
        row = _row("torch_ours", mode, r, 1, common.timed(fn, repeats, wait) / num_cycles, 0.0)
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
          f"untrained weights, fix latencies around {tr.LATENCY * 1e3:g} ms, missing "
          f"epochs, fixes without geometry and NaN components):")
    print(tr.format_report(equality))
    params = jf.init_params(model, jax.random.key(0))  # the weights the "ours" rows time
    rows = [row for r in rates for row in bench_torch_ours(model, params, r, num_cycles,
                                                           repeats)]
    extras = common.environment(tr.default_device()) | {"torch_equality": equality}
    return rows, extras


CEILING_EKF = ekf.tuned_initial_params()
# The exported rows, each timed right after the in-process rows of its method.
EXPORTED = {"ours": "ours_exported", "ours_ceiling": "ours_exported_ceiling"}


def methods(model_config) -> dict:
    """Every method behind the baselines' interface; untrained weights (same timing)."""
    model = nets.make_model(model_config)
    params = jf.init_params(model, jax.random.key(0))
    return {
        "ours": evaluate.learned_method(model, params),
        "ours_bf16": evaluate.learned_method(model.clone(feature_dtype="bfloat16"), params),
        # As evaluate runs it: with the tuned EKF's position gains as its ceiling.
        "ours_ceiling": evaluate.learned_method(model, params, gain_ceiling=CEILING_EKF),
        "ekf_paper": ekf.paper_method(),
        "ekf_tuned": ekf.tuned_method(ekf.tuned_initial_params()),
        "agrobot": agrobot.method(agrobot.init_params(jax.random.key(0))),
    }


def main(argv):
    """Time every method (see the module doc) and print the table."""
    del argv
    quick = cli.QUICK.value
    unknown = sorted(set(_METHODS.value) - set(METHODS))
    if unknown:
        raise ValueError(f"--latency_methods: unknown {unknown}; expected some of {METHODS}")
    rates = (20,) if quick else (20, 40, 100)
    repeats = 5 if quick else 20
    if _CORE.value is not None:  # before the CPU client exists
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    rows = []
    model_config = cli.config_or("paper").model
    env = common.environment() | {"latency_core": _CORE.value}
    exported_dir = tempfile.TemporaryDirectory()
    for name, method in methods(model_config).items():
        exported_name = EXPORTED.get(name)
        if name not in _METHODS.value and exported_name not in _METHODS.value:
            continue
        # Agrobot updates once per 20-frame window by design: R = 20 only.
        for r in rates if name != "agrobot" else (20,):
            full = (1, 64) if name == "agrobot" else (1, 64, 1024)  # its TCN is slow at 1024
            batches = (1, 64) if quick else (full if r == 20 else ())
            if name in _METHODS.value:
                rows += bench_method(name, method, r, num_cycles=100, repeats=repeats,
                                     batches=batches)
            if exported_name in _METHODS.value:  # right after its in-process rows
                exported_rows, difference = bench_exported(
                    exported_name, nets.make_model(model_config), method, model_config, r,
                    100, repeats, Path(exported_dir.name) / f"{exported_name}_r{r}",
                    CEILING_EKF if name == "ours_ceiling" else None)
                rows += exported_rows
                env.setdefault(f"{exported_name}_equality", {})[str(r)] = difference
                print(f"{exported_name} at R = {r}: largest difference from the in-process "
                      f"scan {difference:.3g}")
    exported_dir.cleanup()
    run_torch = TORCH_AVAILABLE and "ours" in _METHODS.value
    if run_torch:  # after the jax rows, so torch's threads never compete with them
        torch_rows, extras = torch_section(model_config, rates, 100, repeats,
                                           cli.value_or(cli.TORCH_THREADS, os.cpu_count()))
        rows += torch_rows
        env |= extras
    elif not TORCH_AVAILABLE:
        print("torch is not installed: no torch_ours rows (pip install -e '.[torch]')")

    print(json.dumps({k: v for k, v in env.items() if k != "torch_equality"}))  # shown above
    print(f"{'method':<21} {'mode':<10} {'R':>4} {'batch':>6} {'median ms':>10} {'p90 ms':>9} "
          f"{'compile s':>10} {'veh-cycles/s':>13}")
    for row in rows:
        print(f"{row['method']:<21} {row['mode']:<10} {row['R']:>4} {row['batch']:>6} "
              f"{row['ms_per_cycle_median']:>10.4f} {row['ms_per_cycle_p90']:>9.4f} "
              f"{row['compile_s']:>10.2f} {row.get('vehicle_cycles_per_s', float('nan')):>13.0f}")
    median = {(r["method"], r["mode"], r["R"]): r["ms_per_cycle_median"]
              for r in rows if r["batch"] == 1}
    for other, base in (("torch_ours", "ours"), ("ours_exported", "ours"),
                        ("torch_ours", "ours_exported"),
                        ("ours_exported_ceiling", "ours_ceiling"),
                        ("ours_exported_ceiling", "ours_exported")):
        if (base, "streaming", rates[0]) not in median or \
                (other, "streaming", rates[0]) not in median:
            continue
        ratios = {mode: {str(r): median[other, mode, r] / median[base, mode, r]
                         for r in rates} for mode in ("streaming", "scan")}
        env[f"{other}_to_{base}"] = ratios
        for r in rates:
            print(f"{other} : {base} at R = {r}: streaming {ratios['streaming'][str(r)]:.2f}, "
                  f"scan {ratios['scan'][str(r)]:.2f}")
    common.write_json(cli.JSON.value, {**env, "results": rows})


if __name__ == "__main__":
    cli.run(main)
