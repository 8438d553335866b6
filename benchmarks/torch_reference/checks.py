"""Equality of the torch reference with jaxfuse: the same inputs through both with copied
weights, the largest differences of every output, loss term and gradient."""

from __future__ import annotations

import math

import common
import jax
import jax.numpy as jnp
import numpy as np
import torch

from jaxfuse import filter as jf
from jaxfuse import losses, nets, physics, schema
from jaxfuse import training as jax_training

from .model import (
    _HEADING,
    carry_from_jaxfuse,
    carry_to_jaxfuse,
    init_carry,
    make_run,
    make_step,
    to_numpy,
    to_torch,
)
from .training import batch_loss
from .weights import from_jaxfuse, jaxfuse_tree

LATENCY = 0.085  # s: a fix latency between prediction steps (interpolated)
START = (1.0, -2.0, 10.0, 0.5)  # the checks' initial state (and the recovery's truth)
# The recovery check's filter starts this far off the fixes (x m, y m, v m/s, psi rad),
# as after a long outage: beyond both recovery sizes (jf.RECOVERY_POSITION, _HEADING).
LOST_BY = (150.0, 0.0, 0.0, 0.6)
RECOVERY_CYCLES = 70  # 14 s at R = 20, about 8 s of usable fixes: both groups reset
REFUSING_SHIFT = -5.0  # FusionNet's output bias in the recovery check: gains ~0.0025
WILD_CYCLE = 6  # a lone wild fix (+60 m in x) among the consistent ones restarts the clock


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


def refusing_params(params, shift: float = REFUSING_SHIFT):
    """``params`` with FusionNet's output bias moved by ``shift``: a filter that has
    learned to refuse fixes far from its state (gains near sigmoid(-6), 0.25 %), so that a
    filter started :data:`LOST_BY` off stays lost (with the gains of 1/4 of an untrained
    one it would converge on its own before the recovery clock ran out) and only the
    recovery rule brings it back."""
    inner = dict(params["params"])
    fusion = dict(inner["fusion_net"])
    output = dict(fusion["output"])
    output["bias"] = output["bias"] + shift
    fusion["output"] = output
    inner["fusion_net"] = fusion
    return {**params, "params": inner}


def check_cycles(num_cycles: int = 20, r: int = 20, seed: int = 0,
                 latency: float = LATENCY) -> schema.Cycles:
    """``common.synthetic_cycles`` given absent data and what the filter must skip: epochs
    with no message (z NaN), fixes whose flags deny geometry (DOP 99.99, 3 satellites),
    NaN headings and speeds (the chassis then measures the speed), NaN std and satellite
    counts, no DOP, unknown solution types; steps of uneven length (8 to 12 ms) and, where
    ``latency`` > 0, fix ages of 0.5, 1 and 1.5 times it and some beyond the cycle
    (clipped to its start)."""
    cycles = common.synthetic_cycles(num_cycles, r, seed=seed)
    rng = np.random.default_rng(seed + 1)
    frames = cycles.frames
    dt = (0.01 * (1.0 + rng.uniform(-0.2, 0.2, frames.dt.shape))).astype(np.float32)
    frames = frames._replace(dt=dt)

    g = cycles.gnss
    n = np.arange(num_cycles)
    available = n % 5 != 3
    z = np.where(available[:, None], g.z, np.nan).astype(np.float32)
    z[n % 4 == 1, 3] = np.nan
    z[n % 6 == 4, 2] = np.nan  # no GNSS speed: the chassis measures it
    std = g.std.copy()
    std[n % 6 == 2, 2:] = np.nan
    sats = np.where(n % 7 == 5, np.nan, g.num_satellites)
    sats = np.where(n % 9 == 7, 3.0, sats).astype(np.float32)
    dop = np.where(n % 3 == 0, np.nan, g.dop)
    dop = np.where(n % 7 == 2, 99.99, dop).astype(np.float32)
    solution = np.where(n % 4 == 2, int(schema.SolutionType.UNKNOWN),
                        n % schema.NUM_SOLUTION_TYPES).astype(np.int32)
    age = latency * (0.5 + 0.5 * (n % 3))
    age = np.where((n % 8 == 6) & (latency > 0), 1.75 * r * 0.01, age).astype(np.float32)
    return schema.Cycles(frames, schema.GnssEpochs(z, std, sats, dop, solution, available, age))


def recovery_cycles(num_cycles: int = RECOVERY_CYCLES, r: int = 20, seed: int = 0,
                    latency: float = LATENCY) -> schema.Cycles:
    """:func:`check_cycles` (the same absent data, flags and fix ages) whose fixes agree
    with one another: the state the cycle's controls (u from the frames, no MotionNet
    correction) give from :data:`START`, at each fix's measurement time, plus small noise
    (0.3 m, 0.1 m/s, 0.005 rad), and one wild fix (+60 m in x) at :data:`WILD_CYCLE`. A
    filter started :data:`LOST_BY` off with :func:`refusing_params` refuses them
    until its recovery clocks reach ``jf.RECOVERY_S``, on usable epochs only (missing
    epochs, fixes without geometry and NaN headings hold them; the wild fix restarts the
    position's); then the position and the heading are reset to the fixes."""
    cycles = check_cycles(num_cycles, r, seed, latency)
    frames = cycles.frames
    u = np.asarray(schema.control_from_frames(frames))
    truth = np.asarray(physics.rollout(jnp.asarray(START, jnp.float32), u.reshape(-1, 3),
                                       frames.dt.reshape(-1)))
    truth = truth.reshape(num_cycles, r, schema.STATE_DIM)
    starts = np.concatenate([np.asarray(START, np.float32)[None], truth[:-1, -1]])
    fix = np.asarray(schema.state_at_fix(starts, truth, frames.dt, cycles.gnss.latency))
    rng = np.random.default_rng(seed + 2)
    noise = rng.normal(0.0, 1.0, fix.shape) * np.array([0.3, 0.3, 0.1, 0.005])
    z = np.where(np.isnan(cycles.gnss.z), np.nan, fix + noise)
    z[:, _HEADING] = (z[:, _HEADING] + np.pi) % (2 * np.pi) - np.pi
    z[WILD_CYCLE, 0] += 60.0
    return cycles._replace(gnss=cycles.gnss._replace(z=z.astype(np.float32)))


def resets(outputs: jf.FilterOutputs) -> dict[str, np.ndarray]:
    """The cycles at which the recovery reset the position (x and y gains exactly 1) and
    the heading (its gain exactly 1); sigmoid(o) of a finite logit this model gives
    stays below 1 in float32, so a gain of 1 is a reset."""
    gain = np.asarray(outputs.gain)
    return {"position": np.flatnonzero((gain[:, 0] == 1.0) & (gain[:, 1] == 1.0)),
            "heading": np.flatnonzero(gain[:, _HEADING] == 1.0)}


def _differences(name: str, jax_value, torch_value, wrapped: bool) -> dict[str, dict]:
    """Largest absolute difference, and it over the largest jax magnitude (floor 1).

    NaN must sit in the same places on both sides (where both are NaN the difference is
    0); a NaN on one side only makes both numbers infinite, so no tolerance accepts it."""
    a, b = np.asarray(jax_value, np.float64), np.asarray(torch_value, np.float64)
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    diff = np.where(nan_a | nan_b, 0.0, a - b)
    if wrapped:  # a heading of pi - eps against -pi + eps is the same heading
        diff[..., _HEADING] = (diff[..., _HEADING] + np.pi) % (2 * np.pi) - np.pi
    if (nan_a != nan_b).any():
        return {name: {"max_abs": math.inf, "rel": math.inf}}
    max_abs = float(np.max(np.abs(diff), initial=0.0))
    scale = float(np.max(np.abs(np.where(nan_a, 0.0, a)), initial=0.0))
    return {name: {"max_abs": max_abs, "rel": max_abs / max(1.0, scale)}}


def _carry_leaves(carry: jf.FilterCarry) -> dict[str, np.ndarray]:
    """A carry's fields as numpy (each LSTM's (c, h) stacked), named ``carry_<field>``."""
    return {f"carry_{name}": np.stack([np.asarray(a) for a in value])
            if isinstance(value, tuple) else np.asarray(value)
            for name, value in zip(jf.FilterCarry._fields, carry, strict=True)}


def compare(model: nets.FusionModel, params, cycles: schema.Cycles, initial,
            handoff: int | None = None, tm=None):
    """``cycles`` (one vehicle, numpy) through jaxfuse and the reference from ``initial``.

    jaxfuse's ``make_run`` (one scan) is compared with the reference's ``make_run``, and
    jaxfuse's ``make_step`` with its ``make_step``, cycle by cycle; before cycle
    ``handoff`` (if given) the two streaming filters swap carries, each converted to the
    other's (:func:`carry_from_jaxfuse`, :func:`carry_to_jaxfuse`), so the outputs after
    it hold only where every field of the carry crosses over intact.

    Returns:
      (report, outputs): the report as :func:`check_equality`'s, plus the final carries'
      fields (``carry_*``, ``streaming_carry_*``); outputs ``{"jax", "torch",
      "streaming_jax", "streaming_torch"}``, each :class:`jaxfuse.filter.FilterOutputs`
      of numpy arrays ``[N, ...]``.
    """
    initial = np.asarray(initial, np.float32)
    tm = from_jaxfuse(model, params) if tm is None else tm
    num_cycles = cycles.frames.dt.shape[0]

    jax_carry, jax_out = jf.make_run(model)(params, jf.init_carry(model, jnp.asarray(initial)),
                                            jax.tree.map(jnp.asarray, cycles))
    torch_carry, torch_out = make_run(tm)(init_carry(tm, torch.as_tensor(initial)),
                                          to_torch(cycles))
    finals = [("", jax_carry, to_numpy(torch_carry))]

    jax_step, torch_step = jf.make_step(model), make_step(tm)
    jax_carry = jf.init_carry(model, jnp.asarray(initial))
    torch_carry = init_carry(tm, torch.as_tensor(initial))
    jax_stream, torch_stream = [], []
    for n in range(num_cycles):
        if n == handoff:
            jax_carry, torch_carry = carry_to_jaxfuse(torch_carry), carry_from_jaxfuse(jax_carry)
        inputs = jax.tree.map(lambda a, n=n: a[n], jf.CycleInputs(cycles.frames, cycles.gnss))
        jax_carry, out = jax_step(params, jax_carry, jax.tree.map(jnp.asarray, inputs))
        jax_stream.append(out)
        torch_carry, out = torch_step(torch_carry, to_torch(inputs))
        torch_stream.append(to_numpy(out))
    finals.append(("streaming_", jax_carry, to_numpy(torch_carry)))

    def stack(outs):
        return jax.tree.map(lambda *x: np.stack(x), *outs)

    outputs = {"jax": jax.tree.map(np.asarray, jax_out), "torch": to_numpy(torch_out),
               "streaming_jax": stack(jax_stream), "streaming_torch": stack(torch_stream)}
    report = {}
    for prefix in ("", "streaming_"):
        a, b = outputs[prefix + "jax"], outputs[prefix + "torch"]
        for field in jf.FilterOutputs._fields:
            report |= _differences(prefix + field, getattr(a, field), getattr(b, field),
                                   wrapped=field in ("predicted", "updated", "measurement"))
    for prefix, a, b in finals:
        b = _carry_leaves(b)
        for name, value in _carry_leaves(a).items():
            report |= _differences(prefix + name, value, b[name], wrapped=name == "carry_state")
    return report, outputs


def check_equality(model: nets.FusionModel, params, num_cycles: int = 20, r: int = 20,
                   seed: int = 0, latency: float = LATENCY,
                   recovery: int = RECOVERY_CYCLES) -> dict[str, dict[str, float]]:
    """Run :func:`check_cycles` and :func:`recovery_cycles` through jaxfuse and the torch
    reference with copied weights (:func:`compare`, on the CPU).

    The first starts at :data:`START`; the second (``recovery`` cycles, none if 0) starts
    :data:`LOST_BY` off its consistent fixes, with :func:`refusing_params`, so the
    recovery rule resets the position and the heading, and its streaming filters swap
    carries a third of the way in (their recovery clocks then part counted).

    Returns:
      ``{output: {"max_abs": ..., "rel": ...}}`` for predicted (m, m/s, rad), updated,
      validity_logits, gain, measurement (scan), ``streaming_*`` (step by step) and the
      final carries' fields (``carry_*``, ``streaming_carry_*``); the recovery segment's
      with the prefix ``recovery_``: the largest absolute difference over all cycles, and
      it divided by the output's largest magnitude (floor 1). Headings are compared
      wrapped. The measurement's NaN (nothing measured) must match exactly; a mismatch
      reads as infinite.
    """
    tm = from_jaxfuse(model, params)
    report, _ = compare(model, params, check_cycles(num_cycles, r, seed, latency), START,
                        tm=tm)
    if recovery:
        lost, _ = compare(model, refusing_params(params),
                          recovery_cycles(recovery, r, seed, latency),
                          np.add(START, LOST_BY), handoff=recovery // 3)
        report |= {f"recovery_{name}": d for name, d in lost.items()}
    return report


def check_loss_equality(model: nets.FusionModel, params, loss_config, batch: schema.Drive):
    """jaxfuse's ``training.batch_loss`` and its gradient against the reference's
    ``batch_loss`` and autograd, without dropout (evaluation mode on both sides) and
    without augmentation (the batch as given).

    Args:
      batch: segments (numpy) with a leading ``[B]`` axis.

    Returns:
      ``{"loss_" + term: {"max_abs", "rel"}, "grad": {"max_abs", "rel"}}``: each loss
      term's difference (rel: over its magnitude) and the largest difference over all
      gradient entries (rel: over the largest jax gradient entry).
    """
    def loss_fn(p):
        terms = jax_training.batch_loss(model, p, jax.tree.map(jnp.asarray, batch), loss_config)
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


def with_receiver_flags(batch: schema.Drive, latency: float = LATENCY) -> schema.Drive:
    """A batch (numpy) whose fixes are ``latency`` s old (0.5 to 1.5 times, by epoch) and
    whose flags deny geometry on some epochs (DOP 99.99, 3 satellites), so that the loss
    check covers the latency interpolation and the usable gating."""
    g = batch.gnss
    n = np.arange(g.available.shape[-1])
    age = np.broadcast_to(latency * (0.5 + 0.5 * (n % 3)), g.available.shape)
    dop = np.where(n % 4 == 1, 99.99, g.dop).astype(np.float32)
    sats = np.where(n % 5 == 2, 3.0, g.num_satellites).astype(np.float32)
    gnss = g._replace(latency=age.astype(np.float32), dop=dop, num_satellites=sats)
    return batch._replace(gnss=gnss)


def format_report(report: dict[str, dict[str, float]]) -> str:
    return "\n".join(f"  {name:<42} max abs diff {d['max_abs']:.3e}   rel {d['rel']:.3e}"
                     for name, d in report.items())
