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
from jaxfuse.training_data import TrainingData


def prepare_baselines(config: ml_collections.ConfigDict, workdir: Path,
                      data: TrainingData) -> tuple[Path, Path]:
    """Fit the tuned EKF and train Agrobot into ``WORKDIR/baselines`` unless they are
    there, on the very segments the learned filter trains on (of recorded drives, a
    bounded sample), not simulated or read again; ``data`` is copied out only where a
    baseline still has to be fitted. Returns their paths."""
    return prepare.prepare_baselines(
        config, workdir / "baselines", lambda: training_data.baseline_drives_of(config, data))


def train(config: ml_collections.ConfigDict, workdir: str | Path,
          data: TrainingData | None = None) -> TrainingData:
    """Train (or resume) the learned filter in ``workdir`` (:func:`jaxfuse.training.
    train`); with ``config.train.gain_ceiling`` the baselines are fitted first and the
    tuned EKF caps the learned gain in training. Returns the training data."""
    workdir = Path(workdir).absolute()
    data = data or training_data.load(config, workdir / "log_cache")
    ceiling = None
    if config.train.gain_ceiling:
        ekf_path, _ = prepare_baselines(config, workdir, data)
        ceiling = training.load_ceiling(config, ekf_path)
    training.train(config, workdir, data=data, ceiling=ceiling)
    return data


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume) (:func:`train`), fit the tuned EKF and train Agrobot on the same
    training data (the simulator's mixture, or ``config.logs.train``'s drives with
    simulated segments at ``config.logs.sim_share``), then evaluate every method on the
    test set, the trip and ``config.logs.test``'s drives (split ``logs``); the report goes
    to ``WORKDIR/report``, and the trained model in the shipped-weights format
    (:mod:`jaxfuse.pretrained`) to ``WORKDIR/export``. Returns the metrics."""
    workdir = Path(workdir).absolute()
    start = time.perf_counter()
    data = train(config, workdir)
    trained = time.perf_counter()
    ekf_path, agrobot_dir = prepare_baselines(config, workdir, data)
    # The model comes from the checkpoint (with --init, the initial model's config).
    model, params = training.restore_params(workdir / "best", set_aside=False)
    test_logs = training_data.test_windows(config, workdir / "log_cache")
    all_metrics = evaluate.evaluate_and_report(
        config, model, params, workdir / "report", workdir / "data_cache",
        ekf_params_path=ekf_path, agrobot_dir=agrobot_dir,
        logs=None if test_logs is None else test_logs[0],
    )
    model_config = training.checkpoint_model_config(workdir / "best")
    pretrained.export(model_config, params, workdir / "export",
                      {"workdir": str(workdir), "data_scale": config.data.scale,
                       "data_sha256": data.digest,
                       "gain_ceiling": bool(config.train.gain_ceiling)})
    end = time.perf_counter()
    print(f"Main job: {end - start:.0f} s ({trained - start:.0f} s training, "
          f"{end - trained:.0f} s baselines and evaluation).")
    return all_metrics
