"""A PyTorch reference of jaxfuse's learned filter, for timing it against the JAX version.

    python benchmarks/torch_reference.py [--config configs/paper.py]

prints the equality check of this module against jaxfuse at the config's sizes.

The same model as :class:`jaxfuse.nets.FusionModel` driven by :func:`jaxfuse.filter.cycle`,
in eager PyTorch (float32): MotionNet (seven hidden layers, the motion feature Q tapped
before its dropout, zero-initialised output), MeasurementNet (four dense layers and an
LSTM cell), the MeasurementClassifier, FusionNet (encoder, LSTM cell, decoder, output
starting at ``gain_logit_init``), the fixed input scales, the GNSS quality inputs with
their presence flags, the control u = [chassis speed, chassis forward acceleration, IMU
yaw rate], the closed-form rollout of ``eq:pred_ctra``, the carried window of the last m
motion features, the delayed-fix comparison (``gnss_delay_steps`` before the epoch), the
normalised innovation and the gated update, with the same handling of absent data
(skipped epochs hold both LSTMs, NaN components of z give zero innovation). It mirrors
the filter's computation and takes its inputs as given: host-side checks that jaxfuse's
entry points run before the jitted filter are not repeated here.

* :func:`from_jaxfuse` builds the torch model and copies a jaxfuse ``params`` pytree into
  it (a Dense kernel ``[in, out]`` is a Linear weight ``[out, in]``; jaxfuse's
  ``FusedLSTMCell`` stacks its gates in the order i, f, g, o of ``torch.nn.LSTMCell``,
  with the same equations and one bias: it becomes ``bias_hh`` and ``bias_ih`` stays zero
  and frozen).
* :func:`make_step` is the streaming step (one cycle, R predictions and one update, batch
  1, evaluation mode); :func:`make_run` runs many cycles in a Python loop.
* :func:`make_train_step` is one training step on a batch of segments: the filter in
  training mode (dropout on), :func:`batch_loss` (``jaxfuse.training.batch_loss``: the
  relative, validity, absolute and gain terms with the config's weights), backward,
  global-norm clipping and AdamW with the warm-up cosine schedule of
  ``jaxfuse.training.make_optimizer``.
* :func:`check_equality` and :func:`check_loss_equality` run the same inputs through
  jaxfuse and this module with copied weights and return the largest differences.

Where it differs from jaxfuse, and why:

* Like jaxfuse, :func:`run` computes what depends on no carried state (MotionNet, the
  GNSS quality inputs) for all cycles in one batched call before the recurrent loop;
  FusionNet's encoder stays one Linear over [R_n, window, tilde r_n], which jaxfuse holds
  as two blocks of the same matrix (:func:`load_params` joins them). The results are the
  same.
* Dropout draws its own masks (torch's generator, not jax's bytes): the same rate
  (rounded to 1/256 as ``nets.ByteDropout`` does) and scaling, different samples, so
  training steps agree in distribution, not bit for bit.
* Clipping uses ``torch.nn.utils.clip_grad_norm_``, which scales by max / (norm + 1e-6)
  where optax scales by max / norm: a relative difference of 1e-6 / norm in the clipped
  gradient. Everything else in the loss and the optimiser is the same formula.

Tensors are ``[..., R, C]`` for one cycle and ``[..., N, R, C]`` for many, where the leading
``...`` is nothing (one vehicle) or ``[B]`` (a batch; torch's LSTM cells take at most one
batch axis), as in :mod:`jaxfuse.schema`; the jaxfuse NamedTuples (``SensorFrames``,
``GnssEpochs``, ``CycleInputs``, ``FilterCarry``, ``FilterOutputs``, ``LossTerms``) hold
torch tensors here. Units are jaxfuse's (SI).
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import latency

from jaxfuse import filter as jf
from jaxfuse import losses, nets, schema, training

_HEADING = 3
# I_g: satellites, 4 log std, DOP (each with a presence flag), the solution type one-hot,
# which components of z are present, and the message flag.
GNSS_INPUT_DIM = 2 + 2 * schema.STATE_DIM + 2 + schema.NUM_SOLUTION_TYPES + schema.STATE_DIM + 1


def default_device() -> torch.device:
    """CUDA when this torch build sees a GPU, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels (CUDA runs asynchronously), so a timer sees finished work."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def to_torch(tree, device: torch.device | str = "cpu"):
    """Every array leaf of a pytree (numpy or jax) as a torch tensor with the same dtype."""
    # A copy: jax arrays read back as read-only numpy, which torch will not share.
    return jax.tree.map(lambda a: torch.as_tensor(np.array(a), device=device), tree)


def to_numpy(tree):
    """Every torch tensor leaf of a pytree as a numpy array."""
    return jax.tree.map(lambda t: t.detach().cpu().numpy(), tree)


# --- jaxfuse.physics and jaxfuse.schema ---------------------------------------------------


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles (rad) wrapped to [-pi, pi), any shape (``physics.wrap_angle``; torch's
    remainder is the floored one, like jnp's ``%``)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def _with_wrapped_heading(state_like: torch.Tensor) -> torch.Tensor:
    return torch.cat([state_like[..., :_HEADING], wrap_angle(state_like[..., _HEADING:])], -1)


def state_difference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """pi(X_a, X_b): ``[..., 4]`` differences, heading wrapped (``physics.state_difference``)."""
    return _with_wrapped_heading(a - b)


def rollout(state: torch.Tensor, u: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """R motion steps in closed form (``physics.rollout``).

    Args:
      state: ``[..., 4]`` state before the window (m, m, m/s, rad).
      u: ``[..., R, 3]`` controls [v, a, omega] (m/s, m/s^2, rad/s).
      dt: ``[..., R]`` seconds.

    Returns:
      ``[..., R, 4]`` the state after each step, heading wrapped.
    """
    speed = state[..., 2:3] + torch.cumsum(u[..., 1] * dt, dim=-1)
    heading = state[..., 3:4] + torch.cumsum(u[..., 2] * dt, dim=-1)
    heading_before = torch.cat([state[..., 3:4], heading[..., :-1]], dim=-1)
    travel = u[..., 0] * dt
    x = state[..., 0:1] + torch.cumsum(torch.cos(heading_before) * travel, dim=-1)
    y = state[..., 1:2] + torch.cumsum(torch.sin(heading_before) * travel, dim=-1)
    return torch.stack([x, y, speed, wrap_angle(heading)], dim=-1)


def gated_update(x_pred: torch.Tensor, o: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """X_upd = X_pred + sigmoid(o) r, heading wrapped (``physics.gated_update``), ``[..., 4]``."""
    return _with_wrapped_heading(x_pred + torch.sigmoid(o) * r)


def control_from_frames(frames: schema.SensorFrames) -> torch.Tensor:
    """u = [chassis speed, chassis forward acceleration, IMU gz], ``[..., R, 3]``."""
    return torch.stack(
        [
            frames.chassis[..., schema.CHASSIS_SPEED],
            frames.chassis[..., schema.CHASSIS_ACCEL_FORWARD],
            frames.imu[..., schema.IMU_GZ],
        ],
        dim=-1,
    )


def state_at_fix(predicted: torch.Tensor, delay_steps: int) -> torch.Tensor:
    """The prediction ``delay_steps`` before the epoch's step: ``[..., R, 4]`` -> ``[..., 4]``."""
    r = predicted.shape[-2]
    if not 0 <= delay_steps < r:
        raise ValueError(f"delay_steps: expected 0 <= delay < R = {r}, got {delay_steps}")
    return predicted[..., r - 1 - delay_steps, :]


def _present(value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    present = torch.isfinite(value)
    return torch.where(present, value, 0.0), present.float()


def gnss_quality_inputs(gnss: schema.GnssEpochs, solution_types: torch.Tensor) -> torch.Tensor:
    """I_g (``nets.gnss_quality_inputs``), ``[..., GNSS_INPUT_DIM]`` (22) from epochs ``[...]``.

    Args:
      gnss: epochs of torch tensors.
      solution_types: ``[NUM_SOLUTION_TYPES]`` arange; comparing with it is jax's
        ``one_hot``, whose row for UNKNOWN (-1) is all zeros.
    """
    # jaxfuse's own input scales, so the two cannot drift apart.
    sats, sats_present = _present(gnss.num_satellites / nets._SATELLITE_SCALE)
    # torch.clamp_min keeps NaN, like jnp.maximum, so an unreported std stays absent.
    log_std, std_present = _present(torch.log10(torch.clamp_min(gnss.std, 1e-4)))
    dop, dop_present = _present(gnss.dop / nets._DOP_SCALE)
    solution = (gnss.solution_type[..., None] == solution_types).float()
    z_present = torch.isfinite(gnss.z).float()
    return torch.cat(
        [
            sats[..., None],
            sats_present[..., None],
            log_std,
            std_present,
            dop[..., None],
            dop_present[..., None],
            solution,
            z_present,
            gnss.available.float()[..., None],
        ],
        dim=-1,
    )


# --- jaxfuse.nets -------------------------------------------------------------------------


class MLP(nn.Module):
    """Linear -> ReLU -> Dropout per hidden layer; optionally also one hidden activation
    (before its dropout), as ``nets.MLP``."""

    def __init__(self, in_features: int, hidden, dropout: float, tap: int | None = None):
        super().__init__()
        widths = (in_features, *hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.dropout = nn.Dropout(round(dropout * 256) / 256)  # nets.ByteDropout's rate
        self.tap = tap

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        tapped = None
        for i, layer in enumerate(self.layers):
            x = torch.relu(layer(x))
            if i == self.tap:
                tapped = x
            x = self.dropout(x)
        return x, tapped


class MotionNet(nn.Module):
    """Normalised frames ``[..., 16]`` -> (delta u ``[..., 3]``, Q ``[..., F]``)."""

    def __init__(self, hidden, feature_layer: int, dropout: float):
        super().__init__()
        self.mlp = MLP(schema.IMU_DIM + schema.CHASSIS_DIM, hidden, dropout, tap=feature_layer)
        self.out = nn.Linear(hidden[-1], schema.CONTROL_DIM)
        nn.init.zeros_(self.out.weight)  # nets.MotionNet: the untrained model dead-reckons

    def forward(self, frame: torch.Tensor):
        x, q = self.mlp(frame)
        return self.out(x), q


def _lstm_cell(in_features: int, hidden: int) -> nn.LSTMCell:
    """jaxfuse's FusedLSTMCell as a torch cell: its only bias lives in ``bias_hh``; the
    input-side bias is kept at zero and frozen so training does not add a second one."""
    cell = nn.LSTMCell(in_features, hidden)
    with torch.no_grad():
        cell.bias_ih.zero_()
    cell.bias_ih.requires_grad_(False)
    return cell


def _lstm(cell: nn.LSTMCell, carry, x: torch.Tensor):
    """One step with a jaxfuse carry (c, h) (torch's cells take and return (h, c))."""
    c, h = carry
    h, c = cell(x, (h, c))
    return (c, h), h


class MeasurementNet(nn.Module):
    """Four dense layers and an LSTM cell: input ``[..., 38]`` -> R ``[..., Dm]``."""

    def __init__(self, in_features: int, hidden, lstm: int, dropout: float):
        super().__init__()
        self.mlp = MLP(in_features, hidden, dropout)
        self.cell = _lstm_cell(hidden[-1], lstm)

    def forward(self, carry, x: torch.Tensor):
        x, _ = self.mlp(x)
        return _lstm(self.cell, carry, x)


class MeasurementClassifier(nn.Module):
    """R ``[..., Dm]`` -> validity logits ``[..., 3]`` (position, speed, heading)."""

    def __init__(self, in_features: int, hidden: int):
        super().__init__()
        self.hidden = nn.Linear(in_features, hidden)
        self.out = nn.Linear(hidden, 3)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.hidden(feature)))


class FusionNet(nn.Module):
    """Encoder, LSTM cell, decoder and output: ``[..., Dm + m F + 4]`` -> o ``[..., 4]``."""

    def __init__(self, in_features: int, encoder: int, lstm: int, decoder, dropout: float,
                 gain_logit_init: float):
        super().__init__()
        self.encoder = MLP(in_features, (encoder,), dropout)
        self.cell = _lstm_cell(encoder, lstm)
        self.decoder = MLP(lstm, decoder, dropout)
        self.out = nn.Linear(decoder[-1], schema.STATE_DIM)
        nn.init.zeros_(self.out.weight)
        nn.init.constant_(self.out.bias, gain_logit_init)

    def forward(self, carry, x: torch.Tensor):
        x, _ = self.encoder(x)
        carry, h = _lstm(self.cell, carry, x)
        h, _ = self.decoder(h)
        return carry, self.out(h)


class TorchFusionModel(nn.Module):
    """The four networks, the fixed input scales and the filter's static settings.

    Attributes:
      frame_scale: ``[16]`` buffer, the IMU then chassis divisors.
      innovation_scale: ``[4]`` buffer, c of ``eq:inno`` (m, m, m/s, rad).
      motion_window: m, motion features FusionNet reads.
      gnss_delay_steps: the fix latency in prediction steps.
    """

    def __init__(self, model: nets.FusionModel):
        super().__init__()
        frame_dim = schema.IMU_DIM + schema.CHASSIS_DIM
        feature = model.motion_hidden[model.motion_feature_layer]
        self.motion_window = model.motion_window
        self.motion_feature_dim = feature
        self.gnss_delay_steps = model.gnss_delay_steps
        scales = (*model.imu_scale, *model.chassis_scale)
        self.register_buffer("frame_scale", torch.tensor(scales, dtype=torch.float32))
        self.register_buffer(
            "innovation_scale", torch.tensor(model.innovation_scale, dtype=torch.float32)
        )
        self.register_buffer("solution_types", torch.arange(schema.NUM_SOLUTION_TYPES))
        self.motion_net = MotionNet(model.motion_hidden, model.motion_feature_layer, model.dropout)
        self.measurement_net = MeasurementNet(frame_dim + GNSS_INPUT_DIM, model.measurement_hidden,
                                              model.measurement_lstm, model.dropout)
        self.classifier = MeasurementClassifier(model.measurement_lstm, model.classifier_hidden)
        self.fusion_net = FusionNet(
            model.measurement_lstm + model.motion_window * feature + schema.STATE_DIM,
            model.fusion_encoder,
            model.fusion_lstm,
            model.fusion_decoder,
            model.dropout,
            model.gain_logit_init,
        )

    def frame_inputs(self, imu: torch.Tensor, chassis: torch.Tensor) -> torch.Tensor:
        """imu ``[..., 6]`` and chassis ``[..., 10]`` divided by their scales, ``[..., 16]``."""
        return torch.cat([imu, chassis], dim=-1) / self.frame_scale

    def gnss_inputs(self, gnss: schema.GnssEpochs) -> torch.Tensor:
        return gnss_quality_inputs(gnss, self.solution_types)

    def measure(self, carry, x: torch.Tensor):
        """MeasurementNet and the classifier: (carry, R ``[..., Dm]``, logits ``[..., 3]``)."""
        carry, feature = self.measurement_net(carry, x)
        return carry, feature, self.classifier(feature)

    def fuse(self, carry, feature: torch.Tensor, window: torch.Tensor, r_tilde: torch.Tensor):
        """FusionNet on R ``[..., Dm]``, the window ``[..., m, F]`` and tilde r ``[..., 4]``."""
        x = torch.cat([feature, window.flatten(-2), r_tilde], dim=-1)
        return self.fusion_net(carry, x)


def _dense_layers(tm: TorchFusionModel) -> list[tuple[tuple[str, ...], nn.Linear]]:
    """(flax parameter path, Linear) of every Dense layer."""
    pairs = [(("motion_net", "MLP_0", f"Dense_{i}"), layer)
             for i, layer in enumerate(tm.motion_net.mlp.layers)]
    pairs.append((("motion_net", "Dense_0"), tm.motion_net.out))
    pairs += [(("measurement_net", "encoder", f"Dense_{i}"), layer)
              for i, layer in enumerate(tm.measurement_net.mlp.layers)]
    # flax names submodules in construction order, and nets.MeasurementClassifier writes
    # nn.Dense(3)(nn.relu(nn.Dense(hidden)(x))): the output layer is built first (Dense_0).
    pairs += [(("classifier", "Dense_1"), tm.classifier.hidden),
              (("classifier", "Dense_0"), tm.classifier.out)]
    pairs += [(("fusion_net", "decoder_mlp", f"Dense_{i}"), layer)
              for i, layer in enumerate(tm.fusion_net.decoder.layers)]
    pairs.append((("fusion_net", "output"), tm.fusion_net.out))
    return pairs


def _lstm_cells(tm: TorchFusionModel) -> list[tuple[tuple[str, ...], nn.LSTMCell]]:
    return [(("measurement_net", "cell"), tm.measurement_net.cell),
            (("fusion_net", "cell"), tm.fusion_net.cell)]


def _encoder_blocks(tm: TorchFusionModel) -> tuple[int, int]:
    """FusionNet's encoder reads [R_n, window, tilde r_n]; jaxfuse holds its kernel as the
    window block and the step block ([R_n, tilde r_n]): (width of R_n, of the window)."""
    return tm.measurement_net.cell.hidden_size, tm.motion_window * tm.motion_feature_dim


def _lookup(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _copy(target: torch.Tensor, value) -> None:
    value = torch.as_tensor(np.array(value, np.float32))
    if tuple(target.shape) != tuple(value.shape):
        raise ValueError(f"params: expected shape {tuple(target.shape)}, got {tuple(value.shape)}")
    target.copy_(value)


def load_params(tm: TorchFusionModel, params) -> None:
    """Copy a jaxfuse ``params`` pytree (``{"params": ...}``) into ``tm``'s weights."""
    tree = params["params"]
    with torch.no_grad():
        for path, linear in _dense_layers(tm):
            p = _lookup(tree, path)
            _copy(linear.weight, np.asarray(p["kernel"]).T)
            _copy(linear.bias, p["bias"])
        for path, cell in _lstm_cells(tm):
            p = _lookup(tree, path)
            _copy(cell.weight_ih, np.asarray(p["input_kernel"]).T)
            _copy(cell.weight_hh, np.asarray(p["hidden_kernel"]).T)
            _copy(cell.bias_hh, p["bias"])
            cell.bias_ih.zero_()
        fusion = tree["fusion_net"]
        dm, _ = _encoder_blocks(tm)
        step = np.asarray(fusion["step_block"]["kernel"])
        kernel = np.concatenate([step[:dm], fusion["window_block"]["kernel"], step[dm:]])
        _copy(tm.fusion_net.encoder.layers[0].weight, kernel.T)
        _copy(tm.fusion_net.encoder.layers[0].bias, fusion["step_block"]["bias"])


def jaxfuse_tree(tm: TorchFusionModel, of: Callable[[torch.Tensor], torch.Tensor | None]):
    """A pytree shaped like jaxfuse's ``params`` holding ``of(parameter)`` as numpy: the
    weights (``of=lambda p: p``) or their gradients (``of=lambda p: p.grad``)."""
    def get(p):
        return of(p).detach().cpu().numpy()

    tree: dict = {}

    def put(path, leaves):
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = leaves

    for path, linear in _dense_layers(tm):
        put(path, {"kernel": get(linear.weight).T, "bias": get(linear.bias)})
    for path, cell in _lstm_cells(tm):
        put(path, {"input_kernel": get(cell.weight_ih).T, "hidden_kernel": get(cell.weight_hh).T,
                   "bias": get(cell.bias_hh)})
    encoder = tm.fusion_net.encoder.layers[0]
    kernel = get(encoder.weight).T
    dm, window = _encoder_blocks(tm)
    put(("fusion_net", "window_block"), {"kernel": kernel[dm : dm + window]})
    put(("fusion_net", "step_block"), {
        "kernel": np.concatenate([kernel[:dm], kernel[dm + window :]]),
        "bias": get(encoder.bias),
    })
    return {"params": tree}


def from_jaxfuse(model: nets.FusionModel, params, device: torch.device | str = "cpu"):
    """The torch model of a jaxfuse model, with ``params`` copied in (evaluation mode)."""
    tm = TorchFusionModel(model)
    load_params(tm, params)
    return tm.to(device).eval()


# --- jaxfuse.filter -----------------------------------------------------------------------


class Prepared(NamedTuple):
    """The per-frame work of one or more cycles, which needs no carried state.

    Attributes:
      u_hat: ``[..., R, 3]`` corrected controls u + delta u.
      dt: ``[..., R]`` seconds.
      q: ``[..., R, F]`` motion features.
      measurement_input: ``[..., 38]`` the epoch's frame (normalised) and I_g.
      z: ``[..., 4]`` the fix; available: ``[...]`` bool.
    """

    u_hat: torch.Tensor
    dt: torch.Tensor
    q: torch.Tensor
    measurement_input: torch.Tensor
    z: torch.Tensor
    available: torch.Tensor


def prepare(tm: TorchFusionModel, frames: schema.SensorFrames, gnss: schema.GnssEpochs):
    """MotionNet and the GNSS inputs of cycles ``[..., R]`` (one) or ``[..., N, R]`` (many)."""
    x = tm.frame_inputs(frames.imu, frames.chassis)
    delta_u, q = tm.motion_net(x)
    u_hat = control_from_frames(frames) + delta_u  # eq:apply_res
    measurement_input = torch.cat([x[..., -1, :], tm.gnss_inputs(gnss)], dim=-1)
    return Prepared(u_hat, frames.dt, q, measurement_input, gnss.z, gnss.available)


def recur(tm: TorchFusionModel, carry: jf.FilterCarry, p: Prepared):
    """The recurrent part of ``jf.cycle``: rollout, innovation, networks, gated update.

    Returns:
      (the next :class:`jaxfuse.filter.FilterCarry`, :class:`jaxfuse.filter.FilterOutputs`).
    """
    predicted = rollout(carry.state, p.u_hat, p.dt)
    x_pred = predicted[..., -1, :]
    window = torch.cat([carry.motion_window, p.q], dim=-2)[..., -tm.motion_window :, :]

    x_measured = state_at_fix(predicted, tm.gnss_delay_steps)
    available = p.available[..., None]
    observed = available & torch.isfinite(p.z)
    z = torch.where(observed, p.z, x_measured)  # unobserved components: zero innovation
    r = state_difference(z, x_measured)
    r_tilde = torch.tanh(r / tm.innovation_scale)

    measurement_lstm, feature, logits = tm.measure(carry.measurement_lstm, p.measurement_input)
    fusion_lstm, o = tm.fuse(carry.fusion_lstm, feature, window, r_tilde)
    x_upd = torch.where(available, gated_update(x_pred, o, r), x_pred)

    def hold(new, old):
        return tuple(torch.where(available, n, o_) for n, o_ in zip(new, old, strict=True))

    next_carry = jf.FilterCarry(
        state=x_upd,
        motion_window=window,
        measurement_lstm=hold(measurement_lstm, carry.measurement_lstm),
        fusion_lstm=hold(fusion_lstm, carry.fusion_lstm),
    )
    gain = torch.where(available, torch.sigmoid(o), 0.0)
    return next_carry, jf.FilterOutputs(predicted, x_upd, logits, gain)


def init_carry(tm: TorchFusionModel, initial_state: torch.Tensor) -> jf.FilterCarry:
    """The carry of a filter starting at ``initial_state`` ``[..., 4]`` (zeros elsewhere)."""
    state = initial_state.to(torch.float32)
    batch = state.shape[:-1]
    feature = tm.motion_net.mlp.layers[tm.motion_net.mlp.tap].out_features

    def zeros(*shape):
        return torch.zeros(*batch, *shape, device=state.device)

    return jf.FilterCarry(
        state=state,
        motion_window=zeros(tm.motion_window, feature),
        measurement_lstm=(zeros(tm.measurement_net.cell.hidden_size),) * 2,
        fusion_lstm=(zeros(tm.fusion_net.cell.hidden_size),) * 2,
    )


def cycle(tm: TorchFusionModel, carry: jf.FilterCarry, inputs: jf.CycleInputs):
    """One cycle (``jf.cycle``): frames ``[..., R, ...]`` and one epoch ``[...]``."""
    return recur(tm, carry, prepare(tm, inputs.frames, inputs.gnss))


def run(tm: TorchFusionModel, carry: jf.FilterCarry, cycles: schema.Cycles):
    """N cycles in a Python loop (``jf.run``), in the mode ``tm`` is in.

    Args:
      tm: the model (``.train()`` for dropout).
      carry: the starting carry, batch shape ``[...]``.
      cycles: frames ``[..., N, R, ...]`` and epochs ``[..., N]``.

    Returns:
      (the final carry, :class:`jaxfuse.filter.FilterOutputs` with an ``[..., N]`` axis).
    """
    prepared = prepare(tm, cycles.frames, cycles.gnss)
    axis = cycles.frames.dt.dim() - 2
    outputs = []
    for n in range(cycles.frames.dt.shape[axis]):
        carry, out = recur(tm, carry, Prepared(*(t.select(axis, n) for t in prepared)))
        outputs.append(out)
    return carry, jf.FilterOutputs(*(torch.stack(ts, dim=axis) for ts in zip(*outputs,
                                                                             strict=True)))


def _evaluating(tm: TorchFusionModel, fn):
    """``fn(tm, carry, inputs)`` as ``(carry, inputs) -> ...`` in evaluation mode, no
    autograd."""

    @torch.no_grad()
    def call(carry: jf.FilterCarry, inputs):
        if tm.training:
            tm.eval()
        return fn(tm, carry, inputs)

    return call


def make_step(tm: TorchFusionModel):
    """``step(carry, cycle_inputs) -> (carry, outputs)`` for online use: one cycle, batch 1
    (inputs without a batch axis), evaluation mode, no autograd."""
    return _evaluating(tm, cycle)


def make_run(tm: TorchFusionModel):
    """``run(carry, cycles) -> (carry, outputs)`` in evaluation mode, no autograd."""
    return _evaluating(tm, run)


# --- jaxfuse.losses and jaxfuse.training --------------------------------------------------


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


def segment_losses(out: jf.FilterOutputs, drive: schema.Drive, config) -> losses.LossTerms:
    """``losses.total_loss`` of each segment of a batch: every term ``[B]``.

    Args:
      out: the filter's outputs, predicted ``[B, N, R, 4]``, updated ``[B, N, 4]``,
        validity_logits ``[B, N, 3]``, gain ``[B, N, 4]``.
      drive: the batch (torch tensors, truth ``[B, T, 4]``).
      config: ``config.loss``.
    """
    batch, num_cycles, r, _ = out.predicted.shape
    predicted = out.predicted.reshape(batch, num_cycles * r, schema.STATE_DIM)
    # Each cycle's first prediction steps from the previous update (or the start state).
    cycle_start = torch.cat([drive.initial_state[:, None], out.updated[:, :-1]], dim=1)
    start = torch.cat([cycle_start[:, :, None], out.predicted[:, :, :-1]], dim=2)
    start = start.reshape(batch, num_cycles * r, schema.STATE_DIM)
    truth_before = torch.cat([drive.initial_state[:, None], drive.truth[:, :-1]], dim=1)
    error = state_difference(
        state_difference(predicted, start), state_difference(drive.truth, truth_before)
    )
    relative = _weighted_huber(error, config.alpha, config.huber_delta).sum(-1)

    truth_at_epochs = drive.truth[:, r - 1 :: r]
    labels = validity_labels(drive.gnss.z, truth_at_epochs, config.validity_thresholds)
    available = drive.gnss.available
    logits = out.validity_logits
    ce = -(labels * F.logsigmoid(logits) + (1.0 - labels) * F.logsigmoid(-logits)).sum(-1)
    validity = torch.where(available, ce, 0.0).sum(-1)
    absolute = _weighted_huber(
        state_difference(out.updated, truth_at_epochs), config.beta, config.huber_delta
    ).sum(-1)

    target = torch.stack([labels[..., 0], labels[..., 0], labels[..., 1], labels[..., 2]], -1)
    w = torch.clamp(out.gain, 1e-6, 1.0 - 1e-6)
    gain_ce = -(target * torch.log(w) + (1.0 - target) * torch.log1p(-w)).sum(-1)
    gain = torch.where(available, gain_ce, 0.0).sum(-1)
    total = (
        config.relative_weight * relative
        + config.validity_weight * validity
        + config.absolute_weight * absolute
        + config.gain_weight * gain
    )
    return losses.LossTerms(total, relative, validity, absolute, gain)


def drive_cycles(drive: schema.Drive) -> schema.Cycles:
    """Frames ``[B, T, C]`` as cycles ``[B, N, R, C]`` (views; ``schema.drive_cycles``)."""
    num_epochs = drive.gnss.available.shape[-1]
    frames = schema.SensorFrames(
        *(a.unflatten(1, (num_epochs, a.shape[1] // num_epochs)) for a in drive.frames)
    )
    return schema.Cycles(frames, drive.gnss)


def batch_loss(tm: TorchFusionModel, batch: schema.Drive, config) -> losses.LossTerms:
    """Mean loss terms over a batch of segments (``training.batch_loss``), in ``tm``'s mode.

    Args:
      tm: the model.
      batch: segments of torch tensors with a leading ``[B]`` axis (see :func:`to_torch`).
      config: ``config.loss``.
    """
    carry = init_carry(tm, batch.initial_state)
    _, out = run(tm, carry, drive_cycles(batch))
    return losses.LossTerms(*(t.mean() for t in segment_losses(out, batch, config)))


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
    (``training.make_train_step``), dropout on.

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


# --- equality with jaxfuse ----------------------------------------------------------------


def perturbed_params(model: nets.FusionModel, seed: int = 0, scale: float = 0.05):
    """Untrained parameters with small random values added to the zero-initialised output
    kernels (MotionNet's and FusionNet's), so that delta u and the gains vary with the
    inputs and a comparison of outputs is not trivial."""
    params = jf.init_params(model, jax.random.key(seed))
    keys = jax.random.split(jax.random.key(seed + 1), 2)
    inner = dict(params["params"])
    for key, (name, layer) in zip(keys, (("motion_net", "Dense_0"), ("fusion_net", "output")),
                                  strict=True):
        net = dict(inner[name])
        dense = dict(net[layer])
        dense["kernel"] = dense["kernel"] + scale * jax.random.normal(key, dense["kernel"].shape)
        net[layer] = dense
        inner[name] = net
    return {"params": inner}


def check_cycles(num_cycles: int = 20, r: int = 20, seed: int = 0) -> schema.Cycles:
    """``latency.synthetic_cycles`` given absent data: epochs with no message (z NaN), NaN
    headings, std and satellite counts, no DOP, and unknown solution types."""
    cycles = latency.synthetic_cycles(num_cycles, r, seed=seed)
    frames = cycles.frames

    g = cycles.gnss
    n = np.arange(num_cycles)
    available = n % 5 != 3
    z = np.where(available[:, None], g.z, np.nan).astype(np.float32)
    z[n % 4 == 1, 3] = np.nan
    std = g.std.copy()
    std[n % 6 == 2, 2:] = np.nan
    sats = np.where(n % 7 == 5, np.nan, g.num_satellites).astype(np.float32)
    dop = np.where(n % 3 == 0, np.nan, g.dop).astype(np.float32)
    solution = np.where(n % 4 == 2, int(schema.SolutionType.UNKNOWN),
                        n % schema.NUM_SOLUTION_TYPES).astype(np.int32)
    return schema.Cycles(frames, schema.GnssEpochs(z, std, sats, dop, solution, available))


def _differences(name: str, jax_value, torch_value, wrapped: bool) -> dict[str, dict]:
    """Largest absolute difference, and it over the largest jax magnitude (floor 1)."""
    a, b = np.asarray(jax_value, np.float64), np.asarray(torch_value, np.float64)
    diff = a - b
    if wrapped:  # a heading of pi - eps against -pi + eps is the same heading
        diff[..., _HEADING] = (diff[..., _HEADING] + np.pi) % (2 * np.pi) - np.pi
    max_abs = float(np.max(np.abs(diff)))
    return {name: {"max_abs": max_abs, "rel": max_abs / max(1.0, float(np.max(np.abs(a))))}}


def check_equality(model: nets.FusionModel, params, num_cycles: int = 20, r: int = 20,
                   seed: int = 0) -> dict[str, dict[str, float]]:
    """Run :func:`check_cycles` through jaxfuse and this module with copied weights.

    jaxfuse's ``make_run`` (one scan) is compared with :func:`make_run`, and jaxfuse's
    ``make_step`` with :func:`make_step`, cycle by cycle (on the CPU).

    Returns:
      ``{output: {"max_abs": ..., "rel": ...}}`` for predicted (m, m/s, rad), updated,
      validity_logits, gain (scan) and ``streaming_*`` (step by step): the largest
      absolute difference over all cycles, and it divided by the output's largest
      magnitude (floor 1). Headings are compared wrapped.
    """
    cycles = check_cycles(num_cycles, r, seed)
    initial = np.array([1.0, -2.0, 10.0, 0.5], np.float32)
    tm = from_jaxfuse(model, params)

    _, jax_out = jf.make_run(model)(params, jf.init_carry(model, jnp.asarray(initial)),
                                    jax.tree.map(jnp.asarray, cycles))
    _, torch_out = make_run(tm)(init_carry(tm, torch.as_tensor(initial)), to_torch(cycles))

    jax_step, torch_step = jf.make_step(model), make_step(tm)
    jax_carry = jf.init_carry(model, jnp.asarray(initial))
    torch_carry = init_carry(tm, torch.as_tensor(initial))
    jax_stream, torch_stream = [], []
    for n in range(num_cycles):
        inputs = jax.tree.map(lambda a, n=n: a[n], jf.CycleInputs(cycles.frames, cycles.gnss))
        jax_carry, out = jax_step(params, jax_carry, jax.tree.map(jnp.asarray, inputs))
        jax_stream.append(out)
        torch_carry, out = torch_step(torch_carry, to_torch(inputs))
        torch_stream.append(to_numpy(out))

    report = {}
    for prefix, a, b in (("", jax_out, to_numpy(torch_out)),
                         ("streaming_", jax.tree.map(lambda *x: np.stack(x), *jax_stream),
                          jax.tree.map(lambda *x: np.stack(x), *torch_stream))):
        for field in jf.FilterOutputs._fields:
            report |= _differences(prefix + field, getattr(a, field), getattr(b, field),
                                   wrapped=field in ("predicted", "updated"))
    return report


def check_loss_equality(model: nets.FusionModel, params, loss_config, batch: schema.Drive):
    """jaxfuse's ``training.batch_loss`` and its gradient against :func:`batch_loss` and
    autograd, without dropout (evaluation mode on both sides).

    Args:
      batch: segments (numpy) with a leading ``[B]`` axis.

    Returns:
      ``{"loss_" + term: {"max_abs", "rel"}, "grad": {"max_abs", "rel"}}``: each loss
      term's difference (rel: over its magnitude) and the largest difference over all
      gradient entries (rel: over the largest jax gradient entry).
    """
    def loss_fn(p):
        terms = training.batch_loss(model, p, jax.tree.map(jnp.asarray, batch), loss_config)
        return terms.total, terms

    grads, jax_terms = jax.jit(jax.grad(loss_fn, has_aux=True))(params)
    tm = from_jaxfuse(model, params)
    terms = batch_loss(tm, to_torch(batch), loss_config)
    terms.total.backward()
    torch_grads = jaxfuse_tree(tm, lambda p: p.grad)
    if jax.tree.structure(torch_grads) != jax.tree.structure(grads):
        raise ValueError("params: the torch model's layers do not map onto jaxfuse's tree")

    report = {}
    for field in losses.LossTerms._fields:
        a = float(getattr(jax_terms, field))
        diff = abs(a - float(getattr(terms, field).detach()))
        report[f"loss_{field}"] = {"max_abs": diff, "rel": diff / max(abs(a), 1e-12)}
    a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(grads)])
    b = np.concatenate([np.ravel(x) for x in jax.tree.leaves(torch_grads)])
    max_abs = float(np.max(np.abs(a - b)))
    report["grad"] = {"max_abs": max_abs, "rel": max_abs / float(np.max(np.abs(a)))}
    return report


def load_config(path: str) -> ml_collections.ConfigDict:
    """The full configuration (``get_config()``) of a ``configs/*.py`` file."""
    spec = importlib.util.spec_from_file_location("config_module", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()


def format_report(report: dict[str, dict[str, float]]) -> str:
    return "\n".join(f"  {name:<26} max abs diff {d['max_abs']:.3e}   rel {d['rel']:.3e}"
                     for name, d in report.items())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).parents[1] / "configs/paper.py"))
    parser.add_argument("--segments", type=int, default=4, help="segments in the loss check")
    args = parser.parse_args()
    config = load_config(args.config)
    model = nets.make_model(config.model)
    params = perturbed_params(model)
    from jaxfuse.sim import datasets

    batch = datasets.generate_split(config.data, "train_short", 0, args.segments)
    print(f"config {args.config}, gnss_delay_steps {model.gnss_delay_steps}, "
          f"torch {torch.__version__}, jax {jax.__version__}")
    print("outputs, 20 cycles of 20 predictions:")
    print(format_report(check_equality(model, params)))
    print(f"loss and gradient, {args.segments} simulated 5 s segments:")
    print(format_report(check_loss_equality(model, params, config.loss, batch)))


if __name__ == "__main__":
    main()
