"""What a known start is worth to the tuned EKF on the simulated test set.

Usage: ``python benchmarks/ekf_known_start.py --ekf_params EKF.json [--cache_dir DIR]
[--json PATH]``

Every evaluation starts each filter at the truth. The tuned EKF's fixed initial position
std (0.1 m) tells it so; this runs it again with that std at 2 m (the learned filter's
perturbed training starts) and prints the position RMSE, overall and per receiver
profile, as the report computes it (:func:`jaxfuse.evaluate.metrics_by_group`).
"""

from __future__ import annotations

import common
import numpy as np
from absl import flags

from configs import default
from jaxfuse import cli, evaluate
from jaxfuse.baselines import ekf, load_split, run_method
from jaxfuse.sim import datasets

_STDS = flags.DEFINE_list("initial_position_std", ["0.1", "2.0"], "initial x, y std, m")
cli.uses(cli.EKF_PARAMS, cli.CACHE_DIR, cli.JSON)


def main(argv):
    del argv
    cli.require(cli.EKF_PARAMS)
    config = default.get_config()
    test = load_split(config.data, "test", cli.CACHE_DIR.value)
    profiles = np.asarray(datasets.segment_receivers(config.data, "test"))
    params = ekf.load_params(cli.EKF_PARAMS.value)
    names = sorted(set(profiles))
    print("| initial std (m) | all | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 2) + "|")
    rows = {}
    for std in _STDS.value:
        method = ekf.tuned_method(params._replace(
            log_initial_std=params.log_initial_std.at[:2].set(np.log(float(std)))))
        results = {"ekf_tuned": (run_method(method, test), test, method)}
        row = {"all": evaluate.metrics_of(results)["ekf_tuned"].position_rmse}
        by_profile = evaluate.metrics_by_group(results, profiles)
        row.update({name: by_profile[name]["ekf_tuned"].position_rmse for name in names})
        rows[std] = row
        print(f"| {std} | " + " | ".join(f"{row[k]:.3f}" for k in ["all", *names]) + " |",
              flush=True)
    common.write_json(cli.JSON.value, {**common.environment(), "position_rmse_m": rows})


if __name__ == "__main__":
    cli.run(main)
