"""The main job: train the learned filter, fit the baselines on the same data, evaluate.

``python train.py`` calls :func:`train_and_evaluate`. This is the one module that imports
both :mod:`jaxfuse.training` and :mod:`jaxfuse.evaluate`; neither imports the other's
caller, and fitting the baselines lives with them (:mod:`jaxfuse.baselines.prepare`).
"""

from __future__ import annotations

import time
from pathlib import Path

import ml_collections

from jaxfuse import evaluate, pretrained, training, training_data
from jaxfuse.baselines import prepare


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume), fit the tuned EKF and train Agrobot on the same training data
    (the simulator's mixture, or ``config.logs.train``'s drives with simulated segments at
    ``config.logs.sim_share``), then evaluate every method on the test set, the trip and
    ``config.logs.test``'s drives (split ``logs``); the report goes to ``WORKDIR/report``,
    and the trained model in the shipped-weights format (:mod:`jaxfuse.pretrained`) to
    ``WORKDIR/export``. Returns the metrics."""
    workdir = Path(workdir).absolute()
    log_cache = workdir / "log_cache"
    start = time.perf_counter()
    data = training_data.load(config, log_cache)
    training.train(config, workdir, data=data)
    trained = time.perf_counter()
    # The baselines are fitted on the very segments the learned filter trained on (of
    # recorded drives, a bounded sample), not simulated or read again; and only copied
    # out of ``data`` where a baseline still has to be fitted.
    ekf_path, agrobot_dir = prepare.prepare_baselines(
        config, workdir / "baselines", lambda: training_data.baseline_drives_of(config, data))
    # The model comes from the checkpoint (with --init, the initial model's config).
    model, params = training.restore_params(workdir / "best", set_aside=False)
    test_logs = training_data.test_windows(config, log_cache)
    all_metrics = evaluate.evaluate_and_report(
        config, model, params, workdir / "report", workdir / "data_cache",
        ekf_params_path=ekf_path, agrobot_dir=agrobot_dir,
        logs=None if test_logs is None else test_logs[0],
    )
    model_config = training.checkpoint_model_config(workdir / "best")
    pretrained.export(model_config, params, workdir / "export",
                      {"workdir": str(workdir), "data_scale": config.data.scale,
                       "data_sha256": data.digest})
    end = time.perf_counter()
    print(f"Main job: {end - start:.0f} s ({trained - start:.0f} s training, "
          f"{end - trained:.0f} s baselines and evaluation).")
    return all_metrics
