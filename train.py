"""Train the learned filter, then evaluate it against the baselines.

    python train.py                                   # configs/default.py, workdir/default
    python train.py --config configs/tiny.py --workdir /tmp/tiny
    python train.py --config.train.batch_size=32      # override one field

Run it again with the same --workdir to resume from the last checkpoint.
"""

from pathlib import Path

from absl import app, flags, logging
from ml_collections import config_flags

from configs import default
from jaxfuse import pipeline, training

_CONFIG = config_flags.DEFINE_config_file(
    "config", str(Path(__file__).parent / "configs" / "default.py"), "Configuration file."
)
_WORKDIR = flags.DEFINE_string("workdir", "workdir/default", "Checkpoints, metrics, report.")
_EVALUATE = flags.DEFINE_bool("evaluate", True, "Evaluate against the baselines after training.")


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO
    training.check_config(_CONFIG.value, default.get_config())
    if _EVALUATE.value:
        pipeline.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    else:
        training.train(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
