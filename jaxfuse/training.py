"""Training: the train state and step, the paper's two-stage loop, checkpoints and sharding.

* The train step is one jitted function over a batch of segments: the filter's scan runs
  inside ``value_and_grad``, vmapped over the batch; no Python work per frame.
* Two stages (Section IV): 5 s segments first (stable convergence, no exploding
  gradients), then fine-tuning on 20 s segments. One AdamW (paper: initial rate 0.01) with
  warm-up and cosine decay over both stages, and global-norm gradient clipping.
* Data parallel over every local device: a 1-D ``jax.sharding.Mesh`` named ``data``, the
  batch sharded along it, parameters and optimiser state replicated; XLA inserts the
  gradient all-reduce. The same code runs on one CPU, on forced host devices
  (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) and on GPUs. For several hosts,
  call ``jax.distributed.initialize()`` before :func:`train_and_evaluate` (each host then
  sees the global mesh through ``jax.devices()``; the batch size must divide by the
  device count) and feed each host its slice of the batch.
* Validation and ``WORKDIR/best`` use an exponential moving average of the parameters
  (``config.train.average_decay``, :func:`average_params`): at the paper's learning rate
  the parameters of successive checkpoints differ in validation loss by tens of percent,
  so picking the best single step is a lottery that the average mostly removes.
* Everything a run does is a function of ``(config, step)``: the order of segments in an
  epoch comes from ``(seed, stage, epoch)`` and the dropout key from ``(seed, step)``. So
  a checkpoint holds parameters, optimiser state and the step (which is the data position
  and the RNG state), and a run killed at any moment resumes from its last checkpoint to
  the same result as an uninterrupted run.
* Orbax ``CheckpointManager``s write ``WORKDIR/checkpoints`` (the latest few, for
  resuming) and ``WORKDIR/best`` (the best by validation loss, for evaluation). Orbax
  writes into a temporary directory and renames it when complete, so a save interrupted by
  kill -9 is never mistaken for a checkpoint.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from jaxfuse import augment, integrity, losses, nets, schema, training_data
from jaxfuse import filter as jf
from jaxfuse.baselines import ekf
from jaxfuse.batching import epoch_order
from jaxfuse.training_data import TrainingData

STAGES = (("short", "train_short", "short_epochs"), ("long", "train_long", "long_epochs"))


class TrainState(NamedTuple):
    """Parameters, optimiser state, the parameters' moving average (``optax.ema``'s
    state, see :func:`average_params`) and the global step (the data position and RNG
    state)."""

    step: chex.Array
    params: chex.ArrayTree
    opt_state: chex.ArrayTree
    average: optax.EmaState


def init_state(params: chex.ArrayTree, optimizer: optax.GradientTransformation) -> TrainState:
    """The train state at step 0 from ``params``."""
    return TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params),
                      optax.ema(0.0).init(params))


def average_params(state: TrainState, decay: float) -> chex.ArrayTree:
    """The debiased exponential moving average of the parameters over the steps so far
    (``decay`` as trained with; 0: the current parameters)."""
    if decay == 0.0:
        return state.params
    return optax.tree.bias_correction(state.average.ema, decay, state.average.count)


class Plan(NamedTuple):
    """Which stage, epoch and batch a global step trains on."""

    stage: int
    epoch: int
    batch: int


# The config.train fields the compiled train step depends on (make_optimizer's and the
# parameters' moving average).
OPTIMIZER_FIELDS = ("learning_rate", "warmup_steps", "grad_clip_norm", "weight_decay",
                    "average_decay", "frozen")


def frozen_labels(params: chex.ArrayTree, frozen) -> chex.ArrayTree:
    """``"frozen"`` for every leaf of the modules named in ``frozen`` (``motion_net``,
    ``measurement_net``, ``classifier``, ``fusion_net``), ``"trained"`` for the rest.

    Raises:
      ValueError: a name in ``frozen`` that is no module of ``params``.
    """
    modules = params["params"]
    unknown = sorted(set(frozen) - set(modules))
    if unknown:
        raise ValueError(f"config.train.frozen: {unknown[0]!r} is no module of the model; "
                         f"expected names among {sorted(modules)}")
    return {"params": {name: jax.tree.map(lambda _, n=name: "frozen" if n in frozen
                                          else "trained", module)
                       for name, module in modules.items()}}


def make_optimizer(train_config: ml_collections.ConfigDict, total_steps: int):
    """Global-norm clipping then AdamW with warm-up and cosine decay (reads
    ``OPTIMIZER_FIELDS`` of ``train_config``); the modules in ``train_config.frozen``
    get no update (and no weight decay), and the clipping norm is over the others."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=train_config.learning_rate,
        warmup_steps=min(train_config.warmup_steps, max(total_steps - 1, 1)),
        decay_steps=max(total_steps, 2),
        end_value=train_config.learning_rate * 1e-2,
    )
    trained = optax.chain(
        optax.clip_by_global_norm(train_config.grad_clip_norm),
        optax.adamw(schedule, weight_decay=train_config.weight_decay),
    )
    frozen = tuple(train_config.frozen)
    if not frozen:
        return trained
    return optax.multi_transform({"trained": trained, "frozen": optax.set_to_zero()},
                                 lambda params: frozen_labels(params, frozen))


class Ceiling(NamedTuple):
    """The tuned EKF whose position gains cap the learned filter's in training and
    validation, as evaluation caps them (:func:`jaxfuse.evaluate.learned_method`).

    Attributes:
      ekf_params: :class:`jaxfuse.baselines.ekf.EkfParams`.
      drift_per_s: ``[4]`` how fast a dead-reckoned start's error grows (m/s, m/s, m/s^2,
        rad/s): the EKF starts with its fitted std, grown by this times the start's
        ``unaided_s``, so a start that is metres off is not held there by a gain sized
        for a known start.
    """

    ekf_params: ekf.EkfParams
    drift_per_s: chex.Array


def load_ceiling(config: ml_collections.ConfigDict, ekf_params_path: str | Path) -> Ceiling:
    """:class:`Ceiling` of the tuned EKF saved at ``ekf_params_path``, a dead-reckoned
    start's error growing as training's perturbed starts' do
    (``config.augment.outage_error_rate``)."""
    return Ceiling(ekf.load_params(str(ekf_params_path)),
                   jnp.asarray(config.augment.outage_error_rate, jnp.float32))


def ceiling_gains(ceiling: Ceiling, start_state: chex.Array, unaided_s: chex.Array,
                  cycles: schema.Cycles) -> chex.Array:
    """``[N]`` the position gain ceiling of one segment's cycles (``gain_ceiling`` of
    :func:`jaxfuse.filter.run`) from ``start_state`` ``[4]`` dead-reckoned for
    ``unaided_s`` seconds."""
    fitted = jnp.exp(ceiling.ekf_params.log_initial_std)
    std = jnp.hypot(fitted, ceiling.drift_per_s * unaided_s)
    return ekf.position_gains(ceiling.ekf_params, start_state, cycles, initial_std=std)


def segment_loss(model, params, drive: schema.Drive, loss_config, dropout_rng=None,
                 start_state=None, unaided_s=0.0, yaw_rate_bias=0.0, bias_age_s=0.0,
                 motion: jf.MotionOutputs | None = None, ceiling: Ceiling | None = None):
    """:class:`jaxfuse.losses.LossTerms` of the filter on one segment, started from
    ``start_state`` ``[4]`` (default: the truth, ``drive.initial_state``) dead-reckoned
    for ``unaided_s`` seconds, with the gyro bias estimate ``yaw_rate_bias`` (rad/s)
    learnt for ``bias_age_s`` seconds; ``motion``: MotionNet's outputs on its frames, if
    computed already (:func:`jaxfuse.filter.run`); ``ceiling``: the EKF whose position
    gains cap the learned filter's (:class:`Ceiling`), or None for FusionNet's alone."""
    start = drive.initial_state if start_state is None else start_state
    carry = jf.init_carry(model, start, unaided_s, yaw_rate_bias, bias_age_s)
    cycles = schema.drive_cycles(drive)
    gain_ceiling = (None if ceiling is None
                    else ceiling_gains(ceiling, start, jnp.asarray(unaided_s), cycles))
    _, out = jf.run(model, params, carry, cycles, dropout_rng, motion=motion,
                    gain_ceiling=gain_ceiling)
    return losses.total_loss(
        out.predicted, out.updated, out.validity_logits, drive, loss_config, out.gain, start,
        out.measurement,
    )


def batch_loss(model, params, batch: schema.Drive, loss_config, dropout_rng=None,
               starts: augment.Starts | None = None, ceiling: Ceiling | None = None):
    """Mean :class:`LossTerms` over a batch of segments (leading axis); ``starts``: the
    filters' initial states (default: the truth, just measured); ``ceiling``: as for
    :func:`segment_loss`.

    MotionNet runs once over the windows of every segment (:func:`jaxfuse.filter.
    motion_outputs`), outside the vmap over segments: under two vmaps its layers' kernel
    gradients would contract over segments and frames, which XLA on a CPU canonicalises
    by copying each layer's activations (a fifth of a paper-sized step at batch 256)."""
    size = batch.truth.shape[0]
    keys = motion_key = None
    if dropout_rng is not None:
        dropout_rng, motion_key = jax.random.split(dropout_rng)
        keys = jax.random.split(dropout_rng, size)
    if starts is None:
        zeros = jnp.zeros(size)
        starts = augment.Starts(batch.initial_state, zeros, zeros, zeros)
    frames = jax.vmap(schema.drive_cycles)(batch).frames  # [S, N, R, ...]
    motion = jf.motion_outputs(
        model, params, jax.tree.map(lambda a: a.reshape(-1, *a.shape[2:]), frames), motion_key)
    motion = jax.tree.map(lambda a: a.reshape(size, -1, *a.shape[1:]), motion)
    terms = jax.vmap(
        lambda drive, key, start, motion: segment_loss(model, params, drive, loss_config, key,
                                                       *start, motion=motion, ceiling=ceiling)
    )(batch, keys, starts, motion)
    return jax.tree.map(jnp.mean, terms)


def make_train_step(model, optimizer, loss_config, seed: int,
                    augment_config: ml_collections.ConfigDict | None = None,
                    average_decay: float = 0.0):
    """``train_step(state, batch, ceiling=None) -> (state, LossTerms)``, jitted; dropout
    on, and the receiver's reports randomised (:mod:`jaxfuse.augment`) unless
    ``augment_config`` is None; the parameters' moving average decays by
    ``average_decay`` per step; ``ceiling``: :class:`Ceiling` or None."""
    averaging = optax.ema(average_decay)

    def train_step(state: TrainState, batch: schema.Drive, ceiling: Ceiling | None = None):
        rng = jax.random.fold_in(jax.random.key(seed), state.step)
        starts = None
        if augment_config is not None:
            rng, augment_key = jax.random.split(rng)
            batch, starts = augment.augment_batch(batch, augment_key, augment_config)

        def loss_fn(params):
            terms = batch_loss(model, params, batch, loss_config, rng, starts, ceiling)
            return terms.total, terms

        grads, terms = jax.grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        _, average = averaging.update(params, state.average)
        return TrainState(state.step + 1, params, opt_state, average), terms

    return jax.jit(train_step, donate_argnums=0)


def make_eval_loss(model, loss_config):
    """``eval_loss(params, batch, ceiling=None) -> LossTerms``, jitted; dropout off."""
    return jax.jit(lambda params, batch, ceiling=None: batch_loss(
        model, params, batch, loss_config, ceiling=ceiling))


# The jitted steps of recent train() calls, by configuration: a process that trains
# again with the same settings (a sweep over seeds of data, a resumed or repeated run,
# the test suite) reuses their compiled executables instead of compiling again.
_COMPILED: dict[str, tuple] = {}
_COMPILED_KEEP = 4


def compiled_steps(config: ml_collections.ConfigDict, total_steps: int):
    """``(model, optimizer, train_step, eval_loss)`` for ``config`` and ``total_steps``
    (the learning-rate schedule's length), built once per process and configuration."""
    optimizer_fields = {k: config.train[k] for k in OPTIMIZER_FIELDS}
    key = json.dumps([_plain(config[k].to_dict()) for k in ("model", "loss", "augment")]
                     + [optimizer_fields, config.seed, total_steps], sort_keys=True, default=str)
    if key not in _COMPILED:
        model = nets.make_model(config.model)
        optimizer = make_optimizer(config.train, total_steps)
        _COMPILED[key] = (model, optimizer,
                          make_train_step(model, optimizer, config.loss, config.seed,
                                          config.augment, config.train.average_decay),
                          make_eval_loss(model, config.loss))
        while len(_COMPILED) > _COMPILED_KEEP:
            _COMPILED.pop(next(iter(_COMPILED)))
    return _COMPILED[key]


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh, axis ``data``, over ``devices`` (default: every device)."""
    return Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def shard_batch(batch: schema.Drive, mesh: Mesh) -> schema.Drive:
    """Place a batch split along its leading axis over the mesh."""
    return jax.device_put(batch, NamedSharding(mesh, PartitionSpec("data")))


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def steps_per_epoch(num_segments: int, batch_size: int) -> int:
    return num_segments // batch_size


def plan_of(step: int, stage_steps: tuple[int, int], stage_epochs: tuple[int, int]) -> Plan:
    """The stage, epoch and batch a global step trains on."""
    for stage, (per_epoch, epochs) in enumerate(zip(stage_steps, stage_epochs, strict=True)):
        if step < per_epoch * epochs:
            return Plan(stage, step // per_epoch, step % per_epoch)
        step -= per_epoch * epochs
    raise ValueError(f"step {step} is past the end of training")


def check_config(config: ml_collections.ConfigDict, reference: ml_collections.ConfigDict,
                 where: str = "config") -> None:
    """Refuse a config whose keys or value types differ from ``reference`` (the default
    config: every key jaxfuse reads, with its type), naming the key.

    An int is accepted where a float is due; a sequence where a sequence is due (its
    length may differ: layer widths), with numbers where numbers are due.

    Raises:
      ValueError: an unknown key (a typo creates one silently in a config file), a
        missing key or a value of the wrong type.
    """
    unknown = sorted(set(config.keys()) - set(reference.keys()))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key; expected one of "
                         f"{sorted(reference.keys())}")
    missing = sorted(set(reference.keys()) - set(config.keys()))
    if missing:
        raise ValueError(f"{where}.{missing[0]}: missing")
    for key, expected in reference.items():
        value, name = config[key], f"{where}.{key}"
        if isinstance(expected, ml_collections.ConfigDict):
            if not isinstance(value, ml_collections.ConfigDict):
                raise ValueError(f"{name}: expected a ConfigDict, got {type(value).__name__}")
            check_config(value, expected, name)
        elif not _same_kind(value, expected):
            raise ValueError(f"{name}: expected a {type(expected).__name__} like "
                             f"{expected!r}, got {type(value).__name__} {value!r}")


def _same_kind(value, expected) -> bool:
    if expected is None:
        return True
    if isinstance(expected, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(expected, bool)
    if isinstance(expected, float):
        return isinstance(value, int | float)
    if isinstance(expected, tuple | list):
        if not isinstance(value, tuple | list):
            return False
        return not expected or all(_same_kind(v, expected[0]) for v in value)
    return isinstance(value, type(expected))


def validate_training_data(data: TrainingData) -> TrainingData:
    """Each in-memory split through :func:`jaxfuse.schema.validate_drive`, and finite
    truth (the losses compare with it everywhere). Log windows were validated by their
    reader and have complete truth by construction (:mod:`jaxfuse.io.segments`)."""
    def check(name, drive):
        for field, values in (("truth", drive.truth), ("initial_state", drive.initial_state)):
            values = np.asarray(values)
            schema.refuse_first(f"{name}.{field}", ~np.isfinite(values), values,
                                "finite values")
        return schema.validate_drive(drive)

    stages = []
    for i, stage in enumerate(data.stages):
        if isinstance(stage, schema.Drive):
            stage = training_data.ArraySegments(check(f"data.stages[{i}]", stage))
        elif isinstance(stage, training_data.ArraySegments):
            stage = training_data.ArraySegments(check(f"data.stages[{i}]", stage.drive))
        stages.append(stage)
    return data._replace(stages=tuple(stages),
                         validation=check("data.validation", data.validation))


def _checkpoint_managers(workdir: Path, config):
    options = ocp.CheckpointManagerOptions(max_to_keep=config.train.keep_checkpoints, create=True)
    best_options = ocp.CheckpointManagerOptions(
        max_to_keep=1,
        create=True,
        best_fn=lambda metrics: metrics["validation_loss"],
        best_mode="min",
    )
    return (
        ocp.CheckpointManager(workdir / "checkpoints", options=options),
        ocp.CheckpointManager(workdir / "best", options=best_options),
    )


def _save(manager, step: int, state: TrainState, meta: dict, metrics=None):
    # Digests of what was saved: a checkpoint damaged on disk later is detected on restore.
    meta = {**meta, "state_sha256": integrity.tree_digest(state),
            "params_sha256": integrity.tree_digest(state.params),
            "state_structure": integrity.tree_structure(state),
            "params_structure": integrity.tree_structure(state.params)}
    manager.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        metrics=metrics,
    )


def _restore_verified(manager, item_args, template, key: str, extract, set_aside: bool = True):
    """The newest checkpoint of ``manager`` that restores and whose digest matches.

    A damaged one (unreadable, or its contents differ from the digest saved with it) is
    moved out of the way into ``<dir>-damaged/`` with a message, and the previous one is
    tried, so training resumes from the last good state and can save that step again. A
    checkpoint of another model (its saved tree structure differs from ``template``'s) is
    not damaged: it is refused, and nothing is moved.

    Args:
      manager: an Orbax CheckpointManager.
      item_args: the ``state`` restore args.
      template: the tree to restore into (arrays or ``jax.ShapeDtypeStruct``).
      key: ``"state"`` or ``"params"``: which digest and structure of the meta to check.
      extract: restored state -> the tree they cover.
      set_aside: move damaged checkpoints aside; False: raise on the first one (read-only).

    Returns:
      (step, restored state), or None if no checkpoint is good.

    Only proven damage moves a checkpoint: contents that differ from their digest, or
    files that cannot be read back (:data:`UNREADABLE`). Any other exception (an Orbax
    upgrade, a device mismatch, running out of memory) propagates and changes nothing.

    Raises:
      ValueError: the newest readable checkpoint belongs to a different model.
    """
    expected = integrity.tree_structure(extract(template))
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        except UNREADABLE as error:
            if not set_aside:
                raise
            _set_aside(manager, step, error)
            continue
        if meta.get(f"{key}_structure", expected) != expected:
            raise ValueError(
                f"{Path(manager.directory) / str(step)}: saved by a different model or "
                f"optimiser (its parameter tree differs from this config's); restore it with "
                f"the config it was trained with, or train in another --workdir"
            )
        try:
            state = manager.restore(step, args=ocp.args.Composite(state=item_args)).state
            digest = meta.get(f"{key}_sha256")
            if digest is not None and integrity.tree_digest(extract(state)) != digest:
                raise integrity.DamagedFileError(
                    Path(manager.directory) / str(step),
                    "its contents differ from the digest saved with it")
            return step, state
        except UNREADABLE as error:
            if not set_aside:
                raise
            _set_aside(manager, step, error)
    return None


# What a checkpoint whose files cannot be read back raises (missing, truncated or garbled
# files: tensorstore and msgpack report those as ValueError), and a digest mismatch.
UNREADABLE = (OSError, EOFError, KeyError, ValueError)


def _set_aside(manager, step: int, error: Exception) -> None:
    """Move a damaged checkpoint to ``<dir>-damaged/<step>``, saying why."""
    directory = Path(manager.directory)
    aside = directory.with_name(directory.name + "-damaged") / str(step)
    aside.parent.mkdir(exist_ok=True)
    shutil.rmtree(aside, ignore_errors=True)
    shutil.move(directory / str(step), aside)
    manager.reload()
    print(f"{directory / str(step)}: damaged checkpoint ({type(error).__name__}: "
          f"{str(error).splitlines()[0][:200]}); moved to {aside}, trying the previous one")


def _plain(value):
    """A config value as JSON would give it back (tuples as lists), for comparisons."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def config_differences(saved: dict, given: dict, where: str = "config.model") -> list[str]:
    """The keys whose values differ between two (nested) config dicts, as dotted names."""
    out = []
    for key in sorted(set(saved) | set(given)):
        a, b = saved.get(key), given.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{where}.{key}")
        elif _plain(a) != _plain(b):
            out.append(f"{where}.{key} (checkpoint {_plain(a)!r}, given {_plain(b)!r})")
    return out


def _existing_checkpoint_folder(checkpoint_dir: str | Path) -> Path:
    """``checkpoint_dir`` as an absolute path, or FileNotFoundError where there is no such
    folder: Orbax's manager would create an empty one and then find nothing in it."""
    path = Path(checkpoint_dir).absolute()
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint_dir: {checkpoint_dir} is not a folder (expected "
                                f"WORKDIR/best or WORKDIR/checkpoints of a training run)")
    return path


def _newest_meta(checkpoint_dir: str | Path, key: str):
    """``key`` of the metadata of the newest readable checkpoint in ``checkpoint_dir``
    that holds it, or None. Reads only.

    Raises:
      FileNotFoundError: ``checkpoint_dir`` is not a folder.
    """
    with ocp.CheckpointManager(_existing_checkpoint_folder(checkpoint_dir)) as manager:
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                meta = manager.restore(
                    step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
            except (OSError, ValueError, KeyError):
                continue
            if key in meta:
                return meta[key]
    return None


def checkpoint_model_config(checkpoint_dir: str | Path) -> ml_collections.ConfigDict | None:
    """The model config saved with the newest readable checkpoint in ``checkpoint_dir``
    (None if no checkpoint carries one). Reads only.

    Raises:
      FileNotFoundError: ``checkpoint_dir`` is not a folder.
    """
    saved = _newest_meta(checkpoint_dir, "model_config")
    return None if saved is None else nets.with_added_fields(saved)


def trained_under_ceiling(checkpoint_dir: str | Path) -> bool:
    """Whether the newest checkpoint in ``checkpoint_dir`` was trained under the tuned
    EKF's cap (``config.train.gain_ceiling``). Reads only."""
    return bool(_newest_meta(checkpoint_dir, "gain_ceiling"))


def restore_params(checkpoint_dir: str | Path, config=None,
                   set_aside: bool = True) -> tuple[nets.FusionModel, chex.ArrayTree]:
    """The model and parameters of the latest good checkpoint in ``checkpoint_dir`` (a
    ``WORKDIR/best`` or ``WORKDIR/checkpoints`` folder), for evaluation or streaming.

    The model is built from the config saved with the checkpoint. ``config`` (a full
    config) is only needed for a checkpoint that carries none; where both exist and its
    ``model`` disagrees, the checkpoint is refused, naming the differing keys.
    ``set_aside=False`` (evaluation) only reads: a damaged checkpoint raises instead of
    being moved aside (see :func:`train`).

    Raises:
      FileNotFoundError: ``checkpoint_dir`` is not a folder, or holds no usable checkpoint.
      ValueError: no checkpoint there carries a model config and ``config`` is None, or
        the saved one differs from ``config.model``.
    """
    saved = checkpoint_model_config(checkpoint_dir)
    if saved is not None and config is not None:
        differing = config_differences(saved.to_dict(), config.model.to_dict())
        if differing:
            raise ValueError(f"{checkpoint_dir}: trained with another model config; "
                             f"differing keys: {'; '.join(differing)}")
    if saved is None and config is None:
        raise ValueError(f"{checkpoint_dir}: no checkpoint there carries a model config (it "
                         f"holds none, or only older ones); pass the config it was trained with")
    model = nets.make_model(saved if saved is not None else config.model)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
        jax.eval_shape(lambda: jf.init_params(model, jax.random.key(0))),
    )
    item = ocp.args.PyTreeRestore(
        item={"params": abstract},
        restore_args=ocp.checkpoint_utils.construct_restore_args({"params": abstract}),
        partial_restore=True,
    )
    with ocp.CheckpointManager(Path(checkpoint_dir).absolute()) as manager:
        found = _restore_verified(manager, item, {"params": abstract}, "params",
                                  lambda s: s["params"], set_aside=set_aside)
    if found is None:
        raise FileNotFoundError(f"checkpoint_dir: no usable checkpoint in {checkpoint_dir}")
    return model, found[1]["params"]


class MetricsWriter:
    """One JSON object per logged step in ``metrics.jsonl``, and TensorBoard events."""

    def __init__(self, workdir: Path):
        from tensorboardX import SummaryWriter

        self._jsonl = (workdir / "metrics.jsonl").open("a")
        self._tb = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, step: int, scalars: dict[str, float]):
        self._jsonl.write(json.dumps({"step": step, **scalars}) + "\n")
        self._jsonl.flush()
        for name, value in scalars.items():
            self._tb.add_scalar(name, value, step)

    def close(self):
        self._jsonl.close()
        self._tb.close()


def initial_model(init: str) -> tuple[ml_collections.ConfigDict, chex.ArrayTree]:
    """The model config and parameters a fine-tuning starts from (``config.train.init``).

    Args:
      init: a checkpoint folder (``WORKDIR/best``, ``WORKDIR/checkpoints``, or a
        ``WORKDIR`` holding ``best/``), the name of shipped weights (``"default"``, see
        :mod:`jaxfuse.pretrained`) or a folder they were exported into.

    Raises:
      FileNotFoundError: nothing to start from there.
    """
    from jaxfuse import pretrained

    if pretrained.is_export(init):
        _, params = pretrained.load(init)
        return pretrained.model_config(init), params
    folder = Path(init)
    if (folder / "best").is_dir():
        folder = folder / "best"
    if not folder.is_dir():
        shipped = sorted(p.name for p in pretrained.DIRECTORY.iterdir()
                         if pretrained.is_export(p))
        raise FileNotFoundError(f"config.train.init: {init} is neither a checkpoint folder "
                                f"nor shipped weights (names: {shipped})")
    saved = checkpoint_model_config(folder)
    if saved is None:
        raise FileNotFoundError(f"config.train.init: {folder} holds no checkpoint that "
                                f"carries its model config")
    _, params = restore_params(folder, set_aside=False)
    return saved, params


def train(config: ml_collections.ConfigDict, workdir: str | Path, data: TrainingData | None = None,
          stop_after: int | None = None,
          ceiling: Ceiling | None = None) -> tuple[nets.FusionModel, TrainState]:
    """Train (or resume) the learned filter; returns the model and the final state.

    Args:
      config: the full configuration (``configs/*.py``).
      workdir: where ``checkpoints/``, ``best/``, ``metrics.jsonl`` and ``tensorboard/``
        go; a run finding checkpoints there resumes from the latest.
      data: training data (default :func:`jaxfuse.training_data.load`: the simulator,
        or ``config.logs.train``'s drives cached in ``WORKDIR/log_cache``).
      stop_after: stop after this global step (a resumable partial run, for tests).
      ceiling: the tuned EKF whose position gains cap the learned filter's in every
        training and validation step (:func:`load_ceiling`), given exactly when
        ``config.train.gain_ceiling``; None: FusionNet's gains alone.

    With ``config.train.init`` the model config and the starting parameters are that
    trained model's (:func:`initial_model`); the optimiser starts afresh, and the starting
    model is validated and saved to ``best/`` as step 0, so it stays there unless a
    checkpoint validates better. A run that finds checkpoints in ``workdir`` resumes from
    them instead.
    """
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    init_params = None
    if config.train.init:
        model_config, init_params = initial_model(config.train.init)
        config = config.copy_and_resolve_references()
        config.model = model_config
        print(f"Starting from {config.train.init} (its model config).")
    data = validate_training_data(data or training_data.load(config, workdir / "log_cache"))
    tc = config.train
    if tc.gain_ceiling and ceiling is None:
        raise ValueError("config.train.gain_ceiling: training under the tuned EKF's cap needs "
                         "that EKF (ceiling=); jaxfuse.pipeline.train fits it first")
    mesh = data_mesh()
    if tc.batch_size % mesh.size:
        raise ValueError(
            f"config.train.batch_size: expected a multiple of the {mesh.size} devices, "
            f"got {tc.batch_size}"
        )
    stage_steps = tuple(steps_per_epoch(len(d), tc.batch_size) for d in data.stages)
    stage_epochs = tuple(tc[key] for _, _, key in STAGES)
    if min(stage_steps) == 0:
        raise ValueError(
            f"config.train.batch_size: {tc.batch_size} is larger than a training split "
            f"({[len(d) for d in data.stages]} segments)"
        )
    total_steps = sum(s * e for s, e in zip(stage_steps, stage_epochs, strict=True))

    model, optimizer, train_step, eval_loss = compiled_steps(config, total_steps)
    params = (jf.init_params(model, jax.random.key(config.seed)) if init_params is None
              else jax.tree.map(jnp.asarray, init_params))
    state = init_state(params, optimizer)
    latest, best = _checkpoint_managers(workdir, config)
    found = _restore_verified(latest, ocp.args.StandardRestore(state), state, "state",
                              lambda s: s)
    if found is not None:
        state = found[1]
        print(f"Resumed from {workdir / 'checkpoints'} at step {int(state.step)}.")
    # Steps past the resumed one (after a damaged checkpoint) are trained again,
    # identically, so best/ keeps what it holds and is not saved again at those steps.
    best_steps = set(best.all_steps())
    state = replicate(state, mesh)

    validation = shard_batch(data.validation, mesh)
    ceiling = None if ceiling is None else replicate(ceiling, mesh)
    writer = MetricsWriter(workdir)
    data_digest = data.digest
    end = total_steps if stop_after is None else min(stop_after, total_steps)
    first = int(state.step)

    def meta_of(step: int, plan: Plan) -> dict:
        return {"step": step, "stage": plan.stage, "epoch": plan.epoch,
                "model_config": _plain(config.model.to_dict()), "data_sha256": data_digest,
                "gain_ceiling": bool(tc.gain_ceiling)}

    if init_params is not None and first == 0 and 0 not in best_steps:
        # The model a fine-tune starts from competes for best/ too, so a fine-tune that
        # only validates worse on the held-out drives returns what it started from.
        val = float(eval_loss(state.params, validation, ceiling).total)
        _save(best, 0, state, meta_of(0, plan_of(0, stage_steps, stage_epochs)),
              metrics={"validation_loss": val})
        writer.write(0, {"validation_loss": val})
    bar = tqdm(total=total_steps, initial=first, desc="train", unit="step", dynamic_ncols=True)
    started, order_key, order = time.perf_counter(), None, None
    for step in range(first, end):
        plan = plan_of(step, stage_steps, stage_epochs)
        if order_key != (plan.stage, plan.epoch):
            order_key = (plan.stage, plan.epoch)
            order = epoch_order(
                config.seed, plan.stage, plan.epoch, len(data.stages[plan.stage])
            )
        rows = order[plan.batch * tc.batch_size : (plan.batch + 1) * tc.batch_size]
        segments = data.stages[plan.stage]
        batch = shard_batch(segments.take(rows), mesh)
        state, terms = train_step(state, batch, ceiling)
        done = step + 1
        if done % tc.log_every == 0 or done == end:
            scalars = {k: float(v) for k, v in terms._asdict().items()}
            scalars = {"loss": scalars.pop("total"), **scalars, "stage": plan.stage}
            rate = (done - first) / (time.perf_counter() - started)
            scalars["steps_per_s"] = rate
            writer.write(done, scalars)
            bar.set_postfix(stage=STAGES[plan.stage][0], loss=f"{scalars['loss']:.4g}",
                            rel=f"{scalars['relative']:.3g}", val=f"{scalars['validity']:.3g}",
                            abs=f"{scalars['absolute']:.3g}", gain=f"{scalars['gain']:.3g}")
        if done % tc.checkpoint_every == 0 or done == total_steps:
            meta = meta_of(done, plan)
            _save(latest, done, state, meta)
            # best/ holds the averaged parameters as its params: what evaluation restores.
            averaged = state._replace(params=average_params(state, tc.average_decay))
            val = float(eval_loss(averaged.params, validation, ceiling).total)
            if done not in best_steps:
                _save(best, done, averaged, meta, metrics={"validation_loss": val})
            writer.write(done, {"validation_loss": val})
        bar.update(1)
    bar.close()
    latest.wait_until_finished()
    best.wait_until_finished()
    latest.close()
    best.close()
    writer.close()
    if int(state.step) == total_steps:
        elapsed = time.perf_counter() - started
        print(f"Trained {total_steps} steps ({stage_steps[0]} x {stage_epochs[0]} on 5 s "
              f"segments, {stage_steps[1]} x {stage_epochs[1]} on 20 s) in "
              f"{elapsed:.0f} s this run.")
    return model, state
