"""A two-hour drive (720,000 prediction steps at 100 Hz) through the learned filter.

    python benchmarks/long_drive.py [--config configs/paper.py] [--hours 2] [--chunk 500]
        [--json PATH]

The simulator's trip split, lengthened to ``--hours`` and moved 150 km from its ENU origin,
runs through each form of the filter, each in its own process so that its peak memory
(``ru_maxrss``) is its own:

* scan: one jitted ``run`` over every cycle (XLA's own memory estimate, MiB, beside);
* chunked: :func:`jaxfuse.filter.run_chunked`, re-centred every ``--chunk`` cycles;
* streaming: one validated ``make_step`` call per cycle, as an online localizer runs.

Also printed: float32 drift from the distance to the origin, as the largest difference
between each form far out and the chunked run of the same drive at the origin, with GNSS
and in pure dead reckoning. Untrained weights at the config's widths: timing and memory do
not depend on the values.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time

import common
import jax
import numpy as np
from absl import flags

from jaxfuse import cli, nets, schema
from jaxfuse import filter as jf
from jaxfuse.sim import datasets
from jaxfuse.sim.config import get_data_config

OFFSET = np.array([120e3, -90e3])  # m

_CHUNK = flags.DEFINE_integer("chunk", 500, "cycles per chunk of the chunked run")
# How the script runs itself in a subprocess per form of the filter.
_MODE = flags.DEFINE_enum("long_drive_mode", None, ("scan", "chunked", "streaming"),
                          "internal: run this one form and print its row as JSON")
_DEAD_RECKONING = flags.DEFINE_bool("long_drive_dead_reckoning", False,
                                    "internal: with --long_drive_mode, no GNSS epochs")
_OFFSET = flags.DEFINE_list("long_drive_offset", None,
                            "internal: with --long_drive_mode, east,north offset in m")
cli.uses(cli.CONFIG, cli.JSON)


def long_drive(hours: float, dead_reckoning: bool = False, offset=OFFSET) -> schema.Drive:
    cfg = get_data_config("default")
    cfg.trip.duration_s = hours * 3600.0
    drive = jax.tree.map(lambda a: a[0], datasets.generate_split(cfg, "trip"))
    gnss = drive.gnss
    if dead_reckoning:
        gnss = gnss._replace(available=np.zeros_like(gnss.available))
    z = gnss.z.astype(np.float64)
    z[:, :2] += offset
    state = drive.initial_state.astype(np.float64)
    state[:2] += offset
    return drive._replace(gnss=gnss._replace(z=z.astype(np.float32)),
                          initial_state=state.astype(np.float32))


def run_mode(mode: str, model_config, hours: float, chunk: int, dead_reckoning: bool,
             offset) -> dict:
    """One form of the filter on the drive; returns timing, memory and its positions."""
    model = nets.make_model(model_config)
    params = jf.init_params(model, jax.random.key(0))
    drive = long_drive(hours, dead_reckoning, offset)
    cycles = schema.drive_cycles(drive)
    carry = jf.init_carry(model, drive.initial_state)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row = {"mode": mode, "cycles": int(cycles.frames.dt.shape[0])}
    start = time.perf_counter()
    if mode == "scan":
        compiled = jax.jit(lambda p, c, x: jf.run(model, p, c, x)).lower(
            params, carry, cycles).compile()
        analysis = compiled.memory_analysis()
        row["compile_s"] = time.perf_counter() - start
        if analysis is not None:
            row["xla_temp_mib"] = analysis.temp_size_in_bytes / 2**20
            row["xla_argument_mib"] = analysis.argument_size_in_bytes / 2**20
            row["xla_output_mib"] = analysis.output_size_in_bytes / 2**20
        start = time.perf_counter()
        _, out = compiled(params, carry, cycles)
        updated = np.asarray(out.updated, np.float64)
    elif mode == "chunked":
        warm = jax.tree.map(lambda a: a[:chunk], cycles)  # compiles the chunk's shape
        jf.run_chunked(model, params, carry, warm, chunk)
        row["compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        _, out = jf.run_chunked(model, params, carry, cycles, chunk)
        updated = out.updated
    else:
        step = jf.make_step(model)
        jax.block_until_ready(step(params, carry, jf.CycleInputs(*jax.tree.map(
            lambda a: a[0], cycles))))
        row["compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        updated = np.empty((row["cycles"], 4))
        for n in range(row["cycles"]):
            carry, out = step(params, carry,
                              jf.CycleInputs(*jax.tree.map(lambda a, n=n: a[n], cycles)))
            updated[n] = out.updated
    row["wall_s"] = time.perf_counter() - start
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row["rss_before_mib"] = rss_before
    row["finite"] = bool(np.isfinite(updated).all())
    row["max_abs_heading"] = float(np.abs(updated[:, 3]).max())
    row["updated_xy"] = (updated[:, :2] - offset).tolist()
    return row


def _in_subprocess(mode: str, dead_reckoning: bool, offset) -> dict:
    command = [sys.executable, __file__, *cli.config_args(), f"--hours={common.HOURS.value}",
               f"--chunk={_CHUNK.value}", f"--long_drive_mode={mode}",
               f"--long_drive_offset={offset[0]},{offset[1]}"]
    if dead_reckoning:
        command.append("--long_drive_dead_reckoning")
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv):
    """Each form of the filter in its own process, then the table (see the module doc)."""
    del argv
    hours = common.HOURS.value
    if _MODE.value:
        model_config = cli.config_or("paper").model
        print(json.dumps(run_mode(_MODE.value, model_config, hours, _CHUNK.value,
                                  _DEAD_RECKONING.value,
                                  np.array([float(v) for v in _OFFSET.value]))))
        return

    near = {dr: np.array(_in_subprocess("chunked", dr, (0.0, 0.0))["updated_xy"])
            for dr in (False, True)}
    rows = []
    for mode in ("scan", "chunked", "streaming"):
        row = _in_subprocess(mode, False, OFFSET)
        row["drift_vs_origin_m"] = float(np.abs(np.array(row.pop("updated_xy")) -
                                                near[False]).max())
        if mode != "streaming":  # dead reckoning: the same computation without epochs
            dr = _in_subprocess(mode, True, OFFSET)
            row["dead_reckoning_drift_m"] = float(np.abs(np.array(dr["updated_xy"]) -
                                                         near[True]).max())
        rows.append(row)

    env = common.environment()
    print(json.dumps(env))
    print(f"{hours:g} h drive, {rows[0]['cycles']} cycles, 150 km from the origin")
    print(f"{'mode':<10} {'compile s':>9} {'wall s':>7} {'us/cycle':>9} {'RSS MiB':>8} "
          f"{'(before)':>8} {'XLA temp':>9} {'drift m':>8} {'DR drift m':>10} {'finite':>6}")
    for row in rows:
        per_cycle = 1e6 * row["wall_s"] / row["cycles"]
        print(f"{row['mode']:<10} {row['compile_s']:>9.2f} {row['wall_s']:>7.2f} "
              f"{per_cycle:>9.1f} {row['peak_rss_mib']:>8.0f} {row['rss_before_mib']:>8.0f} "
              f"{row.get('xla_temp_mib', float('nan')):>9.1f} {row['drift_vs_origin_m']:>8.4f} "
              f"{row.get('dead_reckoning_drift_m', float('nan')):>10.4f} {row['finite']!s:>6}")
    common.write_json(cli.JSON.value, {**env, "hours": hours, "results": rows})


if __name__ == "__main__":
    cli.run(main)
