"""Baselines behind one interface: GNSS, the paper's EKF, the tuned EKF and Agrobot.

Every method is a :class:`Method`: pure ``init_carry(params, initial_state [4]) -> carry``
and ``run(params, carry, cycles) -> (carry, outputs)`` for one vehicle, one ``lax.scan``
over cycles of R predictions and one update, with ``outputs.predicted [N, R, 4]`` and
``outputs.updated [N, 4]`` like :class:`jaxfuse.schema.Estimates`. Evaluation loops over
methods with :func:`run_method` and :func:`jaxfuse.metrics.compute_metrics`, no special
cases: ``has_heading`` says whether a heading RMSE means anything.

Constructors: ``gnss.method()``, ``ekf.paper_method()``, ``ekf.tuned_method(params)`` and
``agrobot.method(params)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxfuse import schema


class Method(NamedTuple):
    """A localisation method with the filter's signature.

    Attributes:
      name: the row label in tables.
      params: its parameters (a pytree, or None).
      init_carry: ``(params, initial_state [4]) -> carry``.
      run: ``(params, carry, cycles) -> (carry, outputs)``, one vehicle.
      has_heading: False when the method estimates no heading (its psi is a placeholder).
    """

    name: str
    params: Any
    init_carry: Callable
    run: Callable
    has_heading: bool = True


def run_method(method: Method, drive: schema.Drive) -> schema.Estimates:
    """Run a method on a batched drive (leading segment axis), jitted and vmapped.

    Args:
      method: a :class:`Method`.
      drive: a drive with arrays ``[B, ...]``.

    Returns:
      :class:`jaxfuse.schema.Estimates` with ``predicted [B, N, R, 4]``,
      ``updated [B, N, 4]``.
    """

    def one(params, initial_state, cycles):
        _, outputs = method.run(params, method.init_carry(params, initial_state), cycles)
        return schema.Estimates(outputs.predicted, outputs.updated)

    drive = schema.validate_drive(drive)
    batched = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    cycles = jax.tree.map(jnp.asarray, schema.drive_cycles(drive))
    return batched(method.params, jnp.asarray(drive.initial_state), cycles)


def load_split(data_config, split: str, cache_dir: str, count: int | None = None):
    """A simulator split (cached on disk), optionally its first ``count`` segments.

    Used by the baselines' commands; imports the simulator lazily (baselines themselves
    depend on schema and physics only).
    """
    from jaxfuse.sim import datasets

    drive = datasets.load_or_generate(data_config, split, cache_dir)
    if count is not None:
        drive = jax.tree.map(lambda a: a[:count], drive)
    return drive


__all__ = ["Method", "load_split", "run_method"]
