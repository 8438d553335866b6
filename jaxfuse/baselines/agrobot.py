"""Agrobot (Du et al., ICRA 2023): a TCN's velocity as the control of a linear 4-state KF.

Reimplemented from the facts of its public TensorFlow code (``shared/notes/agrobot.md``),
without the quirks listed there: dt is the real time between windows, GNSS is the real
receiver output, used causally.

Network
  Input: a window of the last 100 frames of 10 channels: accelerometer in g, gyro in rad/s,
  magnetometer in uT (body frame), and a per-window "physics" scalar repeated over the
  window (:func:`physics_scalar`); no normalisation, except one fixed factor on the
  physics scalar (:data:`PHYSICS_SCALE`, a deviation from the code explained there).
  TCN of 8 residual blocks (32 filters, kernel 5, dilations 1..128, causal, ReLU), the
  sum of the blocks' skip outputs at the last step, max-pooled in pairs to 16, a linear
  Dense(32), and two linear Dense(1) heads: the world-frame velocity (vx, vy) in m/s.
  Trained with MSE against the true displacement across the window over its duration.
Magnetometer
  Our vehicle has none; as the paper did, it is built from the GNSS heading: a horizontal
  field of :data:`FIELD_UT` pointing north, rotated into the body frame by the heading.
  The heading is the last one received (held between epochs and through outages); an
  epoch's heading is used from its own frame, the cycle's last, on. Before any GNSS heading
  has arrived, the initial state's heading is used (the truth at the first frame, the
  same start every method gets).
Kalman filter, once per window
  State [x, y, vx, vy]; F = diag(1, 1, 0, 0), control B v_net with B = [[dt, 0], [0, dt],
  [1, 0], [0, 1]], dt = the window's stride in real time; Q = G Q_s G^T with Q_s the
  per-channel sensor variances and G from the network's input gradients
  (``jax.jacrev``), each channel's share of the total absolute gradient (velocity rows)
  times dt (position rows); H = I, R = diag(1.5^2, 1.5^2, 0.05^2, 0.05^2). Our GNSS
  gives speed and heading, so the velocity measurement is z_v (cos z_psi, sin z_psi)
  where both are present, else only the position is updated; no message, no update.

Our cycle structure
  One window per cycle: its stride is the cycle's R frames (20 at 100 Hz / 5 Hz, the
  paper's stride). The first windows of a segment have fewer than 100 frames of history:
  they are padded with the segment's first frame (causal: that frame is at the start).
  The R predicted outputs of a cycle: frames before the last extrapolate the last update
  along its velocity (causal: the window that ends at the cycle's last frame is not yet
  available); the last is the KF prediction with this window's velocity. The output
  state is [x, y, |v|, atan2(vy, vx)]: speed is the velocity's norm (no chassis input,
  so no sign), and the heading is only a NaN-free placeholder: Agrobot estimates none
  (``Method.has_heading = False``; metrics report it as None).

Training: ``python -m jaxfuse.baselines.agrobot --out DIR [--config configs/default.py]``
trains on windows of the train_short and train_long splits (Adam, MSE, minibatches in
shuffled epochs: :func:`jaxfuse.batching.minibatch`) and saves the
parameters as msgpack (``flax.serialization``, behind a SHA-256 header, written
atomically; :func:`load` raises :class:`jaxfuse.integrity.DamagedFileError` on a damaged
file) in ``DIR/agrobot_params.msgpack`` with a JSON log beside it. Training is CPU-sized
by default (the paper's code trained 3000 epochs).
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Sequence
from typing import NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import flags
from flax import serialization

from jaxfuse import batching, cli, integrity, schema
from jaxfuse.baselines import Method, ekf, load_split

WINDOW = 100  # frames per network input (1 s at 100 Hz)
NUM_CHANNELS = 10  # accel (3), gyro (3), magnetometer (3), physics scalar
GRAVITY = 9.80665  # m/s^2 per g
FIELD_UT = 30.0  # horizontal geomagnetic field, uT (20-50 on Earth)
# The physics scalar is ~1e-4..2e-3 g here and correlates 0.98 with speed (road vibration),
# but at that scale an unnormalised input is not picked up within a CPU budget of ~1500
# Adam steps (the code trained 3000 epochs): the MSE plateaus at "mean speed along the
# magnetometer's direction". One fixed factor (a unit change, not a data statistic) on
# that channel alone lets it learn speed; every other channel is raw, as in the code.
PHYSICS_SCALE = 1e4
PARAMS_FILE = "agrobot_params.msgpack"
LOG_FILE = "agrobot_train.json"
_SUBSET_STREAM, _BATCH_STREAM = 0, 1  # jaxfuse.batching streams: the windows kept, batches

# Per-channel sensor variances of the code's Q (accel, gyro with the ARW / bias
# instability terms per axis, magnetometer 0.36 uT^2, physics = 3 x accel).
_ACCEL_VAR = 0.00615490459  # (m/s^2)^2
_GYRO_VAR = 0.0000030462  # (rad/s)^2
_GYRO_ARW = (3.09, 2.7, 5.4)  # deg/sqrt(h)
_GYRO_BI = (88.91, 78.07, 211.4)  # deg/h
_MAG_VAR = 0.36  # uT^2
_POSITION_VAR = 1.5**2
_VELOCITY_VAR = 0.05**2


class Tcn(nn.Module):
    """Agrobot's TCN and head: ``[..., 100, 10]`` window -> ``[..., 2]`` velocity (m/s).

    Attributes:
      filters: convolution channels.
      kernel: kernel size.
      dilations: one residual block per dilation.
    """

    filters: int = 32
    kernel: int = 5
    dilations: Sequence[int] = (1, 2, 4, 8, 16, 32, 64, 128)

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        skips = []
        for i, dilation in enumerate(self.dilations):
            pad = ((self.kernel - 1) * dilation, 0)  # causal: left padding only
            branch = x
            for _ in range(2):
                conv = nn.Conv(self.filters, (self.kernel,), kernel_dilation=dilation,
                               padding=(pad,))
                branch = nn.relu(conv(branch))
            shortcut = nn.Conv(self.filters, (1,))(x) if i == 0 else x
            x = nn.relu(shortcut + branch)
            skips.append(branch)
        features = sum(skips)[..., -1, :]
        pooled = features.reshape(*features.shape[:-1], self.filters // 2, 2).max(-1)
        hidden = nn.Dense(32)(pooled)
        return jnp.concatenate([nn.Dense(1)(hidden), nn.Dense(1)(hidden)], axis=-1)


class AgrobotCarry(NamedTuple):
    """What Agrobot carries between cycles (one vehicle).

    Attributes:
      state: ``[4]`` [x, y, vx, vy] after the last update.
      covariance: ``[4, 4]``.
      history: ``[100, 9]`` the last frames' accel/gyro/magnetometer channels.
      heading: ``[]`` the last GNSS heading received (rad).
      started: ``[]`` bool, False until the history holds real frames.
    """

    state: chex.Array
    covariance: chex.Array
    history: chex.Array
    heading: chex.Array
    started: chex.Array


def magnetometer(heading: chex.Array) -> chex.Array:
    """A northward horizontal field seen in the body frame at ENU yaw ``heading`` ``[...]``.

    Returns:
      ``[..., 3]`` (uT): north = (0, 1, 0) in ENU is (sin psi, cos psi, 0) in the body.
    """
    return FIELD_UT * jnp.stack([jnp.sin(heading), jnp.cos(heading), jnp.zeros_like(heading)], -1)


def frame_channels(imu: chex.Array, heading: chex.Array) -> chex.Array:
    """The 9 per-frame channels: accel (g), gyro (rad/s), magnetometer (uT).

    Args:
      imu: ``[..., 6]`` schema IMU (m/s^2, rad/s).
      heading: ``[...]`` the GNSS heading held at each frame.

    Returns:
      ``[..., 9]``.
    """
    return jnp.concatenate([imu[..., :3] / GRAVITY, imu[..., 3:], magnetometer(heading)], -1)


def physics_scalar(accel_g: chex.Array) -> chex.Array:
    """The code's per-window "physics" feature of ``[..., 100, 3]`` accel (g) -> ``[...]``.

    The mean of the first 50 one-sided FFT amplitudes (divided by N; bins 1-46 doubled)
    of the mean-removed accelerometer magnitude.
    """
    magnitude = jnp.linalg.norm(accel_g, axis=-1)
    magnitude = magnitude - magnitude.mean(-1, keepdims=True)
    amplitude = jnp.abs(jnp.fft.rfft(magnitude, axis=-1))[..., :50] / magnitude.shape[-1]
    amplitude = amplitude.at[..., 1:47].multiply(2.0)
    return amplitude.mean(-1)


def window_input(history: chex.Array) -> chex.Array:
    """Network input from 9-channel history ``[..., 100, 9]`` -> ``[..., 100, 10]`` (the
    physics scalar times :data:`PHYSICS_SCALE`)."""
    scalar = PHYSICS_SCALE * physics_scalar(history[..., :3])
    return jnp.concatenate(
        [history, jnp.broadcast_to(scalar[..., None, None], (*history.shape[:-1], 1))], -1
    )


def held_headings(gnss: schema.GnssEpochs, initial_heading: chex.Array) -> chex.Array:
    """The GNSS heading held after each epoch ``[N]`` (one vehicle), causally."""

    def step(held, epoch):
        fresh = epoch.available & jnp.isfinite(epoch.z[3])
        held = jnp.where(fresh, epoch.z[3], held)
        return held, held

    return jax.lax.scan(step, jnp.asarray(initial_heading, jnp.float32), gnss)[1]


def drive_windows(drive: schema.Drive) -> chex.Array:
    """Every cycle's network input at once, ``[..., N, 100, 10]``, equal to what
    :func:`cycle` builds one cycle at a time (used for training)."""
    r = schema.predictions_per_update(drive)

    def one(imu, gnss, initial_state):
        held = held_headings(gnss, initial_state[3])
        before = jnp.concatenate([initial_state[3:4], held[:-1]])
        n = held.shape[0]
        heading = jnp.broadcast_to(before[:, None], (n, r)).at[:, -1].set(held).reshape(-1)
        channels = frame_channels(imu, heading)
        ends = (jnp.arange(n) + 1) * r
        index = jnp.clip(ends[:, None] - WINDOW + jnp.arange(WINDOW), 0, None)
        return window_input(channels[index])

    fn = one
    for _ in range(drive.initial_state.ndim - 1):
        fn = jax.vmap(fn)
    return fn(jnp.asarray(drive.frames.imu), jax.tree.map(jnp.asarray, drive.gnss),
              jnp.asarray(drive.initial_state))


def window_targets(drive: schema.Drive) -> tuple[np.ndarray, np.ndarray]:
    """Training targets: the true displacement across each cycle's window over its
    duration (m/s), ``[..., N, 2]``, and ``[..., N]`` bool: the window has a full history
    (only those are trained on; padded windows exist only at segment starts)."""
    r = schema.predictions_per_update(drive)
    truth = np.asarray(drive.truth)
    time = np.cumsum(np.asarray(drive.frames.dt, np.float64), axis=-1)
    num_steps = truth.shape[-2]
    ends = np.arange(r - 1, num_steps, r)
    starts = np.clip(ends - (WINDOW - 1), 0, None)
    duration = time[..., ends] - time[..., starts]
    full = ends - (WINDOW - 1) >= 0
    displacement = truth[..., ends, :2] - truth[..., starts, :2]
    velocity = displacement / np.maximum(duration, 1e-6)[..., None]
    return velocity.astype(np.float32), np.broadcast_to(full, duration.shape)


def init_params(rng: chex.PRNGKey) -> chex.ArrayTree:
    """Initialise the TCN's variables (Agrobot's params)."""
    return Tcn().init(rng, jnp.zeros((WINDOW, NUM_CHANNELS)))


def _sensor_variances(dt: chex.Array) -> chex.Array:
    gyro = (
        (jnp.deg2rad(jnp.asarray(_GYRO_ARW)) / 60.0) ** 2 * dt
        + (jnp.deg2rad(jnp.asarray(_GYRO_BI)) / 3600.0) ** 2
        + _GYRO_VAR
    )
    return jnp.concatenate(
        [jnp.full(3, _ACCEL_VAR), gyro, jnp.full(3, _MAG_VAR), jnp.array([3 * _ACCEL_VAR])]
    )


def noise_mapping(jacobian: chex.Array, dt: chex.Array) -> chex.Array:
    """G ``[4, 10]`` from d v_net / d input ``[2, 100, 10]``: each channel's share of the
    total absolute gradient (velocity rows), times dt (position rows)."""
    per_channel = jnp.abs(jacobian).sum(axis=1)
    share = per_channel / jnp.maximum(per_channel.sum(-1, keepdims=True), 1e-12)
    return jnp.concatenate([dt * share, share], axis=0)


def init_carry(params: chex.ArrayTree, initial_state: chex.Array) -> AgrobotCarry:
    """Start at ``initial_state`` [x, y, v, psi] (velocity v (cos psi, sin psi)), P = 0
    as in the code, an empty history, and the initial heading for the magnetometer."""
    del params
    x, y, v, psi = jnp.asarray(initial_state, jnp.float32)
    return AgrobotCarry(
        state=jnp.stack([x, y, v * jnp.cos(psi), v * jnp.sin(psi)]),
        covariance=jnp.zeros((4, 4)),
        history=jnp.zeros((WINDOW, NUM_CHANNELS - 1)),
        heading=psi,
        started=jnp.zeros((), bool),
    )


def _as_schema_state(kf_state: chex.Array) -> chex.Array:
    vx, vy = kf_state[..., 2], kf_state[..., 3]
    return jnp.stack([kf_state[..., 0], kf_state[..., 1], jnp.hypot(vx, vy),
                      jnp.arctan2(vy, vx)], -1)


def cycle(
    params: chex.ArrayTree, carry: AgrobotCarry, inputs: schema.Cycles
) -> tuple[AgrobotCarry, schema.Estimates]:
    """One window: network, KF prediction, KF update (one vehicle).

    Args:
      params: the TCN's variables (:func:`init_params`).
      carry: :class:`AgrobotCarry`.
      inputs: frames ``[R, ...]`` and one epoch.

    Returns:
      (next carry, :class:`jaxfuse.schema.Estimates`: predicted ``[R, 4]``, updated
      ``[4]``, both [x, y, |v|, placeholder heading]).
    """
    frames, gnss = inputs.frames, inputs.gnss
    num_steps = frames.dt.shape[-1]
    fresh_heading = gnss.available & jnp.isfinite(gnss.z[3])
    heading = jnp.where(fresh_heading, gnss.z[3], carry.heading)
    frame_heading = jnp.full(num_steps, carry.heading).at[-1].set(heading)
    channels = frame_channels(frames.imu, frame_heading)
    history = jnp.where(carry.started, carry.history, channels[0])
    history = jnp.concatenate([history, channels], axis=0)[-WINDOW:]
    window = window_input(history)

    def net(w):
        return Tcn().apply(params, w)

    velocity, jacobian = net(window), jax.jacrev(net)(window)
    elapsed = jnp.cumsum(frames.dt)
    dt = elapsed[-1]

    g = noise_mapping(jacobian, dt)
    transition = jnp.diag(jnp.array([1.0, 1.0, 0.0, 0.0]))
    x_prior = jnp.concatenate([carry.state[:2] + dt * velocity, velocity])
    cov = transition @ carry.covariance @ transition.T + g @ jnp.diag(_sensor_variances(dt)) @ g.T

    # Causal frames before the last: along the velocity of the last update.
    drift = carry.state[:2] + elapsed[:-1, None] * carry.state[2:]
    between = jnp.concatenate(
        [drift, jnp.broadcast_to(carry.state[2:], (num_steps - 1, 2))], axis=-1
    )
    predicted = jnp.concatenate([between, x_prior[None]], axis=0)

    speed, psi = gnss.z[2], gnss.z[3]
    position_ok = gnss.available & jnp.isfinite(gnss.z[:2])
    velocity_ok = gnss.available & jnp.isfinite(speed) & jnp.isfinite(psi)
    safe_speed = jnp.where(velocity_ok, speed, 0.0)
    safe_psi = jnp.where(velocity_ok, psi, 0.0)
    z = jnp.concatenate([
        jnp.where(position_ok, gnss.z[:2], x_prior[:2]),
        jnp.where(velocity_ok, safe_speed * jnp.stack([jnp.cos(safe_psi), jnp.sin(safe_psi)]),
                  x_prior[2:]),
    ])
    mask = jnp.concatenate([position_ok, jnp.stack([velocity_ok, velocity_ok])])
    variance = jnp.array([_POSITION_VAR, _POSITION_VAR, _VELOCITY_VAR, _VELOCITY_VAR])
    x, cov = ekf.masked_update(x_prior, cov, z - x_prior, variance, mask.astype(cov.dtype))

    next_carry = AgrobotCarry(x, cov, history, heading, jnp.ones((), bool))
    return next_carry, schema.Estimates(_as_schema_state(predicted), _as_schema_state(x))


def run(
    params: chex.ArrayTree, carry: AgrobotCarry, cycles: schema.Cycles
) -> tuple[AgrobotCarry, schema.Estimates]:
    """Agrobot over N cycles of one vehicle, one ``lax.scan``."""
    chex.assert_rank(cycles.frames.dt, 2)
    return jax.lax.scan(functools.partial(cycle, params), carry, cycles)


def method(params: chex.ArrayTree) -> Method:
    """Agrobot as a :class:`jaxfuse.baselines.Method` (no heading)."""
    return Method("Agrobot", params, init_carry, run, has_heading=False)


# --- training -------------------------------------------------------------------------


class TrainSettings(NamedTuple):
    """Training settings (the code's lr and batch; far fewer steps, for a CPU)."""

    steps: int = 1500
    batch_size: int = 64
    learning_rate: float = 1e-3
    max_windows: int = 20000
    seed: int = 0


def training_windows(drives: Sequence[schema.Drive], max_windows: int, seed: int):
    """Full-history windows ``[W, 100, 10]`` and targets ``[W, 2]`` of batched drives,
    a seeded random subset of at most ``max_windows``."""
    inputs, targets = [], []
    for drive in drives:
        windows = np.asarray(jax.jit(drive_windows)(drive))
        velocity, full = window_targets(drive)
        inputs.append(windows[full])
        targets.append(velocity[full])
    inputs, targets = np.concatenate(inputs), np.concatenate(targets)
    keep = batching.epoch_order(seed, _SUBSET_STREAM, 0, len(inputs))[:max_windows]
    return inputs[keep], targets[keep]


def train(
    inputs: np.ndarray, targets: np.ndarray, settings: TrainSettings, log_every: int = 100
) -> tuple[chex.ArrayTree, list[tuple[int, float]]]:
    """Fit the TCN with Adam on MSE (both heads), minibatches in seeded shuffled epochs.

    Args:
      inputs: ``[W, 100, 10]`` windows.
      targets: ``[W, 2]`` velocities (m/s).
      settings: :class:`TrainSettings`.
      log_every: record the mean training loss every this many steps.

    Returns:
      (trained params, [(step, mean loss over the last ``log_every`` steps)]).
    """
    variables = init_params(jax.random.key(settings.seed))
    optimizer = optax.adam(settings.learning_rate)
    opt_state = optimizer.init(variables)

    def loss_fn(variables, x, y):
        return jnp.mean((Tcn().apply(variables, x) - y) ** 2)

    @jax.jit
    def step(variables, opt_state, x, y):
        loss, grads = jax.value_and_grad(loss_fn)(variables, x, y)
        updates, opt_state = optimizer.update(grads, opt_state, variables)
        return optax.apply_updates(variables, updates), opt_state, loss

    history, running = [], []
    for i in range(1, settings.steps + 1):
        batch = batching.minibatch(settings.seed, _BATCH_STREAM, i - 1, len(inputs),
                                   settings.batch_size)
        variables, opt_state, loss = step(variables, opt_state, inputs[batch], targets[batch])
        running.append(float(loss))
        if i % log_every == 0 or i == settings.steps:
            history.append((i, float(np.mean(running))))
            running = []
    return variables, history


def save(params: chex.ArrayTree, directory: str | os.PathLike, log: dict) -> None:
    """Write ``DIR/agrobot_params.msgpack`` (behind a SHA-256 header) and
    ``DIR/agrobot_train.json``, each atomically (:mod:`jaxfuse.integrity`)."""
    os.makedirs(directory, exist_ok=True)
    integrity.write_bytes_record(os.path.join(directory, PARAMS_FILE),
                                 serialization.to_bytes(params))
    text = json.dumps(log, indent=1).encode()
    integrity.atomic_write(os.path.join(directory, LOG_FILE), lambda f: f.write(text))


def load(directory: str | os.PathLike) -> chex.ArrayTree:
    """Read parameters written by :func:`save`.

    Raises:
      jaxfuse.integrity.DamagedFileError: the file is truncated or changed (digest), of
        an older format, or not this TCN's parameters (train again).
      FileNotFoundError: no file.
    """
    path = os.path.join(directory, PARAMS_FILE)
    data = integrity.read_bytes_record(path)
    template = init_params(jax.random.key(0))
    try:
        params = serialization.from_bytes(template, data)
    except Exception as e:  # msgpack and flax raise several types on foreign bytes
        raise integrity.DamagedFileError(path, f"not Agrobot's parameters ({e})") from e
    if integrity.tree_structure(params) != integrity.tree_structure(template):
        raise integrity.DamagedFileError(path, "not Agrobot's parameter tree")
    return params


_MAX_WINDOWS = flags.DEFINE_integer(
    "max_windows", None, "training windows (default: config.baselines.agrobot_max_windows)")
cli.uses(cli.CONFIG, cli.OUT, cli.CACHE_DIR, cli.SEGMENTS, cli.STEPS, cli.BATCH_SIZE,
         cli.LEARNING_RATE, cli.SEED)


def main(argv):
    """Train Agrobot on the training splits of ``--config`` and save it in ``--out``.

    Defaults: ``--steps`` and ``--max_windows`` from ``config.baselines``, ``--seed``
    ``config.seed`` (as the main job trains), the rest :class:`TrainSettings`';
    ``--segments``: all.
    """
    del argv
    cli.require(cli.OUT)
    config = cli.config_or("default")
    default = TrainSettings()
    settings = TrainSettings(
        steps=cli.value_or(cli.STEPS, config.baselines.agrobot_steps),
        batch_size=cli.value_or(cli.BATCH_SIZE, default.batch_size),
        learning_rate=cli.value_or(cli.LEARNING_RATE, default.learning_rate),
        max_windows=cli.value_or(_MAX_WINDOWS, config.baselines.agrobot_max_windows),
        seed=cli.value_or(cli.SEED, config.seed),
    )
    start = time.time()
    drives = [load_split(config.data, split, cli.CACHE_DIR.value, cli.SEGMENTS.value)
              for split in ("train_short", "train_long")]
    inputs, targets = training_windows(drives, settings.max_windows, settings.seed)
    print(f"{len(inputs)} windows in {time.time() - start:.0f} s", flush=True)
    params, history = train(inputs, targets, settings)
    for step_, loss in history:
        print(f"step {step_:5d}  mse {loss:.4f}")
    log = {"settings": settings._asdict(), "loss": history, "wall_s": time.time() - start,
           "num_windows": len(inputs)}
    save(params, cli.OUT.value, log)
    print(f"saved {cli.OUT.value}/{PARAMS_FILE} after {log['wall_s']:.0f} s")


if __name__ == "__main__":
    cli.run(main)
