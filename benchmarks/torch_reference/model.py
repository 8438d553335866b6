"""The learned filter in PyTorch: jaxfuse's physics and schema functions, the four
networks, and the recurrence of :mod:`jaxfuse.filter` (streaming step and run).

Tensors are ``[..., R, C]`` for one cycle and ``[..., N, R, C]`` for many, the leading
``...`` nothing (one vehicle) or ``[B]`` (torch's LSTM cells take at most one batch axis);
the jaxfuse NamedTuples hold torch tensors. Units are jaxfuse's (SI).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax
import numpy as np
import torch
from torch import nn

from jaxfuse import filter as jf
from jaxfuse import nets, physics, schema

_SPEED, _HEADING = 2, 3  # state components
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


def speed_near_chassis(speed: torch.Tensor, chassis_speed: torch.Tensor) -> torch.Tensor:
    """``physics.speed_near_chassis``: the speed clipped to the band around the chassis'."""
    band = physics.SPEED_BAND[0] + physics.SPEED_BAND[1] * chassis_speed.abs()
    return torch.clamp(speed, chassis_speed - band, chassis_speed + band)


def innovation_features(r: torch.Tensor, c: torch.Tensor, unaided_s: torch.Tensor,
                        speed: torch.Tensor, bias_age_s: torch.Tensor) -> torch.Tensor:
    """What FusionNet reads of the innovation (``nets.innovation_features``): tanh(r / c),
    log(1 + |r| / c), log(1 + unaided_s), log(1 + |speed|) and log(1 + bias_age_s / tau),
    ``[..., 4], [...], [...], [...] -> [..., 11]``."""
    return torch.cat([torch.tanh(r / c), torch.log1p(r.abs() / c),
                      torch.log1p(unaided_s.clamp(min=0.0))[..., None],
                      torch.log1p(speed.abs())[..., None],
                      torch.log1p(bias_age_s.clamp(min=0.0) / physics.YAW_BIAS_TAU_S)[..., None]],
                     dim=-1)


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


def state_at_fix(start: torch.Tensor, predicted: torch.Tensor, dt: torch.Tensor,
                 latency: torch.Tensor) -> torch.Tensor:
    """The predicted state ``latency`` s before the epoch (``schema.state_at_fix``): linear
    interpolation between the cycle's states, heading along the short arc, latencies
    beyond the cycle clipped to its start (NaN or negative: 0).

    Args:
      start: ``[..., 4]`` the state the cycle's predictions started from.
      predicted: ``[..., R, 4]`` the cycle's predictions; dt: ``[..., R]`` s.
      latency: ``[...]`` the fix's age at the epoch, s.

    Returns:
      ``[..., 4]``.
    """
    states = torch.cat([start[..., None, :], predicted], dim=-2)  # [..., R + 1, 4]
    # Age of each state at the epoch: the sum of the later steps' dt, decreasing to 0.
    later = torch.flip(torch.cumsum(torch.flip(dt, [-1]), dim=-1), [-1])
    age = torch.cat([later, torch.zeros_like(later[..., :1])], dim=-1)
    wanted = torch.minimum(torch.clamp_min(torch.nan_to_num(latency, nan=0.0), 0.0), age[..., 0])
    # Index i with age[i] >= wanted >= age[i + 1].
    upper = (age[..., 1:] >= wanted[..., None]).sum(-1)
    i = torch.clamp(upper, 0, age.shape[-1] - 2)

    def take(a, j):
        return torch.gather(a, -1, j[..., None])[..., 0]

    span = take(age, i) - take(age, i + 1)
    positive = span > 0
    frac = torch.where(positive, (take(age, i) - wanted) / torch.where(positive, span, 1.0), 0.0)

    def state(j):
        index = j[..., None, None].expand(*j.shape, 1, states.shape[-1])
        return torch.gather(states, -2, index)[..., 0, :]

    older, newer = state(i), state(i + 1)
    return _with_wrapped_heading(older + frac[..., None] * state_difference(newer, older))


def usable(gnss: schema.GnssEpochs) -> torch.Tensor:
    """``schema.usable``: a message whose flags do not deny its geometry (DOP >= 99 or
    fewer than 4 satellites deny it; an unreported, NaN, value does not), ``[...]`` bool."""
    no_geometry = (gnss.dop >= schema.NO_GEOMETRY_DOP) | (
        gnss.num_satellites < schema.MIN_FIX_SATELLITES)
    return gnss.available & ~no_geometry


def without_contradicted_speed(gnss: schema.GnssEpochs,
                               chassis_speed: torch.Tensor) -> schema.GnssEpochs:
    """``schema.without_contradicted_speed``: NaN for a finite GNSS speed that disagrees
    with the chassis' speed ``[...]`` (``schema.speed_agrees``)."""
    v = gnss.z[..., _SPEED]
    tolerance = schema.SPEED_AGREEMENT[0] + schema.SPEED_AGREEMENT[1] * chassis_speed.abs()
    agrees = ((v - chassis_speed).abs() <= tolerance) & (v.abs() <= schema.MAX_SPEED)
    v = torch.where(torch.isfinite(v) & ~agrees, torch.nan, v)
    return gnss._replace(z=torch.cat([gnss.z[..., :_SPEED], v[..., None],
                                      gnss.z[..., _SPEED + 1:]], dim=-1))


def without_vague_heading(gnss: schema.GnssEpochs,
                          chassis_speed: torch.Tensor) -> schema.GnssEpochs:
    """``schema.without_vague_heading``: NaN for a heading fix whose std (``schema.
    heading_std``: the smaller of the reported one and ``COURSE_DOPPLER_STD`` over the
    chassis' speed ``[...]``) exceeds ``MAX_HEADING_STD``."""
    reported = gnss.std[..., _HEADING]
    implied = schema.COURSE_DOPPLER_STD / chassis_speed.abs().clamp_min(1e-3)
    std = torch.where(torch.isfinite(reported) & (reported > 0),
                      torch.minimum(reported, implied), implied)
    psi = torch.where(std > schema.MAX_HEADING_STD, torch.nan, gnss.z[..., _HEADING])
    return gnss._replace(z=torch.cat([gnss.z[..., :_HEADING], psi[..., None]], dim=-1))


def heading_of_course(heading_fix: torch.Tensor, heading: torch.Tensor,
                      chassis_speed: torch.Tensor) -> torch.Tensor:
    """``physics.heading_of_course``: a course fix while reversing turned by pi."""
    backwards = (chassis_speed < -physics.REVERSING_SPEED) & (
        wrap_angle(heading_fix - heading).abs() > math.pi / 2)
    return torch.where(backwards, wrap_angle(heading_fix + math.pi), heading_fix)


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
    """Linear -> ReLU (leaky with ``negative_slope``) -> Dropout per hidden layer; optionally
    also one hidden activation (before its dropout), as ``nets.MLP``."""

    def __init__(self, in_features: int, hidden, dropout: float, tap: int | None = None,
                 negative_slope: float = 0.0):
        super().__init__()
        self.negative_slope = negative_slope
        widths = (in_features, *hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.dropout = nn.Dropout(dropout)
        self.tap = tap

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        tapped = None
        for i, layer in enumerate(self.layers):
            x = nn.functional.leaky_relu(layer(x), self.negative_slope)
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
    """Encoder, LSTM cell, decoder and output: ``[..., Dm + m F + 8]`` -> o ``[..., 4]``."""

    def __init__(self, in_features: int, encoder: int, lstm: int, decoder, dropout: float,
                 gain_logit_init: float, encoder_negative_slope: float):
        super().__init__()
        self.encoder = MLP(in_features, (encoder,), dropout, negative_slope=encoder_negative_slope)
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
    """

    def __init__(self, model: nets.FusionModel):
        super().__init__()
        frame_dim = schema.IMU_DIM + schema.CHASSIS_DIM
        feature = model.motion_hidden[model.motion_feature_layer]
        self.motion_window = model.motion_window
        self.motion_feature_dim = feature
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
            model.measurement_lstm + model.motion_window * feature + nets.INNOVATION_FEATURES,
            model.fusion_encoder,
            model.fusion_lstm,
            model.fusion_decoder,
            model.dropout,
            model.gain_logit_init,
            model.fusion_encoder_negative_slope,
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

    def fuse(self, carry, feature: torch.Tensor, window: torch.Tensor,
             innovation: torch.Tensor):
        """FusionNet on R ``[..., Dm]``, the window ``[..., m, F]`` and the innovation
        features ``[..., 10]`` (:func:`innovation_features`)."""
        x = torch.cat([feature, window.flatten(-2), innovation], dim=-1)
        return self.fusion_net(carry, x)


# --- jaxfuse.filter -----------------------------------------------------------------------


class Prepared(NamedTuple):
    """The per-frame work of one or more cycles, which needs no carried state.

    Attributes:
      u: ``[..., R, 3]`` the controls as measured.
      u_hat: ``[..., R, 3]`` corrected controls u + delta u (before the gyro bias).
      dt: ``[..., R]`` seconds.
      q: ``[..., R, F]`` motion features.
      measurement_input: ``[..., 38]`` the epoch's frame (normalised) and I_g.
      z: ``[..., 4]`` the fix.
      usable: ``[...]`` bool, :func:`usable`: the epochs whose fix the filter uses (and
        on which the LSTMs step).
      latency: ``[...]`` the fix's age, s.
    """

    u: torch.Tensor
    u_hat: torch.Tensor
    dt: torch.Tensor
    q: torch.Tensor
    measurement_input: torch.Tensor
    z: torch.Tensor
    usable: torch.Tensor
    latency: torch.Tensor


def prepare(tm: TorchFusionModel, frames: schema.SensorFrames, gnss: schema.GnssEpochs):
    """MotionNet and the GNSS inputs of cycles ``[..., R]`` (one) or ``[..., N, R]`` (many)."""
    x = tm.frame_inputs(frames.imu, frames.chassis)
    delta_u, q = tm.motion_net(x)
    u = control_from_frames(frames)
    chassis_speed = frames.chassis[..., -1, schema.CHASSIS_SPEED]
    gnss = without_vague_heading(without_contradicted_speed(gnss, chassis_speed), chassis_speed)
    measurement_input = torch.cat([x[..., -1, :], tm.gnss_inputs(gnss)], dim=-1)
    return Prepared(u, u + delta_u, frames.dt, q, measurement_input, gnss.z, usable(gnss),
                    gnss.latency)  # eq:apply_res


def at_standstill(speed: torch.Tensor) -> torch.Tensor:
    """``physics.at_standstill``: ``[..., R]`` -> ``[...]``."""
    return (speed.abs() < physics.STANDSTILL_SPEED).all(-1)


def yaw_rate_bias_update(bias: torch.Tensor, heading_correction: torch.Tensor,
                         yaw_rate: torch.Tensor, speed: torch.Tensor,
                         dt: torch.Tensor) -> torch.Tensor:
    """``physics.yaw_rate_bias_update``: ``[...]``, ``[...]``, ``[..., R]`` x 3 -> ``[...]``."""
    cycle_s = dt.sum(-1)
    most = physics.YAW_BIAS_LIMIT * cycle_s
    bias = bias - torch.clamp(heading_correction, -most, most) / physics.YAW_BIAS_TAU_S
    still_rate = (yaw_rate * dt).sum(-1) / cycle_s.clamp(min=1e-6)
    stopped = at_standstill(speed) & ((still_rate - bias).abs() < physics.YAW_BIAS_LIMIT)
    blend = (cycle_s / physics.YAW_BIAS_STANDSTILL_TAU_S).clamp(max=1.0)
    bias = torch.where(stopped, bias + blend * (still_rate - bias), bias)
    return bias.clamp(-physics.YAW_BIAS_LIMIT, physics.YAW_BIAS_LIMIT)


def speed_scale_update(scale: torch.Tensor, evidence_s: torch.Tensor, speed_fix: torch.Tensor,
                       weight: torch.Tensor, speed: torch.Tensor, dt: torch.Tensor,
                       latency: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``physics.speed_scale_update``: ``[...]`` x 4, ``[..., R]`` x 2, ``[...]`` ->
    (scale, evidence) ``[...]``."""
    cycle_s = dt.sum(-1)
    wheels = speed.abs()
    steady = (wheels.amin(-1) > physics.SPEED_SCALE_MIN_SPEED) & (
        wheels.amax(-1) - wheels.amin(-1) <= physics.SPEED_SCALE_MAX_CHANGE)
    usable = steady & torch.isfinite(speed_fix)
    age = torch.flip(torch.cumsum(torch.flip(dt, [-1]), -1), [-1]) - dt
    at_fix = (age - torch.nan_to_num(latency, nan=0.0)[..., None]).abs().argmin(-1, keepdim=True)
    wheels_at_fix = torch.gather(wheels, -1, at_fix)[..., 0]
    ratio = torch.nan_to_num(speed_fix).abs() / wheels_at_fix.clamp(
        min=physics.SPEED_SCALE_MIN_SPEED)
    ratio = ratio.clamp(1.0 - physics.SPEED_SCALE_LIMIT, 1.0 + physics.SPEED_SCALE_LIMIT)
    counted = torch.where(usable, weight.clamp(0.0, 1.0) * cycle_s, 0.0)
    blend = counted / (evidence_s.clamp(max=physics.SPEED_SCALE_TAU_S)
                       + physics.SPEED_SCALE_PRIOR_S + counted)
    return scale + blend * (ratio - scale), evidence_s + counted


def _lost(lost_s: torch.Tensor, offset: torch.Tensor, previous: torch.Tensor,
          gain: torch.Tensor, measured: torch.Tensor, cycle_s: torch.Tensor, limits):
    """One group's recovery clock (``jf._lost``): (reset now ``[...]``, seconds lost
    ``[...]``, offset to remember ``[..., K]``).

    Args:
      lost_s: ``[...]`` seconds the group has been lost; offset: ``[..., K]`` this
        epoch's innovation of the group; previous: ``[..., K]`` the last refused one.
      gain: ``[..., K]`` the group's gains; measured: ``[...]`` bool, a usable fix of it.
      cycle_s: ``[...]`` the cycle's length, s; limits: (size, agreement), as
        ``jf.RECOVERY_POSITION`` and ``jf.RECOVERY_HEADING``.
    """
    size, agreement = limits
    refused = (measured & (torch.linalg.vector_norm(offset, dim=-1) > size)
               & (gain.amax(-1) < jf._REFUSED_GAIN))
    agrees = ((torch.linalg.vector_norm(offset - previous, dim=-1) < agreement)
              | (lost_s == 0.0))
    counted = torch.where(agrees, lost_s + cycle_s, cycle_s)
    # An accepted fix resets the clock; an epoch without a usable fix leaves it alone.
    lost_s = torch.where(refused, counted, torch.where(measured, 0.0, lost_s))
    reset = lost_s >= jf.RECOVERY_S
    return (reset, torch.where(reset, 0.0, lost_s),
            torch.where(refused[..., None], offset, previous))


def recur(tm: TorchFusionModel, carry: jf.FilterCarry, p: Prepared):
    """The recurrent part of ``jf.cycle``: rollout, the fix's innovation against the state
    at its measurement time, the chassis speed's against X_pred where no usable GNSS speed
    exists, networks, gated update (every cycle; zero innovation where nothing was
    measured), the recovery when lost (:func:`_lost`: fixes refused with a consistent
    innovation for ``jf.RECOVERY_S`` reset x, y or psi to them, gain 1 there), and the
    clock of unaided time (``jf.unaided_clock``), the gyro bias and the speed scale
    estimates; epochs that are not usable hold both LSTMs and leave the recovery clocks
    alone.

    Returns:
      (the next :class:`jaxfuse.filter.FilterCarry`, :class:`jaxfuse.filter.FilterOutputs`).
    """
    # physics.with_speed_scale and without_yaw_rate_bias: the chassis speed times its scale
    # estimate (before MotionNet's correction is added), the gyro bias estimate off omega.
    scaled_speed = p.u[..., :1] * carry.speed_scale[..., None, None] + (
        p.u_hat[..., :1] - p.u[..., :1])
    u_hat = torch.cat([scaled_speed, p.u_hat[..., 1:2],
                       p.u_hat[..., 2:] - carry.yaw_rate_bias[..., None, None]], dim=-1)
    predicted = rollout(carry.state, u_hat, p.dt)
    x_pred = predicted[..., -1, :]
    window = torch.cat([carry.motion_window, p.q], dim=-2)[..., -tm.motion_window :, :]

    x_measured = state_at_fix(carry.state, predicted, p.dt, p.latency)
    available = p.usable[..., None]
    from_gnss = available & torch.isfinite(p.z)
    # Where no usable GNSS speed exists the chassis measures the speed: the cycle's last
    # corrected control speed, compared with X_pred (not the delayed state).
    speed = torch.arange(schema.STATE_DIM, device=from_gnss.device) == _SPEED
    from_chassis = speed & ~from_gnss[..., _SPEED : _SPEED + 1]
    observed = from_gnss | from_chassis
    reference = torch.where(from_gnss, x_measured, x_pred)
    z = torch.where(from_gnss, p.z, reference)  # unobserved components: zero innovation
    z = torch.where(from_chassis, u_hat[..., -1, 0:1], z)
    z = torch.cat([z[..., :_HEADING], heading_of_course(
        z[..., _HEADING:], reference[..., _HEADING:], p.u[..., -1, 0:1])], dim=-1)
    r = state_difference(z, reference)
    cycle_s = p.dt.sum(-1)
    # physics.moving_dt: the clock stands while the car does.
    moving = torch.where(p.u[..., 0].abs() < physics.STANDSTILL_SPEED, 0.0, p.dt)
    unaided_s = carry.unaided_s + moving.sum(-1)
    innovation = innovation_features(r, tm.innovation_scale, unaided_s, p.u[..., -1, 0],
                                     carry.bias_age_s)

    measurement_lstm, feature, logits = tm.measure(carry.measurement_lstm, p.measurement_input)
    fusion_lstm, o = tm.fuse(carry.fusion_lstm, feature, window, innovation)
    x_upd = gated_update(x_pred, o, r)  # r = 0 where nothing was measured
    # Recovery when lost (jf._lost): fixes refused for RECOVERY_S with a consistent
    # innovation reset x, y or psi to them (the gated update with an infinite logit).
    w = torch.sigmoid(o)
    reset_xy, lost_xy, offset_xy = _lost(
        carry.lost_s[..., 0], r[..., :2], carry.lost_offset[..., :2], w[..., :2],
        from_gnss[..., 0] & from_gnss[..., 1], cycle_s, jf.RECOVERY_POSITION)
    reset_psi, lost_psi, offset_psi = _lost(
        carry.lost_s[..., 1], r[..., _HEADING:], carry.lost_offset[..., 2:], w[..., _HEADING:],
        from_gnss[..., _HEADING], cycle_s, jf.RECOVERY_HEADING)
    reset = torch.stack([reset_xy, reset_xy, torch.zeros_like(reset_xy), reset_psi], dim=-1)
    x_upd = torch.where(reset, gated_update(x_pred, torch.full_like(o, math.inf), r), x_upd)
    x_upd = torch.cat([x_upd[..., :_SPEED],
                       speed_near_chassis(x_upd[..., _SPEED:_SPEED + 1], u_hat[..., -1, 0:1]),
                       x_upd[..., _SPEED + 1:]], dim=-1)
    gain = torch.where(observed, torch.where(reset, 1.0, w), 0.0)

    def hold(new, old):
        return tuple(torch.where(available, n, o_) for n, o_ in zip(new, old, strict=True))

    scale, evidence = speed_scale_update(
        carry.speed_scale, carry.scale_evidence_s,
        torch.where(from_gnss[..., _SPEED], p.z[..., _SPEED], torch.nan),
        gain[..., _SPEED].detach(), p.u[..., 0], p.dt, p.latency)

    next_carry = jf.FilterCarry(
        state=x_upd,
        motion_window=window,
        measurement_lstm=hold(measurement_lstm, carry.measurement_lstm),
        fusion_lstm=hold(fusion_lstm, carry.fusion_lstm),
        lost_s=torch.stack([lost_xy, lost_psi], dim=-1),
        lost_offset=torch.cat([torch.where(reset_xy[..., None], 0.0, offset_xy),
                               torch.where(reset_psi[..., None], 0.0, offset_psi)], dim=-1),
        # jf.unaided_clock: the share of the position innovation applied resets it.
        unaided_s=unaided_s * (1.0 - gain[..., :2].detach().mean(-1)),
        yaw_rate_bias=yaw_rate_bias_update(
            carry.yaw_rate_bias,
            torch.where(reset_psi, 0.0, gain[..., _HEADING] * r[..., _HEADING]).detach(),
            p.u[..., 2], p.u[..., 0], p.dt),
        # jf.bias_clock: seconds with a heading measurement or at a standstill.
        bias_age_s=carry.bias_age_s + torch.where(
            from_gnss[..., _HEADING] | at_standstill(p.u[..., 0]),
            cycle_s, 0.0),
        speed_scale=scale,
        scale_evidence_s=evidence,
    )
    measurement = torch.where(observed, z, torch.nan)
    return next_carry, jf.FilterOutputs(predicted, x_upd, logits, gain, measurement)


def init_carry(tm: TorchFusionModel, initial_state: torch.Tensor) -> jf.FilterCarry:
    """The carry of a filter starting at ``initial_state`` ``[..., 4]`` (zeros elsewhere)."""
    state = initial_state.to(torch.float32)
    batch = state.shape[:-1]

    def zeros(*shape):
        return torch.zeros((*batch, *shape), device=state.device)

    return jf.FilterCarry(
        state=state,
        motion_window=zeros(tm.motion_window, tm.motion_feature_dim),
        measurement_lstm=(zeros(tm.measurement_net.cell.hidden_size),) * 2,
        fusion_lstm=(zeros(tm.fusion_net.cell.hidden_size),) * 2,
        lost_s=zeros(2),
        lost_offset=zeros(3),
        unaided_s=zeros(),
        yaw_rate_bias=zeros(),
        bias_age_s=zeros(),
        speed_scale=torch.ones(batch, device=state.device),
        scale_evidence_s=zeros(),
    )


def carry_from_jaxfuse(carry: jf.FilterCarry, device: torch.device | str = "cpu"
                       ) -> jf.FilterCarry:
    """A jaxfuse :class:`jaxfuse.filter.FilterCarry` (jax or numpy arrays) as the
    reference's (torch tensors, the same dtypes), every field: state, motion window, both LSTM
    carries (c, h), the recovery clocks (lost_s, lost_offset), the unaided clock
    (unaided_s), the gyro bias estimate and its age (yaw_rate_bias, bias_age_s) and the
    speed scale estimate and its evidence (speed_scale, scale_evidence_s). A
    handed-over filter continues exactly where the other one was, a half-counted recovery
    included."""
    return to_torch(jf.FilterCarry(*carry), device)  # a carry of fewer fields fails


def carry_to_jaxfuse(carry: jf.FilterCarry) -> jf.FilterCarry:
    """The reference's carry as jaxfuse's (jax arrays), every field; see
    :func:`carry_from_jaxfuse`."""
    return jax.tree.map(jax.numpy.asarray, to_numpy(jf.FilterCarry(*carry)))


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
