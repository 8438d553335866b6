"""The main job: train the learned filter, fit the baselines on the same data, evaluate.

``python train.py`` calls :func:`train_and_evaluate`. This is the one module that imports
both :mod:`jaxfuse.training` and :mod:`jaxfuse.evaluate`; neither imports the other's
caller, and fitting the baselines lives with them (:mod:`jaxfuse.baselines.prepare`).
"""

from __future__ import annotations

import time
from pathlib import Path

import ml_collections

from jaxfuse import evaluate, pretrained, training
from jaxfuse.baselines import prepare


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume), fit the tuned EKF and train Agrobot on the same training
    mixture, then evaluate every method on the test set and the trip; the report goes to
    ``WORKDIR/report``, and the trained model in the shipped-weights format
    (:mod:`jaxfuse.pretrained`) to ``WORKDIR/export``. Returns the metrics."""
    workdir = Path(workdir).absolute()
    start = time.perf_counter()
    training.train(config, workdir)
    trained = time.perf_counter()
    ekf_path, agrobot_dir = prepare.prepare_baselines(config, workdir / "baselines")
    model, params = training.restore_params(workdir / "best", config, set_aside=False)
    all_metrics = evaluate.evaluate_and_report(
        config, model, params, workdir / "report", workdir / "data_cache",
        ekf_params_path=ekf_path, agrobot_dir=agrobot_dir,
    )
    pretrained.export(config.model, params, workdir / "export",
                      {"workdir": str(workdir), "data_scale": config.data.scale})
    end = time.perf_counter()
    print(f"Main job: {end - start:.0f} s ({trained - start:.0f} s training, "
          f"{end - trained:.0f} s baselines and evaluation).")
    return all_metrics
