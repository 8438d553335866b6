"""The four networks of the paper: MotionNet, MeasurementNet, MeasurementClassifier, FusionNet.

Flax ``linen`` rather than ``nnx``: the filter calls the networks inside ``lax.scan`` and
``vmap`` from plain functions, which is linen's model of pure ``apply(params, ...)``; and
a prototype measured ``nnx.jit`` at about 970 us per MotionNet call against 125 us for
linen under ``jax.jit``. The modules hold the networks only; the recurrence, the physics
and the losses are plain functions elsewhere (:mod:`jaxfuse.filter`, :mod:`jaxfuse.physics`,
:mod:`jaxfuse.losses`).

Inputs are raw SI values; each network divides them by fixed per-channel scales held in
the model's configuration (never statistics recomputed per batch), so a checkpoint means
the same thing on any data.

Widths come from the config. The paper (Section IV) fixes only the layer counts, the
64-d motion feature taken from MotionNet's fifth hidden layer and the 64-d MeasurementNet
LSTM; the other widths are ours and live in ``configs/paper.py``.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jaxfuse import schema

LstmCarry = tuple[chex.Array, chex.Array]  # (c, h), each [..., hidden]


class MLP(nn.Module):
    """Dense -> ReLU -> Dropout per hidden layer; optionally returns one hidden activation.

    Attributes:
      hidden: widths of the hidden layers.
      dropout: dropout rate after each hidden activation.
      tap: index of the hidden layer whose activation is also returned (or None).
    """

    hidden: Sequence[int]
    dropout: float
    tap: int | None = None

    @nn.compact
    def __call__(self, x: chex.Array, deterministic: bool):
        tapped = None
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width)(x))
            if i == self.tap:
                tapped = x
            x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
        return x, tapped


class MotionNet(nn.Module):
    """``eq:motion_net``: F = M([I_i, I_c]) = [delta u, Q] for one frame.

    Attributes:
      hidden: seven hidden widths; the layer at ``feature_layer`` gives Q.
      feature_layer: zero-based index of the hidden layer that gives Q (4, the fifth).
      dropout: dropout rate.
    """

    hidden: Sequence[int]
    feature_layer: int
    dropout: float

    @nn.compact
    def __call__(self, frame: chex.Array, deterministic: bool):
        """Args: frame ``[..., 16]`` normalised IMU and chassis. Returns (delta_u ``[..., 3]``,
        Q ``[..., hidden[feature_layer]]``)."""
        x, q = MLP(self.hidden, self.dropout, tap=self.feature_layer)(frame, deterministic)
        # Zero-initialised: the untrained model is plain dead reckoning, and training
        # learns a correction from there (the paper's "small correction" argument).
        delta_u = nn.Dense(schema.CONTROL_DIM, kernel_init=nn.initializers.zeros)(x)
        return delta_u, q


class MeasurementNet(nn.Module):
    """``eq:meas_net``: R = N([I_i, I_c, I_g]): four dense layers, then an LSTM."""

    hidden: Sequence[int]
    lstm: int
    dropout: float

    @nn.compact
    def __call__(self, carry: LstmCarry, x: chex.Array, deterministic: bool):
        x, _ = MLP(self.hidden, self.dropout)(x, deterministic)
        carry, feature = nn.OptimizedLSTMCell(self.lstm)(carry, x)
        return carry, feature


class MeasurementClassifier(nn.Module):
    """``eq:loss_aux``'s C: two dense layers from R to 3 validity logits
    (position, speed, heading)."""

    hidden: int

    @nn.compact
    def __call__(self, feature: chex.Array):
        return nn.Dense(3)(nn.relu(nn.Dense(self.hidden)(feature)))


class FusionNet(nn.Module):
    """``eq:fusion_net``: o_n = F(R_n, Q window, tilde r_n, V_{n-1}).

    A one-layer MLP encoder, an LSTM and a three-layer MLP decoder (two hidden layers and
    the output layer).
    """

    encoder: int
    lstm: int
    decoder: Sequence[int]
    dropout: float
    gain_logit_init: float

    @nn.compact
    def __call__(self, carry: LstmCarry, x: chex.Array, deterministic: bool):
        x, _ = MLP((self.encoder,), self.dropout)(x, deterministic)
        carry, h = nn.OptimizedLSTMCell(self.lstm)(carry, x)
        h, _ = MLP(self.decoder, self.dropout)(h, deterministic)
        o = nn.Dense(
            schema.STATE_DIM,
            kernel_init=nn.initializers.zeros,
            bias_init=nn.initializers.constant(self.gain_logit_init),
        )(h)
        return carry, o


class FusionModel(nn.Module):
    """The four networks and their fixed input scales. The filter calls its methods
    ``motion``, ``measure`` and ``fuse`` through ``apply``.

    Attributes:
      imu_scale: ``(6,)`` divisor per IMU channel.
      chassis_scale: ``(10,)`` divisor per chassis channel.
      motion_hidden, motion_feature_layer: MotionNet.
      measurement_hidden, measurement_lstm: MeasurementNet.
      classifier_hidden: MeasurementClassifier.
      fusion_encoder, fusion_lstm, fusion_decoder: FusionNet (decoder: its hidden widths).
      motion_window: m, how many motion features FusionNet reads (20).
      innovation_scale: ``(4,)`` c of ``eq:inno`` (m, m, m/s, rad).
      gnss_delay_steps: the receiver's fix latency in prediction steps (static).
      gain_logit_init: initial o, so the untrained gain is sigmoid of it.
      dropout: rate in every MLP.
    """

    imu_scale: Sequence[float]
    chassis_scale: Sequence[float]
    motion_hidden: Sequence[int]
    motion_feature_layer: int
    measurement_hidden: Sequence[int]
    measurement_lstm: int
    classifier_hidden: int
    fusion_encoder: int
    fusion_lstm: int
    fusion_decoder: Sequence[int]
    motion_window: int
    innovation_scale: Sequence[float]
    gnss_delay_steps: int
    gain_logit_init: float
    dropout: float

    def setup(self):
        self.motion_net = MotionNet(self.motion_hidden, self.motion_feature_layer, self.dropout)
        self.measurement_net = MeasurementNet(
            self.measurement_hidden, self.measurement_lstm, self.dropout
        )
        self.classifier = MeasurementClassifier(self.classifier_hidden)
        self.fusion_net = FusionNet(
            self.fusion_encoder,
            self.fusion_lstm,
            self.fusion_decoder,
            self.dropout,
            self.gain_logit_init,
        )

    @property
    def motion_feature_dim(self) -> int:
        return self.motion_hidden[self.motion_feature_layer]

    def _frame_inputs(self, imu: chex.Array, chassis: chex.Array) -> chex.Array:
        return jnp.concatenate(
            [imu / jnp.asarray(self.imu_scale), chassis / jnp.asarray(self.chassis_scale)],
            axis=-1,
        )

    def motion(self, imu: chex.Array, chassis: chex.Array, deterministic: bool = True):
        """MotionNet on frames: imu ``[..., 6]``, chassis ``[..., 10]`` -> (delta_u
        ``[..., 3]``, Q ``[..., F]``)."""
        return self.motion_net(self._frame_inputs(imu, chassis), deterministic)

    def measure(
        self,
        carry: LstmCarry,
        imu: chex.Array,
        chassis: chex.Array,
        gnss: schema.GnssEpochs,
        deterministic: bool = True,
    ):
        """MeasurementNet and the classifier on one epoch.

        Args:
          carry: MeasurementNet LSTM state.
          imu, chassis: the frame at the epoch, ``[..., 6]`` and ``[..., 10]``.
          gnss: one epoch (arrays without the N axis).

        Returns:
          (carry, R ``[..., measurement_lstm]``, validity logits ``[..., 3]``).
        """
        x = jnp.concatenate(
            [self._frame_inputs(imu, chassis), gnss_quality_inputs(gnss)], axis=-1
        )
        carry, feature = self.measurement_net(carry, x, deterministic)
        return carry, feature, self.classifier(feature)

    def fuse(
        self,
        carry: LstmCarry,
        measurement_feature: chex.Array,
        motion_window: chex.Array,
        normalized_innovation: chex.Array,
        deterministic: bool = True,
    ):
        """FusionNet: (carry, R ``[..., Dm]``, Q window ``[..., m, F]``, tilde r ``[..., 4]``)
        -> (carry, o ``[..., 4]``)."""
        window = motion_window.reshape(*motion_window.shape[:-2], -1)
        x = jnp.concatenate([measurement_feature, window, normalized_innovation], axis=-1)
        return self.fusion_net(carry, x, deterministic)

    def __call__(self, imu, chassis, gnss: schema.GnssEpochs, deterministic: bool = True):
        """Touches every network once (used by ``init``); shapes of a single frame."""
        _, q = self.motion(imu, chassis, deterministic)
        _, feature, _ = self.measure(
            self.initial_lstm_carry(self.measurement_lstm, imu.shape[:-1]),
            imu,
            chassis,
            gnss,
            deterministic,
        )
        window = jnp.broadcast_to(q[..., None, :], (*q.shape[:-1], self.motion_window, q.shape[-1]))
        return self.fuse(
            self.initial_lstm_carry(self.fusion_lstm, imu.shape[:-1]),
            feature,
            window,
            jnp.zeros((*imu.shape[:-1], schema.STATE_DIM)),
            deterministic,
        )

    @staticmethod
    def initial_lstm_carry(hidden: int, batch_shape: tuple[int, ...] = ()) -> LstmCarry:
        zeros = jnp.zeros((*batch_shape, hidden), jnp.float32)
        return zeros, zeros


# Scales of the GNSS quality inputs: typical magnitudes, so inputs are O(1).
_SATELLITE_SCALE = 20.0
_DOP_SCALE = 5.0


def _present(value: chex.Array) -> tuple[chex.Array, chex.Array]:
    """(value with NaN replaced by 0, 1.0 where the value was reported)."""
    present = jnp.isfinite(value)
    return jnp.where(present, value, 0.0), present.astype(jnp.float32)


def gnss_quality_inputs(gnss: schema.GnssEpochs) -> chex.Array:
    """I_g of ``eq:meas_net``: the GNSS quality signals as network inputs, ``[..., 25]``.

    Satellites, log10 of the reported standard deviations, DOP and the one-hot solution
    type, each unreported value zeroed beside a presence flag (see the schema's "Absent
    data"); then which components of z are present, and the message flag.

    Args:
      gnss: one epoch (arrays without the N axis).
    """
    sats, sats_present = _present(gnss.num_satellites / _SATELLITE_SCALE)
    # Receivers report std over four decades (cm RTK to tens of metres); log keeps the
    # input O(1), and the floor keeps a zero or negative report finite.
    log_std, std_present = _present(jnp.log10(jnp.maximum(gnss.std, 1e-4)))
    dop, dop_present = _present(gnss.dop / _DOP_SCALE)
    solution = jax.nn.one_hot(gnss.solution_type, schema.NUM_SOLUTION_TYPES)
    z_present = jnp.isfinite(gnss.z).astype(jnp.float32)
    return jnp.concatenate(
        [
            sats[..., None],
            sats_present[..., None],
            log_std,
            std_present,
            dop[..., None],
            dop_present[..., None],
            solution,
            z_present,
            gnss.available.astype(jnp.float32)[..., None],
        ],
        axis=-1,
    )


def parameter_counts(params: chex.ArrayTree) -> dict[str, int]:
    """Number of parameters of each network, e.g. ``{"motion_net": 60867, ...}``."""
    return {
        name: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))
        for name, tree in params["params"].items()
    }


def make_model(config: ml_collections.ConfigDict) -> FusionModel:
    """Build the model from ``config.model`` (see ``configs/default.py``)."""
    return FusionModel(
        imu_scale=tuple(config.imu_scale),
        chassis_scale=tuple(config.chassis_scale),
        motion_hidden=tuple(config.motion_hidden),
        motion_feature_layer=config.motion_feature_layer,
        measurement_hidden=tuple(config.measurement_hidden),
        measurement_lstm=config.measurement_lstm,
        classifier_hidden=config.classifier_hidden,
        fusion_encoder=config.fusion_encoder,
        fusion_lstm=config.fusion_lstm,
        fusion_decoder=tuple(config.fusion_decoder),
        motion_window=config.motion_window,
        innovation_scale=tuple(config.innovation_scale),
        gnss_delay_steps=config.gnss_delay_steps,
        gain_logit_init=config.gain_logit_init,
        dropout=config.dropout,
    )
