"""The commands' one style: absl flags defined at import, ``main(argv)`` callable in-process.

Every command (``train.py``, ``python -m jaxfuse.evaluate``, ``python -m jaxfuse.simulate``,
``python -m jaxfuse.baselines.{fit_ekf,agrobot,table}`` and the scripts in ``benchmarks/``)
follows it:

* This module defines, once, on absl's global ``flags.FLAGS``, every flag that more than
  one command reads. A shared flag whose default differs between commands defaults to None
  here, and each ``main`` resolves its own (:func:`config_or`, :func:`value_or`).
* A command defines its own flags at module level, under names no other module uses, so
  that importing every command in one process raises no ``DuplicateFlagError``, and
  names the shared flags it reads with :func:`uses`, so that its ``--help`` lists them.
* ``main(argv)`` reads the flag holders. Required flags are checked there
  (:func:`require`), not with ``flags.mark_flag_as_required``, whose validator would
  fire in every process that imports the command.
* The module ends with ``if __name__ == "__main__": cli.run(main)``.

Flags are spelled with underscores (``--ekf_params``). A test calls a ``main`` after
``flags.FLAGS(["prog", "--flag=value", ...])`` and resets with
``flags.FLAGS.unparse_flags()``. ml_collections reads ``--config.KEY=VALUE`` overrides
from ``sys.argv``, after ``--config``: they work on a real command line.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
from collections.abc import Callable
from typing import Any

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from jaxfuse.sim.config import SPLITS

CONFIG = config_flags.DEFINE_config_file(
    "config", None,
    "a config file defining get_config() (path[:argument], e.g. configs/default.py); "
    "default: the command's own packaged config. --config.KEY=VALUE overrides one field.")
WORKDIR = flags.DEFINE_string(
    "workdir", None, "the run's folder: checkpoints, metrics, fitted baselines, report")
CHECKPOINT = flags.DEFINE_string(
    "checkpoint", None, "a checkpoint folder: WORKDIR/best or WORKDIR/checkpoints")
PRETRAINED = flags.DEFINE_string(
    "pretrained", None, "shipped weights (jaxfuse.pretrained: a name such as 'default', or a "
    "folder pretrained.export wrote) instead of --checkpoint")
OUT = flags.DEFINE_string("out", None, "where the command writes its result (file or folder)")
CACHE_DIR = flags.DEFINE_string("cache_dir", "data_cache", "the simulated splits' cache folder")
JSON = flags.DEFINE_string("json", None, "also write the results here, as JSON")
SPLIT = flags.DEFINE_enum("split", None, SPLITS, "a simulated split")
SEGMENTS = flags.DEFINE_integer(
    "segments", None, "how many segments (default: the command's own; see its doc)")
SEED = flags.DEFINE_integer("seed", None, "random seed (default: config.seed)")
DRIVES = flags.DEFINE_integer("drives", None, "how many drives to write (default: the command's)")
STEPS = flags.DEFINE_integer("steps", None, "optimiser steps (default: the config's)")
BATCH_SIZE = flags.DEFINE_integer("batch_size", None, "rows per step (default: the command's)")
LEARNING_RATE = flags.DEFINE_float(
    "learning_rate", None, "Adam's learning rate (default: the command's)")
EKF_PARAMS = flags.DEFINE_string(
    "ekf_params", None, "the tuned EKF's parameters (JSON, from jaxfuse.baselines.fit_ekf)")
AGROBOT = flags.DEFINE_string(
    "agrobot", None, "Agrobot's folder (from jaxfuse.baselines.agrobot)")
LOGS = flags.DEFINE_list(
    "logs", None, "open-format log folders or comma2k19 segment/route folders")
REPEATS = flags.DEFINE_integer(
    "repeats", None, "timed repetitions (default: the command's own)")
QUICK = flags.DEFINE_bool("quick", False, "fewer repetitions and sizes")
FEATURE_DTYPE = flags.DEFINE_enum(
    "feature_dtype", None, ("float32", "bfloat16"),
    "run the matmuls that read the inputs alone in this operand dtype (default: the "
    "model's; see configs/default.py model.feature_dtype)")
TORCH_THREADS = flags.DEFINE_integer(
    "torch_threads", None, "torch's intra-op threads (default: one per core)")

flags.disclaim_key_flags()  # so that uses() declares key flags of its caller, not of cli

_HELP = frozenset({"-?", "-help", "--help", "-helpshort", "--helpshort", "-helpfull",
                   "--helpfull"})


def uses(*holders: flags.FlagHolder) -> None:
    """Declare shared flags key flags of the calling command, so that its ``--help``
    lists them beside its own."""
    for holder in holders:
        flags.declare_key_flag(holder)


def config_or(name: str) -> ml_collections.ConfigDict:
    """``--config`` when given, else the packaged ``configs/<name>.py``'s ``get_config()``
    (importable from any directory once jaxfuse is installed)."""
    if CONFIG.value is not None:
        return CONFIG.value
    return importlib.import_module(f"configs.{name}").get_config()


def value_or(holder: flags.FlagHolder, default: Any) -> Any:
    """The flag's value, or ``default`` when it was left at None."""
    return default if holder.value is None else holder.value


def require(*holders: flags.FlagHolder) -> None:
    """Refuse a run without the given flags.

    Raises:
      app.UsageError: naming the missing flags (``app.run`` prints it with the usage).
    """
    missing = [f"--{holder.name}" for holder in holders if holder.value is None]
    if missing:
        raise app.UsageError(f"{', '.join(missing)}: required")


def config_args() -> list[str]:
    """``--config`` and its overrides as they were given (none if not), for a command that
    runs itself again in a subprocess."""
    if CONFIG.value is None:
        return []
    names = ["config", *(f"config.{key}"
                         for key in config_flags.get_override_values(flags.FLAGS["config"]))]
    # A tuple's override serialises as one --name=value line per element.
    return [arg for name in names for arg in flags.FLAGS[name].serialize().splitlines()]


def _parse_flags(argv: list[str]) -> list[str]:
    """absl's parser, but ``--help`` exits 0 (absl exits 1 after printing the help)."""
    try:
        return app.parse_flags_with_usage(argv)
    except SystemExit as exit_:
        if exit_.code == 1 and _HELP.intersection(argv[1:]):
            raise SystemExit(0) from None
        raise


HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
HUGE_PAGES_OPT_OUT = "JAXFUSE_HUGE_PAGES"  # =0: run as started


def with_huge_pages() -> None:
    """Execute this command again (same process id and arguments) with glibc's malloc
    asking for transparent huge pages, unless that is set already, opted out of
    (``JAXFUSE_HUGE_PAGES=0``) or the process is not glibc on Linux.

    XLA on a CPU allocates a step's large temporaries afresh on every call, and glibc
    serves each with a new mapping, so every 4 KiB page of it faults on first touch. At
    batch 256 a training step of the paper-sized model touched about 700 MB that way: in
    a profile of MotionNet's backward, 184,000 page faults and 0.31 s of kernel time
    per call (0.59 s wall); with ``glibc.malloc.hugetlb=1``, 690 faults and 0.46 s wall.
    glibc reads its tunables only when a process starts, hence the exec. A program read
    from standard input (``python - < script``) cannot be read again, so it runs as is.
    """
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if (sys.platform != "linux" or platform.libc_ver()[0] != "glibc"
            or os.environ.get(HUGE_PAGES_OPT_OUT) == "0" or "glibc.malloc.hugetlb" in tunables
            or sys.argv[0] in ("", "-")):
        return
    os.environ["GLIBC_TUNABLES"] = ":".join(filter(None, [tunables, HUGE_PAGES_TUNABLE]))
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, sys.orig_argv)


def run(main: Callable[[list[str]], Any], huge_pages: bool = False) -> None:
    """``app.run(main)`` with absl logging at WARNING unless ``--verbosity`` is given (Orbax
    logs every save and restore at INFO), and ``--help`` exiting 0. With ``huge_pages``
    (the training commands), first :func:`with_huge_pages`."""
    if huge_pages:
        with_huge_pages()

    def quiet_main(argv):
        if not flags.FLAGS["verbosity"].present:
            logging.set_verbosity(logging.WARNING)
        return main(argv)

    app.run(quiet_main, flags_parser=_parse_flags)
