"""How far a perfect fault detector would take the filters on held-out logs.

Usage: ``python benchmarks/fault_oracle.py --logs DIR[,DIR...] --ekf_params EKF.json
[--checkpoint CKPT] [--json PATH]``

The logs are cut into the evaluation's 20 s windows (:func:`jaxfuse.training_data.test_windows`).
The learned filter (``--checkpoint``, default the shipped model) and the tuned EKF
(``--ekf_params``) then run on them:

* as recorded;
* with every fix whose true error (against the truth at the fix's measurement time) is
  above a gate removed, as an oracle fault detector would remove it;
* with no fix at all (dead reckoning from the true start).

The position RMSE of each bounds what better gating, learned or tuned, can buy; what is
left is the receiver's slowly varying error.
"""

from __future__ import annotations

import tempfile

import common
import numpy as np
from absl import flags

from configs import default
from jaxfuse import cli, evaluate, metrics, pretrained, schema, training, training_data
from jaxfuse.baselines import ekf, run_method

_GATES = flags.DEFINE_list("gates", ["10", "5", "3", "2", "0"],
                           "true-error gates, m (0: no fix kept)")
cli.uses(cli.LOGS, cli.EKF_PARAMS, cli.CHECKPOINT, cli.JSON)


def without_fixes_beyond(windows: schema.Drive, gate_m: float) -> schema.Drive:
    """``windows`` with every fix whose true horizontal error is ``gate_m`` or more made
    unavailable (its z NaN)."""
    truth = np.asarray(schema.fix_truth(windows))[..., :2]
    z = np.asarray(windows.gnss.z)
    error = np.linalg.norm(z[..., :2] - truth, axis=-1)
    keep = np.asarray(windows.gnss.available) & (np.nan_to_num(error, nan=np.inf) < gate_m)
    gnss = windows.gnss._replace(available=keep,
                                 z=np.where(keep[..., None], z, np.nan).astype(np.float32))
    return windows._replace(gnss=gnss)


def main(argv):
    del argv
    cli.require(cli.LOGS, cli.EKF_PARAMS)
    config = default.get_config()
    config.logs.test = tuple(cli.LOGS.value)
    with tempfile.TemporaryDirectory() as cache:
        windows, _ = training_data.test_windows(config, cache)
    if cli.CHECKPOINT.value:
        model, params = training.restore_params(cli.CHECKPOINT.value, set_aside=False)
    else:
        model, params = pretrained.load()
    methods = {"ours": evaluate.learned_method(model, params),
               "ekf_tuned": ekf.tuned_method(ekf.load_params(cli.EKF_PARAMS.value))}
    cases = [("all", None)] + [
        ("none: dead reckoning" if float(g) == 0 else f"true error < {g} m", float(g))
        for g in _GATES.value]
    rows = {}
    print("| fixes kept | ours | tuned EKF |\n|---|---|---|")
    for label, gate in cases:
        drive = windows if gate is None else without_fixes_beyond(windows, gate)
        rows[label] = {name: metrics.compute_metrics(run_method(m, drive), drive,
                                                     m.has_heading).position_rmse
                       for name, m in methods.items()}
        print(f"| {label} | {rows[label]['ours']:.3f} | {rows[label]['ekf_tuned']:.3f} |",
              flush=True)
    common.write_json(cli.JSON.value, {**common.environment(), "position_rmse_m": rows})


if __name__ == "__main__":
    cli.run(main)
