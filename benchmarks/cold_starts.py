"""What the simulated test set's cold starts cost both filters.

Usage: ``python benchmarks/cold_starts.py --ekf_params EKF.json [--checkpoint CKPT]
[--cache_dir DIR] [--json PATH]``

Each 20 s test segment starts at the truth with no gyro bias estimate. The script runs
the learned filter (``--checkpoint``, default the shipped model) and the tuned EKF and
prints two tables:

* the bias estimate's error after 5, 10 and 20 s, median and 90th percentile of
  |estimate - bias| over the segments, the true bias as the training's warm starts take
  it (:func:`jaxfuse.augment.segment_gyro_bias`: the gyro's mean yaw rate less the true
  heading's rate);
* the segments with no usable fix at all (tunnels), which both filters dead-reckon from
  the truth: their count, each filter's position RMSE on them (as the report computes
  it: every 100 Hz step), their share of its squared error on the whole set, and the
  ratio ours / EKF that a learned filter with no error on the other segments would reach,
  beside the ratio on those other segments.
"""

from __future__ import annotations

import functools

import common
import jax
import jax.numpy as jnp
import numpy as np

from configs import default
from jaxfuse import augment, cli, pretrained, schema, training
from jaxfuse import filter as jf
from jaxfuse.baselines import ekf, load_split

cli.uses(cli.CHECKPOINT, cli.EKF_PARAMS, cli.CACHE_DIR, cli.JSON)
SECONDS = (5.0, 10.0, 20.0)  # the last: the whole segment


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
    bias = np.asarray(augment.segment_gyro_bias(test))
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
    ends = [round(seconds / cycle_s) for seconds in SECONDS]
    rows, predicted = {}, {}
    for name, (run, p, carry) in runs.items():
        # One pass over each segment, in chunks that end at the times read, each
        # started from the carry the one before ended with.
        cells, chunks = [], []
        for seconds, begin, end in zip(SECONDS, [0, *ends[:-1]], ends, strict=True):
            carry, out = run(p, carry, jax.tree.map(lambda a, b=begin, e=end: a[:, b:e], cycles))
            chunks.append(np.asarray(out.predicted))
            error = 1e3 * np.abs(np.asarray(carry.yaw_rate_bias) - bias)
            cells.append({"seconds": seconds, "median": float(np.median(error)),
                          "p90": float(np.percentile(error, 90))})
        rows[name] = cells
        predicted[name] = np.concatenate(chunks, axis=1)  # the whole segments'
        print(f"| {name} | " + " | ".join(f"{c['median']:.2f} / {c['p90']:.2f}" for c in cells)
              + " |", flush=True)
    no_fix = no_fix_segments(test, predicted)
    common.write_json(cli.JSON.value, {**common.environment(),
                                       "median_bias_mrad_s": float(1e3 * np.median(np.abs(bias))),
                                       "bias_error_mrad_s": rows, "no_fix_segments": no_fix})


def no_fix_segments(test: schema.Drive, predicted: dict[str, np.ndarray]) -> dict:
    """The second table (see the module doc) from each method's predicted states
    ``[B, N, R, 4]`` over the whole segments; returns its figures."""
    truth = np.asarray(test.truth)
    squared = {name: np.sum((p.reshape(truth.shape)[..., :2] - truth[..., :2]) ** 2,
                            axis=-1).mean(axis=1) for name, p in predicted.items()}
    none = ~np.asarray(schema.usable(test.gnss)).any(axis=1)
    out = {name: {"rmse_m": float(np.sqrt(se[none].mean())),
                  "share_of_squared_error": float(se[none].sum() / se.sum())}
           for name, se in squared.items()}
    out["segments"] = int(none.sum())
    out["floor_ratio"] = float(np.sqrt(squared["ours"][none].sum() / squared["ekf_tuned"].sum()))
    out["ratio_elsewhere"] = float(np.sqrt(squared["ours"][~none].mean()
                                           / squared["ekf_tuned"][~none].mean()))
    print(f"\n{out['segments']} segments with no usable fix")
    print("| method | RMSE there (m) | share of its squared error |\n|---|---|---|")
    for name in squared:
        print(f"| {name} | {out[name]['rmse_m']:.2f} | {out[name]['share_of_squared_error']:.2f} |")
    print(f"ours / EKF with no error elsewhere: {out['floor_ratio']:.3f}; "
          f"ours / EKF on the other segments: {out['ratio_elsewhere']:.3f}")
    return out


if __name__ == "__main__":
    cli.run(main)
