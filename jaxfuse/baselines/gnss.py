"""The raw GNSS baseline: the receiver's output at each epoch, held between epochs.

This is what the paper's "GNSS" row measures, failures included: every message the
receiver sends is taken as it is (whatever its solution type), and nothing smooths it.
Between epochs, and through epochs with no message, the last fix is held; a component
the receiver did not measure (NaN, e.g. no dual-antenna heading) is held from its last
valid value. Before the first fix arrives the estimate is the initial state (the truth at
the first frame, which every method starts from).

The method has no parameters (``params`` is ignored; pass ``None``). Its carry is the
held state ``[4]``.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxfuse import schema
from jaxfuse.baselines import Method


def init_carry(params: None, initial_state: chex.Array) -> chex.Array:
    """The held state before any fix: ``initial_state`` ``[4]``."""
    del params
    return jnp.asarray(initial_state, jnp.float32)


def cycle(
    params: None, carry: chex.Array, inputs: schema.Cycles
) -> tuple[chex.Array, schema.Estimates]:
    """One cycle: the R predictions hold the last fix; the update takes the new one.

    Args:
      params: unused.
      carry: ``[4]`` the held state.
      inputs: frames ``[R, ...]`` (only their count is used) and one epoch.

    Returns:
      (the new held state, :class:`jaxfuse.schema.Estimates` of this cycle: predicted
      ``[R, 4]``, updated ``[4]``).
    """
    del params
    num_steps = inputs.frames.dt.shape[-1]
    gnss = inputs.gnss
    fresh = gnss.available & jnp.isfinite(gnss.z)
    held = jnp.where(fresh, gnss.z, carry)
    predicted = jnp.broadcast_to(carry, (num_steps, schema.STATE_DIM))
    return held, schema.Estimates(predicted=predicted, updated=held)


def run(
    params: None, carry: chex.Array, cycles: schema.Cycles
) -> tuple[chex.Array, schema.Estimates]:
    """The held receiver output over N cycles of one vehicle, one ``lax.scan``.

    Args:
      params: unused.
      carry: from :func:`init_carry`.
      cycles: frames ``[N, R, ...]``, epochs ``[N, ...]``.

    Returns:
      (the last held state, :class:`jaxfuse.schema.Estimates` with a leading ``[N]``).
    """
    chex.assert_rank(cycles.frames.dt, 2)
    return jax.lax.scan(lambda c, x: cycle(params, c, x), carry, cycles)


def method() -> Method:
    """The GNSS row as a :class:`jaxfuse.baselines.Method`."""
    return Method("GNSS", None, init_carry, run)
