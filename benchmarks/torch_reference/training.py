"""The losses and one training step in PyTorch (``jaxfuse.losses``, ``jaxfuse.training``).

The loss is ``training.batch_loss``'s: the relative, validity, absolute and gain terms with
the config's weights. The validity term counts the usable epochs only (``schema.usable``:
a message whose flags do not deny its geometry) and labels each fix against the truth
when it was measured (``schema.fix_truth``); the gain term supervises each gain on the
validity of the measurement its update used (the fix's components, or the chassis speed),
per measured component, or the position's on the one-step gain (``loss.gain_target``).
The step is the filter in training mode (dropout on), the loss, backward, global-norm
clipping and AdamW with the warm-up cosine schedule of ``training.make_optimizer``.
jaxfuse's trainer also randomises the receiver's reports (``jaxfuse.augment``) before each
step; this step does not, so compare it with ``training.make_train_step(..., augment_config=None)``.
"""

from __future__ import annotations

import math

import ml_collections
import torch
import torch.nn.functional as F

from jaxfuse import filter as jf
from jaxfuse import losses, schema

from .model import TorchFusionModel, init_carry, run, state_at_fix, state_difference, usable


def _huber(error: torch.Tensor, delta: float) -> torch.Tensor:
    """optax.huber_loss, written as optax writes it (so its gradient is the same)."""
    abs_error = error.abs()
    quadratic = torch.clamp_max(abs_error, delta)
    return 0.5 * quadratic**2 + delta * (abs_error - quadratic)


def _weighted_huber(error, weights, delta: float) -> torch.Tensor:
    return (error.new_tensor(tuple(weights)) * _huber(error, delta)).sum(-1)


def validity_labels(z: torch.Tensor, truth: torch.Tensor, thresholds) -> torch.Tensor:
    """``losses.validity_labels``: ``[..., N, 3]`` in {0, 1}; a NaN component is invalid."""
    error = state_difference(z, truth)
    magnitudes = torch.stack(
        [torch.hypot(error[..., 0], error[..., 1]), error[..., 2].abs(), error[..., 3].abs()],
        dim=-1,
    )
    return (magnitudes < z.new_tensor(tuple(thresholds))).float()


def fix_truth(drive: schema.Drive) -> torch.Tensor:
    """``schema.fix_truth``: the true state when each epoch's fix was measured
    (``gnss.latency`` before the epoch, interpolated as :func:`state_at_fix`), ``[B, N, 4]``."""
    batch, steps, _ = drive.truth.shape
    num_epochs = drive.gnss.available.shape[-1]
    r = steps // num_epochs
    truth = drive.truth.reshape(batch, num_epochs, r, schema.STATE_DIM)
    starts = torch.cat([drive.initial_state[:, None], truth[:, :-1, -1]], dim=1)
    dt = drive.frames.dt.reshape(batch, num_epochs, r)
    return state_at_fix(starts, truth, dt, drive.gnss.latency)


def segment_losses(out: jf.FilterOutputs, drive: schema.Drive, config,
                   start_state: torch.Tensor | None = None) -> losses.LossTerms:
    """``losses.total_loss`` of each segment of a batch: every term ``[B]``.

    Args:
      out: the filter's outputs, predicted ``[B, N, R, 4]``, updated ``[B, N, 4]``,
        validity_logits ``[B, N, 3]``, gain ``[B, N, 4]``, measurement ``[B, N, 4]`` (the
        z of each update, NaN where nothing was measured: the gains are supervised on
        its validity, per measured component).
      drive: the batch (torch tensors, truth ``[B, T, 4]``).
      config: ``config.loss``.
      start_state: ``[B, 4]`` the states the filters started from (default: the truth,
        ``drive.initial_state``).
    """
    batch, num_cycles, r, _ = out.predicted.shape
    first = drive.initial_state if start_state is None else start_state
    predicted = out.predicted.reshape(batch, num_cycles * r, schema.STATE_DIM)
    # Each cycle's first prediction steps from the previous update (or the start state).
    cycle_start = torch.cat([first[:, None], out.updated[:, :-1]], dim=1)
    start = torch.cat([cycle_start[:, :, None], out.predicted[:, :, :-1]], dim=2)
    start = start.reshape(batch, num_cycles * r, schema.STATE_DIM)
    truth_before = torch.cat([drive.initial_state[:, None], drive.truth[:, :-1]], dim=1)
    error = state_difference(
        state_difference(predicted, start), state_difference(drive.truth, truth_before)
    )
    relative = _weighted_huber(error, config.alpha, config.huber_delta).sum(-1)

    truth_at_epochs = drive.truth[:, r - 1 :: r]
    # Each fix against the truth when it was measured, the updates against it at the epoch.
    truth_at_fixes = fix_truth(drive)
    labels = validity_labels(drive.gnss.z, truth_at_fixes, config.validity_thresholds)
    # Fixes whose flags deny their geometry are skipped by the filter like missing epochs.
    counted = usable(drive.gnss)
    logits = out.validity_logits
    ce = -(labels * F.logsigmoid(logits) + (1.0 - labels) * F.logsigmoid(-logits)).sum(-1)
    validity = torch.where(counted, ce, 0.0).sum(-1)
    absolute = _weighted_huber(
        state_difference(out.updated, truth_at_epochs), config.beta, config.huber_delta
    ).sum(-1)

    # The targets are comparisons: no gradient flows through them.
    measurement = out.measurement.detach()
    measured_labels = validity_labels(measurement, truth_at_fixes, config.validity_thresholds)
    target = torch.stack([measured_labels[..., 0], measured_labels[..., 0],
                          measured_labels[..., 1], measured_labels[..., 2]], -1)
    gain_weight = torch.as_tensor(config.gain_weight, dtype=target.dtype).broadcast_to(4)
    weight = torch.where(torch.isfinite(measurement), gain_weight, 0.0)
    if config.gain_target == "one_step":
        one_step, epoch_weight = one_step_position_gain(
            out.predicted.detach(), cycle_start.detach(), measurement, truth_at_epochs,
            drive, config.one_step_scale)
        target = torch.cat([one_step[..., None].expand(*one_step.shape, 2), target[..., 2:]], -1)
        weight = torch.cat([weight[..., :2] * epoch_weight[..., None], weight[..., 2:]], -1)
    w = torch.clamp(out.gain, 1e-6, 1.0 - 1e-6)
    gain_ce = -(target * torch.log(w) + (1.0 - target) * torch.log1p(-w))
    gain = (weight * gain_ce).sum((-2, -1))
    total = (
        config.relative_weight * relative
        + config.validity_weight * validity
        + config.absolute_weight * absolute
        + gain
    )
    return losses.LossTerms(total, relative, validity, absolute, gain)


def one_step_position_gain(predicted, cycle_start, measurement, truth_at_epochs,
                           drive: schema.Drive, scale: float):
    """``losses.one_step_position_gain`` of each epoch, with the reference the update used
    (the prediction at the fix's measurement time): (w* ``[B, N]``, weight ``[B, N]``)."""
    batch, num_cycles, r, _ = predicted.shape
    reference = state_at_fix(cycle_start, predicted,
                             drive.frames.dt.reshape(batch, num_cycles, r), drive.gnss.latency)
    innovation = measurement[..., :2] - reference[..., :2]
    measured = torch.isfinite(innovation).all(-1)
    innovation = torch.where(measured[..., None], innovation, 0.0)
    squared = (innovation**2).sum(-1)
    d = truth_at_epochs[..., :2] - predicted[:, :, -1, :2]
    target = (d * innovation).sum(-1) / torch.clamp_min(squared, 1e-12)
    weight = torch.clamp_max(squared / scale**2, 1.0)
    return torch.where(measured, target, 0.0), torch.where(measured, weight, 0.0)


def drive_cycles(drive: schema.Drive) -> schema.Cycles:
    """Frames ``[B, T, C]`` as cycles ``[B, N, R, C]`` (views; ``schema.drive_cycles``)."""
    num_epochs = drive.gnss.available.shape[-1]
    frames = schema.SensorFrames(
        *(a.unflatten(1, (num_epochs, a.shape[1] // num_epochs)) for a in drive.frames)
    )
    return schema.Cycles(frames, drive.gnss)


def batch_loss(tm: TorchFusionModel, batch: schema.Drive, config,
               starts: torch.Tensor | None = None) -> losses.LossTerms:
    """Mean loss terms over a batch of segments (``training.batch_loss``), in ``tm``'s mode.

    Args:
      tm: the model.
      batch: segments of torch tensors with a leading ``[B]`` axis (see ``to_torch``).
      config: ``config.loss``.
      starts: ``[B, 4]`` the filters' initial states (default: the truth,
        ``batch.initial_state``).
    """
    starts = batch.initial_state if starts is None else starts
    carry = init_carry(tm, starts)
    _, out = run(tm, carry, drive_cycles(batch))
    return losses.LossTerms(*(t.mean() for t in segment_losses(out, batch, config, starts)))


def learning_rate(train_config: ml_collections.ConfigDict, total_steps: int, step: int) -> float:
    """The rate of ``training.make_optimizer``'s schedule at ``step`` (from 0): linear
    warm-up from 0, then cosine decay to 1 % of the peak at ``total_steps``."""
    peak = train_config.learning_rate
    warmup = min(train_config.warmup_steps, max(total_steps - 1, 1))
    decay_steps = max(total_steps, 2)
    if step < warmup:
        return peak * step / warmup
    alpha = 1e-2
    t = min(step - warmup, decay_steps - warmup)
    return peak * ((1.0 - alpha) * 0.5 * (1.0 + math.cos(math.pi * t / (decay_steps - warmup)))
                   + alpha)


def make_optimizer(trained: list[torch.Tensor], train_config: ml_collections.ConfigDict):
    """AdamW with optax.adamw's defaults; both decay as p -= lr * (adam + wd * p). The
    rate is set before each step by :func:`apply_gradients`."""
    return torch.optim.AdamW(trained, lr=train_config.learning_rate, betas=(0.9, 0.999),
                             eps=1e-8, weight_decay=train_config.weight_decay)


def apply_gradients(optimizer: torch.optim.Optimizer, train_config: ml_collections.ConfigDict,
                    total_steps: int, step: int) -> None:
    """``training.make_optimizer``'s chain on the gradients in ``.grad``: global-norm
    clipping, then AdamW at the schedule's rate for ``step`` (from 0)."""
    trained = [p for group in optimizer.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(trained, train_config.grad_clip_norm)
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(train_config, total_steps, step)
    optimizer.step()


def make_train_step(tm: TorchFusionModel, train_config: ml_collections.ConfigDict,
                    loss_config: ml_collections.ConfigDict, total_steps: int):
    """``train_step(batch) -> LossTerms`` (detached): one step on a batch of segments
    (``training.make_train_step`` without augmentation), dropout on.

    Args:
      tm: the model; its weights are updated in place.
      train_config: ``config.train`` (learning_rate, warmup_steps, weight_decay,
        grad_clip_norm).
      loss_config: ``config.loss``.
      total_steps: the schedule's length.
    """
    optimizer = make_optimizer([p for p in tm.parameters() if p.requires_grad], train_config)
    step = 0

    def train_step(batch: schema.Drive) -> losses.LossTerms:
        nonlocal step
        tm.train()
        optimizer.zero_grad(set_to_none=True)
        terms = batch_loss(tm, batch, loss_config)
        terms.total.backward()
        apply_gradients(optimizer, train_config, total_steps, step)
        step += 1
        return losses.LossTerms(*(t.detach() for t in terms))

    return train_step
