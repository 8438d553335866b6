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
from jaxfuse import losses, nets, schema
from jaxfuse import training as jax_training

from .model import _HEADING, init_carry, make_run, make_step, to_numpy, to_torch
from .training import batch_loss
from .weights import from_jaxfuse, jaxfuse_tree

LATENCY = 0.085  # s: a fix latency between prediction steps (interpolated)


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


def check_equality(model: nets.FusionModel, params, num_cycles: int = 20, r: int = 20,
                   seed: int = 0, latency: float = LATENCY) -> dict[str, dict[str, float]]:
    """Run :func:`check_cycles` through jaxfuse and the torch reference with copied weights.

    jaxfuse's ``make_run`` (one scan) is compared with the reference's ``make_run``, and
    jaxfuse's ``make_step`` with its ``make_step``, cycle by cycle (on the CPU).

    Returns:
      ``{output: {"max_abs": ..., "rel": ...}}`` for predicted (m, m/s, rad), updated,
      validity_logits, gain, measurement (scan) and ``streaming_*`` (step by step): the
      largest absolute difference over all cycles, and it divided by the output's
      largest magnitude (floor 1). Headings are compared wrapped. The measurement's NaN
      (nothing measured) must match exactly; a mismatch reads as infinite.
    """
    cycles = check_cycles(num_cycles, r, seed, latency)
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
                                   wrapped=field in ("predicted", "updated", "measurement"))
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
    return "\n".join(f"  {name:<26} max abs diff {d['max_abs']:.3e}   rel {d['rel']:.3e}"
                     for name, d in report.items())
