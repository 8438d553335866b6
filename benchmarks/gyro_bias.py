"""How well both filters' gyro bias estimates learn the bias on the simulated test set.

Usage: ``python benchmarks/gyro_bias.py --ekf_params EKF.json [--checkpoint CKPT]
[--cache_dir DIR] [--json PATH]``

Each 20 s test segment starts with no bias estimate. The true bias of a segment is
taken from the data: its gyro's mean yaw rate less the true heading's rate (the turn-on
bias and its walk, and the scale factor's and the tilt's share of the turns). The script
runs the learned filter (``--checkpoint``, default the shipped model) and the tuned EKF
over the first 5, 10 and 20 s of every segment and prints the median and 90th
percentile of |estimate - bias| at the end, with the median |bias| beside them.
"""

from __future__ import annotations

import functools

import common
import jax
import jax.numpy as jnp
import numpy as np

from configs import default
from jaxfuse import cli, pretrained, schema, training
from jaxfuse import filter as jf
from jaxfuse.baselines import ekf, load_split

cli.uses(cli.CHECKPOINT, cli.EKF_PARAMS, cli.CACHE_DIR, cli.JSON)
SECONDS = (5.0, 10.0, 20.0)


def true_biases(drive: schema.Drive) -> np.ndarray:
    """``[B]`` rad/s: each segment's mean gyro yaw rate less the true heading's rate."""
    headings = np.concatenate([np.asarray(drive.initial_state)[:, None, 3],
                               np.asarray(drive.truth)[..., 3]], axis=1)
    true_rate = np.diff(np.unwrap(headings, axis=1), axis=1) / np.asarray(drive.frames.dt)
    gyro = np.asarray(schema.control_from_frames(drive.frames))[..., 2]
    return (gyro - true_rate).mean(axis=1)


def main(argv):
    del argv
    cli.require(cli.EKF_PARAMS)
    config = default.get_config()
    test = load_split(config.data, "test", cli.CACHE_DIR.value)
    if cli.CHECKPOINT.value:
        model, params = training.restore_params(cli.CHECKPOINT.value, set_aside=False)
    else:
        model, params = pretrained.load("default")
    ekf_params = ekf.load_params(cli.EKF_PARAMS.value)
    cycles = schema.drive_cycles(test)
    bias = true_biases(test)
    start = jnp.asarray(test.initial_state)
    runs = {
        "ours": (jax.jit(jax.vmap(functools.partial(jf.run, model), in_axes=(None, 0, 0))),
                 params, jf.init_carry(model, start)),
        "ekf_tuned": (jax.jit(jax.vmap(ekf.run, in_axes=(None, 0, 0))), ekf_params,
                      jax.vmap(ekf.init_carry, in_axes=(None, 0))(ekf_params, start)),
    }
    cycle_s = float(np.asarray(cycles.frames.dt)[0, 0].sum())
    print(f"median |bias| {1e3 * np.median(np.abs(bias)):.2f} mrad/s over {len(bias)} segments")
    print("| method | " + " | ".join(f"after {s:.0f} s: median / p90 (mrad/s)" for s in SECONDS)
          + " |")
    print("|---" * (len(SECONDS) + 1) + "|")
    rows = {}
    for name, (run, p, carry) in runs.items():
        cells = []
        for seconds in SECONDS:
            upto = round(seconds / cycle_s)
            final, _ = run(p, carry, jax.tree.map(lambda a, n=upto: a[:, :n], cycles))
            error = 1e3 * np.abs(np.asarray(final.yaw_rate_bias) - bias)
            cells.append({"seconds": seconds, "median": float(np.median(error)),
                          "p90": float(np.percentile(error, 90))})
        rows[name] = cells
        print(f"| {name} | " + " | ".join(f"{c['median']:.2f} / {c['p90']:.2f}" for c in cells)
              + " |", flush=True)
    common.write_json(cli.JSON.value, {**common.environment(),
                                       "median_bias_mrad_s": float(1e3 * np.median(np.abs(bias))),
                                       "bias_error_mrad_s": rows})


if __name__ == "__main__":
    cli.run(main)
