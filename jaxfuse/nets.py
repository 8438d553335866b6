"""The four networks of the paper: MotionNet, MeasurementNet, MeasurementClassifier, FusionNet.

Flax ``linen`` rather than ``nnx``: the filter calls the networks inside ``lax.scan`` and
``vmap`` from plain functions, which is linen's model of pure ``apply(params, ...)``, and
``nnx.jit`` adds a per-call overhead that linen under ``jax.jit`` does not. The modules
hold the networks only; the recurrence, the physics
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

import functools
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jaxfuse import physics, schema

LstmCarry = tuple[chex.Array, chex.Array]  # (c, h), each [..., hidden]


def _mix32(h: chex.Array) -> chex.Array:
    """MurmurHash3's 32-bit finaliser: every output bit depends on every input bit."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def dropout_keep(key: chex.PRNGKey, shape: Sequence[int], rate: float) -> chex.Array:
    """Which activations dropout keeps, ``bool[shape]``, each with probability 1 - rate.

    One 64-bit seed is drawn from ``key``; each activation's 32 random bits are a hash of
    its flat index and that seed, so they are computed where the mask is used (XLA fuses
    the hash into the select) instead of being generated as an array first. jax's
    threefry writes its words with a loop of passes over memory: one word per four
    activations (the byte masks used before) took 0.18 s of a 1.27 s paper-sized step at
    batch 256 on a 2-core CPU, where this takes a few integer operations per activation
    and the step's gradient costs what it does with dropout off. Masks of different keys are
    uncorrelated (measured: 2e-5 between vmapped windows, 1e-4 between neighbours).
    """
    seed = jax.random.bits(key, (2,), jnp.uint32)
    index = jax.lax.iota(jnp.uint32, int(np.prod(shape))).reshape(shape)
    bits = _mix32(_mix32(index ^ seed[0]) + seed[1])
    return bits >= jnp.uint32(min(round(rate * 2.0**32), 2**32 - 1))


class HashDropout(nn.Module):
    """Inverted dropout whose mask is :func:`dropout_keep`'s.

    Attributes:
      rate: the probability of dropping an activation.
    """

    rate: float

    @nn.compact
    def __call__(self, x: chex.Array, deterministic: bool) -> chex.Array:
        if deterministic or self.rate == 0:
            return x
        keep = dropout_keep(self.make_rng("dropout"), x.shape, self.rate)
        return jnp.where(keep, x / (1.0 - self.rate), 0.0)


FEATURE_DTYPES = ("float32", "bfloat16")


@functools.cache
def _rows_matmul(preferred_element_type) -> jax.custom_batching.custom_vmap:
    """``x [..., in] @ kernel [in, out]`` whose batching rule treats a vmapped axis of x as
    more rows: one GEMM over ``[B * ..., in]``.

    vmap's own rule for a dense layer under a vmap over windows leaves two contracting
    axes (windows and frames) in the kernel's gradient, and XLA on a CPU copies every
    layer's activations into a transposed layout to canonicalise that GEMM: MotionNet's
    gradient at paper sizes took 0.76 s for 256 x 25 windows of 20 frames against 0.55 s
    as rows. The rule emits plain operations, so ``grad`` of the vmapped call is the
    rows' gradient; per-example kernels (a vmap over parameters) batch as usual.
    """
    def matmul(x, kernel):
        return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())),
                                   preferred_element_type=preferred_element_type)

    rows_matmul = jax.custom_batching.custom_vmap(matmul)

    @rows_matmul.def_vmap
    def _(axis_size, in_batched, x, kernel):
        x_batched, kernel_batched = in_batched
        del axis_size
        if kernel_batched:
            return jax.vmap(matmul, in_axes=(0 if x_batched else None, 0))(x, kernel), True
        rows = matmul(x.reshape(-1, x.shape[-1]), kernel)
        return rows.reshape(*x.shape[:-1], kernel.shape[-1]), True

    return rows_matmul


def _rows_dot_general(lhs, rhs, dimension_numbers, precision=None,
                      preferred_element_type=None):
    """``nn.Dense``'s ``dot_general`` through :func:`_rows_matmul`."""
    if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or precision is not None:
        raise ValueError(f"rows matmul: expected a dense layer's contraction of the last "
                         f"axis at default precision, got {dimension_numbers}, {precision}")
    return _rows_matmul(preferred_element_type)(lhs, rhs)


def matmul_dtype(dtype: str, vmapped_rows: bool = False) -> dict:
    """``nn.Dense`` arguments for matmuls whose operands are rounded to ``dtype`` and
    whose sums and outputs stay float32 (parameters are float32 either way).

    bfloat16 operands run on the bf16 matrix units of recent CPUs (AVX512-BF16, AMX) and
    GPUs: MotionNet at paper sizes on 1,000 frames took 0.31 ms in bfloat16 against
    1.03 ms in float32 on one core of an Intel CPU with AMX, and on 2,000 frames 3.5
    against 5.0 ms on one core of a Zen 4 EPYC (AVX512-BF16). On one cycle's 20 frames
    it gains nothing on either (on the Zen 4, 0.18 against 0.13 ms).

    ``vmapped_rows``: the layer runs under a ``jax.vmap`` whose axis is more rows of the
    same GEMM (MotionNet over prediction windows, :func:`_rows_matmul`).
    """
    if dtype not in FEATURE_DTYPES:
        raise ValueError(f"feature_dtype: expected one of {FEATURE_DTYPES}, got {dtype!r}")
    if dtype == "float32":
        return {"dot_general": _rows_dot_general} if vmapped_rows else {}
    base = _rows_dot_general if vmapped_rows else jax.lax.dot_general
    return {"dtype": jnp.dtype(dtype),
            "dot_general": functools.partial(base, preferred_element_type=jnp.float32)}


class MLP(nn.Module):
    """Dense -> ReLU -> Dropout per hidden layer; optionally returns one hidden activation.

    Attributes:
      hidden: widths of the hidden layers.
      dropout: dropout rate after each hidden activation.
      tap: index of the hidden layer whose activation is also returned (or None).
      dtype: the matmuls' operand dtype (:func:`matmul_dtype`).
    """

    hidden: Sequence[int]
    dropout: float
    tap: int | None = None
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: chex.Array, deterministic: bool, vmapped_rows: bool = False):
        """``vmapped_rows``: under a vmap whose axis is more rows (:func:`matmul_dtype`)."""
        tapped = None
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, **matmul_dtype(self.dtype, vmapped_rows))(x))
            if i == self.tap:
                tapped = x
            x = HashDropout(self.dropout)(x, deterministic)
        return x, tapped


class FusedLSTMCell(nn.Module):
    """An LSTM cell (flax's ``OptimizedLSTMCell``: gates i, f, g, o; c' = f c + i g,
    h' = o tanh c') whose four gate kernels are stored stacked, ``[in, 4 H]`` and
    ``[H, 4 H]``, with one bias ``[4 H]``.

    ``OptimizedLSTMCell`` keeps one kernel per gate and concatenates them on every call;
    inside a scan XLA hoists that out of the loop, but a streaming step pays it each
    cycle (about half of a paper-sized streaming step in a profile). The
    initialisation is the same: lecun normal input kernels and orthogonal recurrent
    kernels, drawn per gate, and zero bias.

    Attributes:
      features: H, the hidden size.
    """

    features: int

    @nn.compact
    def __call__(self, carry: LstmCarry, x: chex.Array) -> tuple[LstmCarry, chex.Array]:
        c, h = carry

        def per_gate(init):
            def stacked(key, shape, dtype=jnp.float32):
                gate_shape = (shape[0], self.features)
                keys = jax.random.split(key, 4)
                return jnp.concatenate([init(k, gate_shape, dtype) for k in keys], axis=-1)

            return stacked

        width = 4 * self.features
        input_kernel = self.param("input_kernel", per_gate(nn.initializers.lecun_normal()),
                                  (x.shape[-1], width))
        hidden_kernel = self.param("hidden_kernel", per_gate(nn.initializers.orthogonal()),
                                   (self.features, width))
        bias = self.param("bias", nn.initializers.zeros_init(), (width,))
        i, f, g, o = jnp.split(x @ input_kernel + h @ hidden_kernel + bias, 4, axis=-1)
        new_c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        new_h = jax.nn.sigmoid(o) * jnp.tanh(new_c)
        return (new_c, new_h), new_h


class MotionNet(nn.Module):
    """``eq:motion_net``: F = M([I_i, I_c]) = [delta u, Q] for one frame.

    Attributes:
      hidden: seven hidden widths; the layer at ``feature_layer`` gives Q.
      feature_layer: zero-based index of the hidden layer that gives Q (4, the fifth).
      dropout: dropout rate.
      dtype: the hidden layers' matmul operand dtype (:func:`matmul_dtype`).
    """

    hidden: Sequence[int]
    feature_layer: int
    dropout: float
    dtype: str = "float32"

    @nn.compact
    def __call__(self, frame: chex.Array, deterministic: bool, vmapped_rows: bool = False):
        """Args: frame ``[..., 16]`` normalised IMU and chassis; ``vmapped_rows``: called
        under a vmap over windows (:func:`matmul_dtype`). Returns (delta_u ``[..., 3]``,
        Q ``[..., hidden[feature_layer]]``)."""
        x, q = MLP(self.hidden, self.dropout, tap=self.feature_layer, dtype=self.dtype)(
            frame, deterministic, vmapped_rows)
        # Zero-initialised: the untrained model is plain dead reckoning, and training
        # learns a correction from there (the paper's "small correction" argument).
        delta_u = nn.Dense(schema.CONTROL_DIM, kernel_init=nn.initializers.zeros,
                           **matmul_dtype("float32", vmapped_rows))(x)
        return delta_u, q


class MeasurementNet(nn.Module):
    """``eq:meas_net``: R = N([I_i, I_c, I_g]): four dense layers, then an LSTM.

    Split in two because only the LSTM is recurrent: :meth:`encode` (the dense layers)
    reads one epoch's inputs alone, so the filter runs it for every epoch of a drive at
    once; :meth:`step` is the LSTM cell inside the recurrence.
    """

    hidden: Sequence[int]
    lstm: int
    dropout: float
    dtype: str = "float32"  # the dense layers' matmul operand dtype (matmul_dtype)

    def setup(self):
        self.encoder = MLP(self.hidden, self.dropout, dtype=self.dtype)
        self.cell = FusedLSTMCell(self.lstm)

    def encode(self, x: chex.Array, deterministic: bool) -> chex.Array:
        return self.encoder(x, deterministic)[0]

    def step(self, carry: LstmCarry, encoded: chex.Array) -> tuple[LstmCarry, chex.Array]:
        return self.cell(carry, encoded)


class MeasurementClassifier(nn.Module):
    """``eq:loss_aux``'s C: two dense layers from R to 3 validity logits
    (position, speed, heading)."""

    hidden: int

    @nn.compact
    def __call__(self, feature: chex.Array):
        return nn.Dense(3)(nn.relu(nn.Dense(self.hidden)(feature)))


class FusionNet(nn.Module):
    """``eq:fusion_net``: o_n = F(R_n, Q window, tilde r_n, V_{n-1}).

    Beside tilde r_n it reads the innovation's size on a log scale
    (:func:`jaxfuse.physics.innovation_size`), which tanh saturates away, and how long the
    prediction has gone without a fix and the speed (:func:`innovation_features`).

    A one-layer MLP encoder (ReLU, or leaky with ``encoder_negative_slope``), an LSTM and a
    three-layer MLP decoder (two hidden layers and the output layer). The encoder's dense
    layer over [R_n, window, tilde r_n] is held as two blocks of one matrix: the window's
    block (:meth:`project_window`) depends on the inputs alone, so the filter applies it to
    every cycle's window at once, outside the recurrence; :meth:`step` adds the other
    block's product and runs the rest. Each block is initialised with the variance of the
    whole layer (lecun normal over its full fan-in), so the split changes nothing but the
    order of the sums.
    """

    encoder: int
    lstm: int
    decoder: Sequence[int]
    dropout: float
    gain_logit_init: float
    window_size: int  # m * F: the flattened window's width
    step_inputs: int  # Dm + 10: R_n and the innovation features
    encoder_negative_slope: float  # 0: ReLU
    window_dtype: str = "float32"  # the window block's matmul operand dtype (matmul_dtype)

    def setup(self):
        fan_in = self.window_size + self.step_inputs

        def block_init(width):
            return nn.initializers.variance_scaling(width / fan_in, "fan_in", "truncated_normal")

        self.window_block = nn.Dense(
            self.encoder, use_bias=False, kernel_init=block_init(self.window_size),
            **matmul_dtype(self.window_dtype),
        )
        self.step_block = nn.Dense(self.encoder, kernel_init=block_init(self.step_inputs))
        self.encoder_dropout = HashDropout(self.dropout)
        self.cell = FusedLSTMCell(self.lstm)
        self.decoder_mlp = MLP(self.decoder, self.dropout)
        self.output = nn.Dense(
            schema.STATE_DIM,
            kernel_init=nn.initializers.zeros,
            bias_init=nn.initializers.constant(self.gain_logit_init),
        )

    def project_window(self, window: chex.Array) -> chex.Array:
        """The window's share of the encoder: ``[..., m * F] -> [..., encoder]``."""
        return self.window_block(window)

    def step(self, carry: LstmCarry, x: chex.Array, projected_window: chex.Array,
             deterministic: bool) -> tuple[LstmCarry, chex.Array]:
        """x: ``[..., Dm + 10]`` = [R_n, innovation features]; returns (carry, o ``[..., 4]``)."""
        hidden = self.step_block(x) + projected_window
        slope = self.encoder_negative_slope
        hidden = nn.relu(hidden) if slope == 0.0 else nn.leaky_relu(hidden, slope)
        hidden = self.encoder_dropout(hidden, deterministic)
        carry, h = self.cell(carry, hidden)
        h, _ = self.decoder_mlp(h, deterministic)
        return carry, self.output(h)


class FusionModel(nn.Module):
    """The four networks and their fixed input scales. The filter calls them through
    ``apply`` in two groups: what reads the inputs alone, for every frame and epoch of a
    drive at once (``motion``, ``encode_measurement``, ``project_window``), and what runs
    inside the recurrence (``measure``, ``fuse``).

    Attributes:
      imu_scale: ``(6,)`` divisor per IMU channel.
      chassis_scale: ``(10,)`` divisor per chassis channel.
      motion_hidden, motion_feature_layer: MotionNet.
      measurement_hidden, measurement_lstm: MeasurementNet.
      classifier_hidden: MeasurementClassifier.
      fusion_encoder, fusion_lstm, fusion_decoder: FusionNet (decoder: its hidden widths).
      motion_window: m, how many motion features FusionNet reads (20).
      innovation_scale: ``(4,)`` c of ``eq:inno`` (m, m, m/s, rad).
      gain_logit_init: initial o, so the untrained gain is sigmoid of it.
      dropout: rate in every MLP.
      fusion_encoder_negative_slope: FusionNet's encoder activation, leaky ReLU with this
        slope below zero (0: ReLU, the paper's MLP and the shipped model's).
      feature_dtype: the operand dtype of the matmuls that read the inputs alone
        (MotionNet, MeasurementNet's dense layers, FusionNet's window block), "float32"
        or "bfloat16" (:func:`matmul_dtype`); the recurrence is float32 either way. A
        choice of how to run a trained model, not of what it learns (same parameters).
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
    gain_logit_init: float
    dropout: float
    fusion_encoder_negative_slope: float
    feature_dtype: str = "float32"

    def setup(self):
        self.motion_net = MotionNet(self.motion_hidden, self.motion_feature_layer, self.dropout,
                                    dtype=self.feature_dtype)
        self.measurement_net = MeasurementNet(
            self.measurement_hidden, self.measurement_lstm, self.dropout,
            dtype=self.feature_dtype,
        )
        self.classifier = MeasurementClassifier(self.classifier_hidden)
        self.fusion_net = FusionNet(
            self.fusion_encoder,
            self.fusion_lstm,
            self.fusion_decoder,
            self.dropout,
            self.gain_logit_init,
            window_size=self.motion_window * self.motion_feature_dim,
            step_inputs=self.measurement_lstm + INNOVATION_FEATURES,
            encoder_negative_slope=self.fusion_encoder_negative_slope,
            window_dtype=self.feature_dtype,
        )

    @property
    def motion_feature_dim(self) -> int:
        return self.motion_hidden[self.motion_feature_layer]

    def _frame_inputs(self, imu: chex.Array, chassis: chex.Array) -> chex.Array:
        return jnp.concatenate(
            [imu / jnp.asarray(self.imu_scale), chassis / jnp.asarray(self.chassis_scale)],
            axis=-1,
        )

    def motion(self, imu: chex.Array, chassis: chex.Array, deterministic: bool = True,
               vmapped_rows: bool = False):
        """MotionNet on frames: imu ``[..., 6]``, chassis ``[..., 10]`` -> (delta_u
        ``[..., 3]``, Q ``[..., F]``). ``vmapped_rows``: the call is under a ``jax.vmap``
        over windows, whose frames its dense layers then batch as one GEMM
        (:func:`matmul_dtype`); a call under ``grad`` and no vmap must leave it False."""
        return self.motion_net(self._frame_inputs(imu, chassis), deterministic, vmapped_rows)

    def encode_measurement(self, imu: chex.Array, chassis: chex.Array,
                           gnss: schema.GnssEpochs, deterministic: bool = True) -> chex.Array:
        """MeasurementNet's dense layers on epochs: the frame at the epoch (imu ``[..., 6]``,
        chassis ``[..., 10]``) and its GNSS quality -> ``[..., measurement_hidden[-1]]``."""
        x = jnp.concatenate(
            [self._frame_inputs(imu, chassis), gnss_quality_inputs(gnss)], axis=-1
        )
        return self.measurement_net.encode(x, deterministic)

    def project_window(self, motion_window: chex.Array) -> chex.Array:
        """The Q window's share of FusionNet's encoder: ``[..., m, F] -> [..., encoder]``."""
        return self.fusion_net.project_window(
            motion_window.reshape(*motion_window.shape[:-2], -1)
        )

    def measure(self, carry: LstmCarry, encoded: chex.Array):
        """MeasurementNet's LSTM and the classifier on one epoch's encoding.

        Returns:
          (carry, R ``[..., measurement_lstm]``, validity logits ``[..., 3]``).
        """
        carry, feature = self.measurement_net.step(carry, encoded)
        return carry, feature, self.classifier(feature)

    def fuse(
        self,
        carry: LstmCarry,
        measurement_feature: chex.Array,
        projected_window: chex.Array,
        innovation_features: chex.Array,
        deterministic: bool = True,
    ):
        """FusionNet: (carry, R ``[..., Dm]``, projected window ``[..., encoder]``, the
        innovation features ``[..., 10]`` of :func:`innovation_features`) -> (carry, o
        ``[..., 4]``)."""
        x = jnp.concatenate([measurement_feature, innovation_features], axis=-1)
        return self.fusion_net.step(carry, x, projected_window, deterministic)

    def __call__(self, imu, chassis, gnss: schema.GnssEpochs, deterministic: bool = True):
        """Touches every network once (used by ``init``); shapes of a single frame."""
        _, q = self.motion(imu, chassis, deterministic)
        encoded = self.encode_measurement(imu, chassis, gnss, deterministic)
        batch = imu.shape[:-1]
        _, feature, _ = self.measure(self.initial_lstm_carry(self.measurement_lstm, batch),
                                     encoded)
        window = jnp.broadcast_to(q[..., None, :], (*batch, self.motion_window, q.shape[-1]))
        return self.fuse(
            self.initial_lstm_carry(self.fusion_lstm, batch),
            feature,
            self.project_window(window),
            jnp.zeros((*batch, INNOVATION_FEATURES)),
            deterministic,
        )

    @staticmethod
    def initial_lstm_carry(hidden: int, batch_shape: tuple[int, ...] = ()) -> LstmCarry:
        zeros = jnp.zeros((*batch_shape, hidden), jnp.float32)
        return zeros, zeros


INNOVATION_FEATURES = 2 * schema.STATE_DIM + 3


def innovation_features(r: chex.Array, c: chex.Array, unaided_s: chex.Array,
                        speed: chex.Array, bias_age_s: chex.Array) -> chex.Array:
    """What FusionNet reads of the innovation r ``[..., 4]``: tilde r = tanh(r / c)
    (``eq:inno``), log(1 + |r| / c), log(1 + unaided_s / 1 s), log(1 + |speed| / 1 m/s)
    and log(1 + bias_age_s / tau) (tau: the bias estimate's 60 s), ``[..., 11]``.

    ``unaided_s`` ``[...]`` is how long the prediction has run on the motion model alone
    (:func:`jaxfuse.filter.unaided_clock`). An EKF weighs an innovation against its
    prediction's covariance, which grows through an outage, so after a tunnel its gate
    opens to the fixes that re-acquire; FusionNet without it cannot tell a fix 40 m off
    after 2 min of dead reckoning (take it) from one 40 m off in open sky (refuse it).

    ``speed`` ``[...]`` (m/s, the chassis') sets what a heading fix is worth: a single
    antenna's course is the direction of its Doppler velocity, so its error is the Doppler
    noise over the speed (0.1 m/s is 0.01 rad at 10 m/s, 0.1 rad at 1 m/s). An EKF reads
    that from the reported std, which loggers do not report and modules state in their
    own conventions; without the speed on a log scale (the chassis channels are scaled
    for 15 m/s) the gain took 0.3 to 0.4 of courses 0.3 rad off at 1.4 m/s on held-out
    drives, where the tuned EKF took almost none.

    ``bias_age_s`` ``[...]`` is how long the gyro bias estimate has learnt
    (:func:`jaxfuse.filter.bias_clock`), so how far the gyro's heading can be trusted
    between fixes. Just after power-on the bias is unknown and a 0.25 deg/s bias drifts
    5 deg in 20 s, so a course over ground is worth half its innovation; once the estimate
    has settled the gyro holds the heading better than any one course, and taking half of
    each course's noise made the heading 2 to 8 times worse than with a tenth (city
    drives, the simulator's segments started with a settled bias).
    """
    return jnp.concatenate(
        [physics.normalize_innovation(r, c), physics.innovation_size(r, c),
         jnp.log1p(jnp.maximum(unaided_s, 0.0))[..., None],
         jnp.log1p(jnp.abs(speed))[..., None],
         jnp.log1p(jnp.maximum(bias_age_s, 0.0) / physics.YAW_BIAS_TAU_S)[..., None]], axis=-1
    )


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
        gain_logit_init=config.gain_logit_init,
        dropout=config.dropout,
        fusion_encoder_negative_slope=config.fusion_encoder_negative_slope,
        feature_dtype=config.feature_dtype,
    )


# Model config fields added after models were saved with their configs, and the value
# every model saved before the field existed was built with.
_ADDED_FIELDS = {"fusion_encoder_negative_slope": 0.0, "feature_dtype": "float32"}


def with_added_fields(saved: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A saved model config (a checkpoint's, shipped weights') completed with the fields
    added since, at the values its model was built with."""
    saved = ml_collections.ConfigDict(saved)
    for key, value in _ADDED_FIELDS.items():
        if key not in saved:
            saved[key] = value
    return saved
