"""A PyTorch reference of jaxfuse's learned filter, for timing it against the JAX version.

    python benchmarks/torch_reference [--config configs/paper.py] [--segments 4]
    (or, from benchmarks/: python -m torch_reference ...)

prints the equality check of the reference against jaxfuse at the config's sizes (the
package's ``__main__``; it replaces the former ``python benchmarks/torch_reference.py``).
The benchmark scripts import it as ``torch_reference`` with ``benchmarks/`` on
``sys.path``, as ``latency.py`` and ``throughput.py`` do.

The same model as :class:`jaxfuse.nets.FusionModel` driven by :func:`jaxfuse.filter.cycle`,
in eager PyTorch (float32): MotionNet (seven hidden layers, the motion feature Q tapped
before its dropout, zero-initialised output), MeasurementNet (four dense layers and an
LSTM cell), the MeasurementClassifier, FusionNet (encoder, LSTM cell, decoder, output
starting at ``gain_logit_init``), the fixed input scales, the GNSS quality inputs with
their presence flags, the control u = [chassis speed, chassis forward acceleration, IMU
yaw rate], the closed-form rollout of ``eq:pred_ctra``, the carried window of the last m
motion features, the fix compared with the state at its measurement time (each epoch's
``gnss.latency``, interpolated between the cycle's states as ``schema.state_at_fix``
does), the innovation features FusionNet reads (tanh(r / c), log(1 + |r| / c) and
log(1 + the seconds the position has gone without a fix, ``jf.unaided_clock``)) and the
gated update, with the same handling of absent data (epochs with no message, and
fixes whose flags deny geometry, ``schema.usable``, hold both LSTMs and their fix is not
used; NaN components of z give zero innovation and gain 0). Where no usable GNSS speed
exists the chassis measures the speed (the cycle's last corrected control speed, against
X_pred), so the gated update runs every cycle; ``FilterOutputs.measurement`` is the z
each update used, NaN where nothing was measured. The recovery when lost (``jf._lost``):
fixes refused (gains below 1/2) with a consistent innovation for ``jf.RECOVERY_S`` of
usable epochs reset x, y or psi to them (gain 1 there), with the clocks and the last
refused innovations in the carry (``lost_s``, ``lost_offset``; :func:`carry_from_jaxfuse`
and :func:`carry_to_jaxfuse` convert a whole carry either way). It mirrors the filter's
computation and takes its inputs as given: host-side checks that jaxfuse's entry points
run before the jitted filter are not repeated here.

Modules:

* :mod:`.model`: jaxfuse's physics and schema functions in torch, the networks
  (:class:`TorchFusionModel`) and the filter: :func:`make_step` is the streaming step (one
  cycle, R predictions and one update, batch 1, evaluation mode); :func:`make_run` runs
  many cycles in a Python loop.
* :mod:`.weights`: :func:`from_jaxfuse` builds the torch model and copies a jaxfuse
  ``params`` pytree into it; :func:`jaxfuse_tree` reads weights or gradients back in
  jaxfuse's layout.
* :mod:`.training`: :func:`make_train_step`, one training step on a batch of segments:
  the filter in training mode (dropout on), :func:`batch_loss`
  (``jaxfuse.training.batch_loss``: the relative, validity, absolute and gain terms with
  the config's weights, validity on usable epochs against the truth at each fix's
  measurement time, the gains on the measured components), backward, global-norm
  clipping and AdamW with the warm-up cosine schedule of
  ``jaxfuse.training.make_optimizer``.
* :mod:`.checks`: :func:`check_equality` and :func:`check_loss_equality` run the same
  inputs through jaxfuse and the reference with copied weights and return the largest
  differences; :func:`compare` does one segment (:func:`check_cycles`, or
  :func:`recovery_cycles` with :func:`refusing_params`, where the recovery rule fires)
  and returns the outputs too (:func:`resets` finds the recovery's cycles).

Where it differs from jaxfuse, and why:

* Like jaxfuse, :func:`run` computes what depends on no carried state (MotionNet, the
  GNSS quality inputs) for all cycles in one batched call before the recurrent loop;
  FusionNet's encoder stays one Linear over [R_n, window, innovation features], which
  jaxfuse holds as two blocks of the same matrix (:func:`load_params` joins them). The
  results are the same.
* Dropout draws its own masks (torch's generator, not ``nets.dropout_keep``'s hash): the
  same rate and scaling, different samples, so
  training steps agree in distribution, not bit for bit.
* No augmentation: jaxfuse's trainer randomises the receiver's reports
  (``jaxfuse.augment``) before each step, the reference's step trains on the batch as
  given (compare with ``training.make_train_step(..., augment_config=None)``).
* Clipping uses ``torch.nn.utils.clip_grad_norm_``, which scales by max / (norm + 1e-6)
  where optax scales by max / norm: a relative difference of 1e-6 / norm in the clipped
  gradient. Everything else in the loss and the optimiser is the same formula.

Tensors are ``[..., R, C]`` for one cycle and ``[..., N, R, C]`` for many, where the leading
``...`` is nothing (one vehicle) or ``[B]`` (a batch; torch's LSTM cells take at most one
batch axis), as in :mod:`jaxfuse.schema`; the jaxfuse NamedTuples (``SensorFrames``,
``GnssEpochs``, ``CycleInputs``, ``FilterCarry``, ``FilterOutputs``, ``LossTerms``) hold
torch tensors here. Units are jaxfuse's (SI).
"""

from .checks import (
    LATENCY,
    LOST_BY,
    START,
    check_cycles,
    check_equality,
    check_loss_equality,
    compare,
    format_report,
    perturbed_params,
    recovery_cycles,
    refusing_params,
    resets,
    with_receiver_flags,
)
from .model import (
    GNSS_INPUT_DIM,
    TorchFusionModel,
    carry_from_jaxfuse,
    carry_to_jaxfuse,
    cycle,
    default_device,
    init_carry,
    innovation_features,
    make_run,
    make_step,
    run,
    state_at_fix,
    synchronize,
    to_numpy,
    to_torch,
    usable,
)
from .training import (
    apply_gradients,
    batch_loss,
    fix_truth,
    learning_rate,
    make_optimizer,
    make_train_step,
    segment_losses,
)
from .weights import from_jaxfuse, jaxfuse_tree, load_params

__all__ = [
    "GNSS_INPUT_DIM",
    "LATENCY",
    "LOST_BY",
    "START",
    "TorchFusionModel",
    "apply_gradients",
    "batch_loss",
    "carry_from_jaxfuse",
    "carry_to_jaxfuse",
    "check_cycles",
    "check_equality",
    "check_loss_equality",
    "compare",
    "cycle",
    "default_device",
    "fix_truth",
    "format_report",
    "from_jaxfuse",
    "init_carry",
    "innovation_features",
    "jaxfuse_tree",
    "learning_rate",
    "load_params",
    "make_optimizer",
    "make_run",
    "make_step",
    "make_train_step",
    "perturbed_params",
    "recovery_cycles",
    "refusing_params",
    "resets",
    "run",
    "segment_losses",
    "state_at_fix",
    "synchronize",
    "to_numpy",
    "to_torch",
    "usable",
    "with_receiver_flags",
]
