"""The baselines' Table II on a simulated split (default: the test set).

``python -m jaxfuse.baselines.table [--config configs/default.py] [--ekf_params PATH]
[--agrobot DIR] [--split test] [--segments N] [--cache_dir DIR]``

Prints the report's tables (:func:`jaxfuse.evaluate.format_report`: position, speed and
heading RMSE over all frames of all segments, then the other position statistics and the
position RMSE per environment) for GNSS, EKF (paper), EKF (tuned) and Agrobot. A row whose
parameters were not given (``--ekf_params``, ``--agrobot``) is left out and said so.
"""

from __future__ import annotations

import time

from jaxfuse import cli, evaluate
from jaxfuse.baselines import agrobot, ekf, gnss, load_split, run_method

cli.uses(cli.CONFIG, cli.EKF_PARAMS, cli.AGROBOT, cli.SPLIT, cli.CACHE_DIR, cli.SEGMENTS)


def main(argv):
    """Evaluate the baselines on the split and print the tables."""
    del argv
    start = time.time()
    config = cli.config_or("default")
    split = cli.value_or(cli.SPLIT, "test")
    drive = load_split(config.data, split, cli.CACHE_DIR.value, cli.SEGMENTS.value)
    methods = {"gnss": gnss.method(), "ekf_paper": ekf.paper_method()}
    if cli.EKF_PARAMS.value:
        methods["ekf_tuned"] = ekf.tuned_method(ekf.load_params(cli.EKF_PARAMS.value))
    else:
        print("EKF (tuned): no --ekf_params given, row left out")
    if cli.AGROBOT.value:
        methods["agrobot"] = agrobot.method(agrobot.load(cli.AGROBOT.value))
    else:
        print("Agrobot: no --agrobot given, row left out")
    results = {key: (run_method(m, drive), drive, m) for key, m in methods.items()}
    num_segments, num_steps = drive.truth.shape[:2]
    print(f"\n{split}: {num_segments} segments x {num_steps} frames "
          f"({config.data.scale} data), {time.time() - start:.0f} s\n")
    print(evaluate.format_report({split: evaluate.metrics_of(results)}))


if __name__ == "__main__":
    cli.run(main)
