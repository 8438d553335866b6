"""Fit the tuned EKF's noise parameters by gradient descent on the training split.

``python -m jaxfuse.baselines.fit_ekf --out PATH.json [--config configs/default.py]``

The EKF is differentiable JAX, so its noise parameters are fitted like a network: Adam
(optax, cosine-decayed rate) on the learned model's absolute loss (``eq:loss_abs``,
:func:`jaxfuse.losses.absolute_loss` with ``config.loss.beta``, and the EKF's own Huber delta
``config.baselines.ekf_huber_delta``: :func:`ekf_loss_config`) of the EKF's updates against
the truth at each epoch, averaged over epochs and segments. The
hard gate has no gradient, so fitting uses the soft gate of :mod:`jaxfuse.baselines.ekf`
(``gate_softness``); evaluation uses the hard one. Fitted: the process noise, the fallback
std (for receivers reporting none), the chassis-speed stand-in's std, the floor and
inflation per solution type (UNKNOWN included), and the adaptive noise estimate's time
constant, prior weight and floor (receivers reporting no std); the gate thresholds
(chi-square(1) 99.9 %), the switches and the initial covariance stay fixed. Minibatches
alternate between the train_long and train_short splits, each drawn in shuffled epochs
(:func:`jaxfuse.batching.minibatch`), so the fit is reproducible from the command. The
result is JSON (:func:`ekf.save_params`) with the loss history in its metadata.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import flags

from jaxfuse import batching, cli, losses, schema, training_data
from jaxfuse.baselines import ekf, load_split

FITTED = ("log_process_std", "log_fallback_std", "log_floor", "log_inflation",
          "log_chassis_speed_std", "log_adaptive_epochs", "log_adaptive_prior",
          "log_adaptive_floor")


class FitSettings(NamedTuple):
    """Fitting settings (CPU-sized)."""

    steps: int = 150
    batch_size: int = 32
    learning_rate: float = 0.05
    gate_softness: float = 1.0
    seed: int = 0


def ekf_loss_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of ``config.loss`` with the tuned EKF's Huber delta
    (``config.baselines.ekf_huber_delta``): the delta that fits the EKF best is not the
    learned filter's (README, "Where this reimplementation departs from the paper")."""
    loss = config.loss.copy_and_resolve_references()
    loss.huber_delta = config.baselines.ekf_huber_delta
    return loss


def make_loss(loss_config: ml_collections.ConfigDict, gate_softness: float | None):
    """``loss(params, drive) -> scalar``: mean absolute loss per epoch over a batch (the
    fix latency is each epoch's ``gnss.latency``, compensated as ``params`` says)."""
    beta = jnp.asarray(loss_config.beta, jnp.float32)

    def one(params, initial_state, cycles, truth):
        carry = ekf.init_carry(params, initial_state)
        _, out = ekf.run(params, carry, cycles, gate_softness=gate_softness)
        return losses.absolute_loss(out.updated, truth, beta, loss_config.huber_delta).mean()

    def loss(params, drive):
        cycles = schema.drive_cycles(drive)
        truth = schema.epoch_truth(drive)
        per_segment = jax.vmap(one, in_axes=(None, 0, 0, 0))(
            params, drive.initial_state, cycles, truth
        )
        return per_segment.mean()

    return loss


def fit(
    drives: Sequence[schema.Drive],
    loss_config: ml_collections.ConfigDict,
    settings: FitSettings,
    initial: ekf.EkfParams | None = None,
    log_every: int = 10,
) -> tuple[ekf.EkfParams, list[tuple[int, float]]]:
    """Adam on the soft-gated loss, minibatches alternating over ``drives``.

    Args:
      drives: batched drives (leading segment axis); each may have its own length, and
        within one the segments may come from different receivers (their std, flags and
        latency are data).
      loss_config: ``config.loss``.
      settings: :class:`FitSettings`.
      initial: starting params (default :func:`ekf.tuned_initial_params`).
      log_every: record the mean loss every this many steps.

    Returns:
      (fitted params, [(step, mean soft-gated loss over the last ``log_every`` steps)]).
    """
    params = ekf.tuned_initial_params() if initial is None else initial
    loss = make_loss(loss_config, settings.gate_softness)
    # Cosine decay: minibatch losses are noisy (a tunnel or an outlier in one batch), and
    # the decay lets the last steps settle instead of ending on one batch's kick.
    optimizer = optax.adam(optax.cosine_decay_schedule(settings.learning_rate, settings.steps))
    opt_state = optimizer.init(params)

    @jax.jit
    def step(params, opt_state, drive):
        value, grads = jax.value_and_grad(loss)(params, drive)
        grads = grads._replace(
            **{f: jnp.zeros_like(g) for f, g in grads._asdict().items() if f not in FITTED}
        )
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    history, running = [], []
    for i in range(1, settings.steps + 1):
        which, visit = (i - 1) % len(drives), (i - 1) // len(drives)
        drive = drives[which]
        pick = batching.minibatch(settings.seed, which, visit, drive.initial_state.shape[0],
                                  settings.batch_size)
        batch = jax.tree.map(lambda a, pick=pick: jnp.asarray(a[pick]), drive)
        params, opt_state, value = step(params, opt_state, batch)
        running.append(float(value))
        if i % log_every == 0 or i == settings.steps:
            history.append((i, float(np.mean(running))))
            running = []
    return params, history


_GATE_SOFTNESS = flags.DEFINE_float(
    "gate_softness", None, f"soft-gate temperature (default {FitSettings().gate_softness})")
cli.uses(cli.CONFIG, cli.OUT, cli.CACHE_DIR, cli.SEGMENTS, cli.STEPS, cli.BATCH_SIZE,
         cli.LEARNING_RATE, cli.SEED, cli.LOGS)


def main(argv):
    """Fit on the training splits of ``--config`` and write ``--out``; with ``--logs``, on
    the segments ``train.py --logs`` trains the learned filter on (the same windows and
    simulator share, :func:`jaxfuse.training_data.baseline_drives`; the drives are cached
    in ``CACHE_DIR/logs``).

    Defaults: ``--steps`` ``config.baselines.ekf_fit_steps``, ``--seed`` ``config.seed``
    (as the main job fits), the rest :class:`FitSettings`'; ``--segments``: all.
    """
    del argv
    cli.require(cli.OUT)
    config = cli.config_or("default")
    default = FitSettings()
    settings = FitSettings(
        steps=cli.value_or(cli.STEPS, config.baselines.ekf_fit_steps),
        batch_size=cli.value_or(cli.BATCH_SIZE, default.batch_size),
        learning_rate=cli.value_or(cli.LEARNING_RATE, default.learning_rate),
        gate_softness=cli.value_or(_GATE_SOFTNESS, default.gate_softness),
        seed=cli.value_or(cli.SEED, config.seed),
    )
    start = time.time()
    if cli.LOGS.value:
        config.logs.train = tuple(cli.LOGS.value)
        drives = training_data.baseline_drives(config, Path(cli.CACHE_DIR.value) / "logs")
    else:
        drives = [load_split(config.data, split, cli.CACHE_DIR.value, cli.SEGMENTS.value)
                  for split in ("train_long", "train_short")]
    loss_config = ekf_loss_config(config)
    params, history = fit(drives, loss_config, settings)
    for step_, value in history:
        print(f"step {step_:4d}  loss {value:.4f}")
    evaluation = drives[0]
    before = float(jax.jit(make_loss(loss_config, None))(ekf.paper_params(), evaluation))
    after = float(jax.jit(make_loss(loss_config, None))(params, evaluation))
    print(f"hard-gate loss on train_long: paper {before:.4f}, tuned {after:.4f}")
    metadata = {
        "settings": settings._asdict(), "huber_delta": loss_config.huber_delta,
        "loss": history, "wall_s": time.time() - start,
        "train_long_loss": {"paper": before, "tuned": after},
    }
    ekf.save_params(params, cli.OUT.value, metadata)
    print(f"wrote {cli.OUT.value} after {metadata['wall_s']:.0f} s")


if __name__ == "__main__":
    cli.run(main)
