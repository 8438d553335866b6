"""What the benchmark scripts share: the config loader, synthetic inputs, timers, the
environment record and JSON output.

Every script in ``benchmarks/`` imports this module (and the PyTorch reference package
``benchmarks/torch_reference/``), never another script. Importing it puts the repository
root on ``sys.path``, so ``jaxfuse`` and ``configs`` import from a checkout without an
install.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jax  # noqa: E402  (after the repository root is importable)
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
from absl import flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from jaxfuse import schema  # noqa: E402

DEFAULT_CONFIG = str(REPO / "configs" / "paper.py")
# Defined once for the benchmarks that take it (long_drive, log_training).
HOURS = flags.DEFINE_float("hours", 2.0, "hours of driving (long_drive) or of logs to "
                           "write and train on (log_training)")


def load_config(spec: str, model: bool = False) -> ml_collections.ConfigDict:
    """The configuration a ``configs/*.py`` file's ``get_config()`` returns, loaded as
    ``ml_collections.config_flags`` loads ``--config`` (``train.py``'s flag): ``spec`` is
    a path, optionally ``path:argument`` for a parameterised ``get_config(argument)``.

    Args:
      spec: the config file (and argument).
      model: return only the model config (``config.model``, what
        :func:`jaxfuse.nets.make_model` takes).

    Raises:
      FileNotFoundError: no file at the path (config_flags would defer this error).
    """
    path = spec.split(":", 1)[0]
    if not Path(path).is_file():
        raise FileNotFoundError(f"--config: no config file at {path!r}")
    # train.py's own flag, on a private flag registry, blind to the script's command line
    # (the flag would otherwise read its --config overrides from sys.argv).
    registry = flags.FlagValues()
    holder = config_flags.DEFINE_config_file("config", spec, "Configuration file.",
                                             flag_values=registry, lock_config=False,
                                             sys_argv=sys.argv[:1])
    registry.mark_as_parsed()
    config = holder.value
    return config.model if model else config


def synthetic_cycles(num_cycles: int, r: int, batch: int | None = None, seed: int = 0,
                     latency: float = 0.08) -> schema.Cycles:
    """Plausible filter inputs of the right shapes (numpy), within the validation's
    physical limits: ~10 m/s, small IMU noise, 10 ms steps, RTK-fixed fixes from 15
    satellites, each ``latency`` s old. Values do not change the timing.

    Args:
      num_cycles: N; r: predictions per cycle; batch: a leading ``[B]`` axis, or None.
      seed: numpy seed.
      latency: every fix's age, s (``GnssEpochs.latency``).
    """
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    imu = rng.normal(0, 0.1, (*lead, num_cycles, r, schema.IMU_DIM)).astype(np.float32)
    chassis = rng.normal(0, 1, (*lead, num_cycles, r, schema.CHASSIS_DIM)).astype(np.float32)
    chassis[..., : schema.CHASSIS_STEERING] += 10.0  # speed and wheel speeds, m/s
    chassis[..., schema.CHASSIS_STATIONARY] = 0.0
    chassis[..., schema.CHASSIS_YAW_RATE] = imu[..., schema.IMU_GZ]
    dt = np.full((*lead, num_cycles, r), 0.01, np.float32)
    epochs = (*lead, num_cycles)
    gnss = schema.GnssEpochs(
        z=rng.normal(0, 1, (*epochs, 4)).astype(np.float32),
        std=np.ones((*epochs, 4), np.float32),
        num_satellites=np.full(epochs, 15.0, np.float32),
        dop=np.ones(epochs, np.float32),
        solution_type=np.full(epochs, int(schema.SolutionType.RTK_FIXED), np.int32),
        available=np.ones(epochs, bool),
        latency=np.full(epochs, latency, np.float32),
    )
    return schema.Cycles(schema.SensorFrames(imu, chassis, dt), gnss)


def timed(fn: Callable[[], Any], repeats: int,
          wait: Callable[[Any], Any] = jax.block_until_ready) -> np.ndarray:
    """Seconds of each of ``repeats`` calls of ``fn``; ``wait(result)`` runs inside the
    timed span (default: ``jax.block_until_ready``, so asynchronous dispatch is timed to
    the finished result; for torch, a function that synchronises its device)."""
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        wait(fn())
        times[i] = time.perf_counter() - start
    return times


def timed_once(fn: Callable[[], Any],
               wait: Callable[[Any], Any] = jax.block_until_ready) -> tuple[Any, float]:
    """(``fn()``'s result, the seconds it took): a first call or a compile."""
    start = time.perf_counter()
    result = fn()
    wait(result)
    return result, time.perf_counter() - start


def summary_ms(seconds: np.ndarray) -> dict[str, float]:
    """Median and 90th percentile of times in seconds, as milliseconds."""
    return {"median_ms": float(np.median(seconds) * 1e3),
            "p90_ms": float(np.percentile(seconds, 90) * 1e3)}


def environment(torch_device=None) -> dict:
    """The machine and versions a result was measured on: jax's device, backend and
    device count, versions, cores and XLA flags; torch's version, threads and device too
    when ``torch_device`` is given."""
    env = {
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "device_count": jax.device_count(),
        "jax_version": jax.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    if torch_device is not None:
        import torch

        env |= {"torch_version": torch.__version__, "torch_threads": torch.get_num_threads(),
                "torch_device": str(torch_device)}
    return env


def torch_available() -> bool:
    """Whether torch is importable (the PyTorch reference's rows run only then)."""
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def _plain(value):
    """numpy scalars and arrays as JSON values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: str | os.PathLike | None, payload: dict, indent: int | None = 2) -> None:
    """Write ``payload`` as JSON to ``path`` (nothing when ``path`` is None)."""
    if path is not None:
        Path(path).write_text(json.dumps(payload, indent=indent, default=_plain))
