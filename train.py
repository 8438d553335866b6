"""Train the learned filter, then evaluate it against the baselines.

    python train.py                                   # configs/default.py, workdir/default
    python train.py --config configs/tiny.py --workdir /tmp/tiny
    python train.py --config configs/default.py --config.train.batch_size=32  # one field
    python train.py --config configs/finetune.py --logs LOGS --workdir workdir/mine

Run it again with the same --workdir to resume from the last checkpoint.
"""

from absl import flags

from configs import default
from jaxfuse import cli, pipeline, training

_EVALUATE = flags.DEFINE_bool("evaluate", True, "Evaluate against the baselines after training.")
_INIT = flags.DEFINE_string(
    "init", None, "start from this trained model, with its model config: a checkpoint "
    "folder (WORKDIR/best) or shipped weights by name ('default') (config.train.init)")
_SIM_SHARE = flags.DEFINE_float(
    "sim_share", None, "with --logs, the share of simulated segments mixed into each stage "
    "(0: logs only; config.logs.sim_share)")
_LOGS_TEST = flags.DEFINE_list(
    "logs_test", None, "held-out drives (as --logs) evaluated beside the simulator's test "
    "set as split 'logs' (config.logs.test)")
cli.uses(cli.CONFIG, cli.WORKDIR, cli.LOGS)


def with_flags(config):
    """``config`` with ``--logs``, ``--logs_test``, ``--init`` and ``--sim_share`` (where
    given) written into the fields they stand for."""
    config = config.copy_and_resolve_references()
    if cli.LOGS.value is not None:
        config.logs.train = tuple(cli.LOGS.value)
    if _LOGS_TEST.value is not None:
        config.logs.test = tuple(_LOGS_TEST.value)
    if _INIT.value is not None:
        config.train.init = _INIT.value
    if _SIM_SHARE.value is not None:
        config.logs.sim_share = _SIM_SHARE.value
    return config


def main(argv):
    """Train (``--config``, default configs/default.py) in ``--workdir`` (default
    workdir/default), then evaluate unless ``--noevaluate``."""
    del argv
    config = with_flags(cli.config_or("default"))
    workdir = cli.value_or(cli.WORKDIR, "workdir/default")
    training.check_config(config, default.get_config())
    if _EVALUATE.value:
        pipeline.train_and_evaluate(config, workdir)
    else:
        pipeline.train(config, workdir)


if __name__ == "__main__":
    cli.run(main, huge_pages=True)
