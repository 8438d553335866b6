"""The learned filter exported for deployment: serialized StableHLO that runs without Python's
model code (``jax.export``), read back by :mod:`jaxfuse.deploy`.

    python -m jaxfuse.export --checkpoint WORKDIR/best --out DIR [--export_r 20]
    python -m jaxfuse.export --pretrained default --out DIR [--feature_dtype bfloat16]

``DIR`` receives ``step.jaxexport`` (one cycle: R predictions and one update),
``scan.jaxexport`` (``--export_scan_cycles`` cycles in one call) and ``filter.json``,
which says what they take and give: every array's shape, dtype and channels, in order,
with units; the model config; R and the fix latencies the filter expects; the limits
:mod:`jaxfuse.deploy` validates inputs against; the SHA-256 of each artifact.

Choices, each measured (see the README's latency section):

* **Packed arrays.** A cycle's frames are one ``[R, 17]`` array (the 6 IMU channels, the
  10 chassis channels, dt), its epoch one ``[13]`` array (z, std, satellites, DOP, the
  solution type and the message flag as floats, the latency), the carry one flat ``[C]``
  array and the outputs one ``[W]`` array: 4 arguments and 2 results instead of the ~76
  leaves of the in-process pytrees, which the host parses on every call.
* **Parameters baked in** as constants of the program. Passing them as one packed vector
  was slower (XLA copies each weight out of it every call), and as a pytree of leaves it
  costs the per-leaf dispatch; baked, they are the executable's own read-only buffers and
  an artifact is self-contained.
* The carry is donated by :mod:`jaxfuse.deploy` (its buffer is reused for the next carry).

The functions are the in-process ones (:func:`jaxfuse.filter.cycle` and
:func:`jaxfuse.filter.run`) behind the packing, so their outputs equal the in-process
filter's (``tests/test_export.py``). Shapes are fixed per export (R, and N for the scan):
an export for R = 20 refuses R = 40 with a message naming the field; export again for
another rate. ``--export_platforms cpu,cuda`` writes one artifact that runs on either.
``--feature_dtype bfloat16`` exports the model with the matmuls that read the inputs alone
in bfloat16 (``nets.matmul_dtype``; ``filter.json``'s model config says so).

``--ekf_params EKF.json`` exports the filter as evaluation runs it: the tuned EKF runs
beside it in the same program, and its weight on each position fix caps the learned
position gain (:func:`jaxfuse.filter.run`'s ``gain_ceiling``). The carry then also holds
the EKF's (fields ``ceiling.*``, with their starting values in ``filter.json``) and the
outputs its weight (``gain_ceiling``); without it, the export is FusionNet's gains alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import app, flags
from jax import export as jax_export

from jaxfuse import cli, integrity, nets, physics, pretrained, schema
from jaxfuse import filter as jf
from jaxfuse.baselines import ekf

FORMAT = "jaxfuse.exported_filter"
# 2: the carry gained yaw_rate_bias; 3: speed_scale and scale_evidence_s; 4: the optional
# gain ceiling (carry fields with starting values, the output gain_ceiling)
VERSION = 4
SPEC_FILE = "filter.json"
FILES = {"step": "step.jaxexport", "scan": "scan.jaxexport"}

_R = flags.DEFINE_integer("export_r", 20, "predictions per GNSS update (R) of the export")
_SCAN_CYCLES = flags.DEFINE_integer(
    "export_scan_cycles", 100, "cycles per call of the exported scan (its fixed N)")
_PLATFORMS = flags.DEFINE_list(
    "export_platforms", ["cpu"], "platforms the artifacts run on (cpu, cuda, rocm, tpu)")
cli.uses(cli.CHECKPOINT, cli.PRETRAINED, cli.OUT, cli.FEATURE_DTYPE, cli.EKF_PARAMS)

# Units of the frame channels, by schema name.
_IMU_UNITS = {"ax": "m/s^2", "ay": "m/s^2", "az": "m/s^2",
              "gx": "rad/s", "gy": "rad/s", "gz": "rad/s"}
_CHASSIS_UNITS = {"speed": "m/s, negative reversing", "wheel_fl": "m/s", "wheel_fr": "m/s",
                  "wheel_rl": "m/s", "wheel_rr": "m/s",
                  "steering_wheel_angle": "rad, positive left", "stationary": "0/1 flag",
                  "accel_forward": "m/s^2", "accel_lateral": "m/s^2", "yaw_rate": "rad/s"}
_IMU_LIMITS = (schema.MAX_ACCEL,) * 3 + (schema.MAX_RATE,) * 3
_CHASSIS_LIMITS = (schema.MAX_SPEED,) * 5 + (schema.MAX_STEERING, None, schema.MAX_ACCEL,
                                             schema.MAX_ACCEL, schema.MAX_RATE)
_STATE_UNITS = ("m", "m", "m/s", "rad")
_SOLUTION_TYPES = ", ".join(f"{int(s)} {s.name.lower()}" for s in schema.SolutionType)


def frame_channels() -> list[dict]:
    """The columns of a packed frame ``[R, 17]``: name, unit and |value| limit (None: none)."""
    imu = [{"name": f"imu.{n}", "unit": _IMU_UNITS[n], "limit": lim}
           for n, lim in zip(schema.IMU_CHANNELS, _IMU_LIMITS, strict=True)]
    chassis = [{"name": f"chassis.{n}", "unit": _CHASSIS_UNITS[n], "limit": lim}
               for n, lim in zip(schema.CHASSIS_CHANNELS, _CHASSIS_LIMITS, strict=True)]
    dt = {"name": "dt", "unit": "s since the previous step", "range": [0.0, schema.MAX_DT]}
    return [*imu, *chassis, dt]


def gnss_channels() -> list[dict]:
    """The entries of a packed epoch ``[13]``: name and unit (NaN: not reported)."""
    z = [{"name": f"z.{n}", "unit": f"{u}, world frame (ENU); NaN: not measured"}
         for n, u in zip(schema.STATE_NAMES, _STATE_UNITS, strict=True)]
    z[2]["limit"], z[3]["limit"] = schema.MAX_SPEED, schema.MAX_ANGLE
    std = [{"name": f"std.{n}", "unit": f"{u}, >= 0; NaN: not reported"}
           for n, u in zip(schema.STATE_NAMES, _STATE_UNITS, strict=True)]
    return [*z, *std,
            {"name": "num_satellites", "unit": "count, >= 0; NaN: not reported"},
            {"name": "dop", "unit": "dimensionless, >= 0; NaN: not reported"},
            {"name": "solution_type", "unit": f"integer as float: {_SOLUTION_TYPES}",
             "values": [int(s) for s in schema.SolutionType]},
            {"name": "available", "unit": "1 = a message this epoch, 0 = none"},
            {"name": "latency", "unit": "s, the fix's age at its epoch",
             "range": [0.0, schema.MAX_LATENCY]}]


def carry_fields(model: nets.FusionModel) -> list[dict]:
    """The flat carry's fields in order: name and shape."""
    m, f = model.motion_window, model.motion_feature_dim
    dm, df = model.measurement_lstm, model.fusion_lstm
    return [{"name": "state", "shape": [schema.STATE_DIM], "unit": "x m, y m, v m/s, psi rad"},
            {"name": "motion_window", "shape": [m, f]},
            {"name": "measurement_lstm.c", "shape": [dm]},
            {"name": "measurement_lstm.h", "shape": [dm]},
            {"name": "fusion_lstm.c", "shape": [df]},
            {"name": "fusion_lstm.h", "shape": [df]},
            {"name": "lost_s", "shape": [2], "unit": "s (position, heading)"},
            {"name": "lost_offset", "shape": [3], "unit": "m, m, rad"},
            {"name": "unaided_s", "shape": [],
             "unit": "s the position has been dead-reckoned while moving"},
            {"name": "yaw_rate_bias", "shape": [], "unit": "rad/s, the gyro bias estimate"},
            {"name": "bias_age_s", "shape": [], "unit": "s the gyro bias estimate has learnt"},
            {"name": "speed_scale", "shape": [],
             "unit": "the chassis speed's scale estimate (1: none)",
             "range": [1.0 - physics.SPEED_SCALE_LIMIT, 1.0 + physics.SPEED_SCALE_LIMIT]},
            {"name": "scale_evidence_s", "shape": [],
             "unit": "s of GNSS speed the scale estimate rests on"}]


_CEILING_UNITS = {
    "state": "x m, y m, v m/s, psi rad: the tuned EKF's state",
    "covariance": "its covariance, (m, m, m/s, rad) squared",
    "rejected": "consecutive plausible fixes its gate refused, per component",
    "noise.total": "its adaptive noise: forgetting-weighted sum of r^2 - P",
    "noise.weight": "its adaptive noise: forgetting-weighted number of samples",
    "noise.prior": "its adaptive noise: the fallback prior's remaining weight (epochs)",
    "yaw_rate_bias": "rad/s, its gyro bias estimate",
    "speed_scale": "its chassis speed scale estimate",
    "scale_evidence_s": "s of GNSS speed its scale estimate rests on"}


def ceiling_fields(ekf_params: ekf.EkfParams) -> list[dict]:
    """The carry fields of the tuned EKF that caps the gain, in order, each with its
    starting value (``initial``, flat) or, for its state, ``from_initial_state``."""
    start = ekf.init_carry(ekf_params, jnp.zeros(schema.STATE_DIM))
    fields = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(start)[0]:
        name = jax.tree_util.keystr(path)[1:]  # ".noise.total" -> "noise.total"
        field = {"name": f"ceiling.{name}", "shape": list(np.shape(leaf)),
                 "unit": _CEILING_UNITS[name]}
        if name == "state":
            field["from_initial_state"] = True
        else:
            field["initial"] = np.asarray(leaf, np.float64).ravel().tolist()
        fields.append(field)
    return fields


def output_fields(r: int, capped: bool = False) -> list[dict]:
    """The packed outputs' fields in order (see :class:`jaxfuse.filter.FilterOutputs`);
    ``capped``: with the tuned EKF's weight on the fix, the gain's cap."""
    state = "x m, y m, v m/s, psi rad"
    fields = [{"name": "predicted", "shape": [r, schema.STATE_DIM],
               "unit": f"{state}: the state after each prediction step"},
              {"name": "updated", "shape": [schema.STATE_DIM],
               "unit": f"{state}: after the update"},
              {"name": "validity_logits", "shape": [3],
               "unit": "logits (position, speed, heading)"},
              {"name": "gain", "shape": [schema.STATE_DIM], "unit": "in [0, 1]; 0 unmeasured"},
              {"name": "measurement", "shape": [schema.STATE_DIM],
               "unit": f"{state}: z of the update; NaN unmeasured"}]
    if capped:
        fields.append({"name": "gain_ceiling", "shape": [],
                       "unit": "in [0, 1]: the tuned EKF's weight on this epoch's position "
                               "fix, the most gain x and y may take; 0 where it refused it"})
    return fields


def _with_offsets(fields: list[dict]) -> tuple[list[dict], int]:
    offset = 0
    for field in fields:
        field["offset"] = offset
        offset += int(np.prod(field["shape"]))
    return fields, offset


def _split(vector: chex.Array, fields: list[dict]) -> list[chex.Array]:
    """Slices of ``vector [..., W]`` per field, reshaped to the field's shape."""
    lead = vector.shape[:-1]
    return [vector[..., f["offset"]: f["offset"] + int(np.prod(f["shape"]))].reshape(
        (*lead, *f["shape"])) for f in fields]


def _flatten(parts, lead: tuple[int, ...] = ()) -> chex.Array:
    return jnp.concatenate([jnp.reshape(p, (*lead, -1)) for p in parts], axis=-1)


def pack_carry(carry: jf.FilterCarry) -> chex.Array:
    """A :class:`jaxfuse.filter.FilterCarry` as the flat array the export carries."""
    return _flatten([carry.state, carry.motion_window, *carry.measurement_lstm,
                     *carry.fusion_lstm, carry.lost_s, carry.lost_offset, carry.unaided_s,
                     carry.yaw_rate_bias, carry.bias_age_s, carry.speed_scale,
                     carry.scale_evidence_s])


def unpack_carry(model: nets.FusionModel, vector: chex.Array) -> jf.FilterCarry:
    fields, _ = _with_offsets(carry_fields(model))
    (state, window, mc, mh, fc, fh, lost_s, lost_offset, unaided_s, bias, age, scale,
     evidence) = _split(vector, fields)
    return jf.FilterCarry(state, window, (mc, mh), (fc, fh), lost_s, lost_offset, unaided_s,
                          bias, age, scale, evidence)


def pack_capped_carry(carry: jf.FilterCarry, ceiling: ekf.EkfCarry) -> chex.Array:
    """The filter's carry and its ceiling EKF's as the flat array a capped export carries."""
    return jnp.concatenate([pack_carry(carry), _flatten(jax.tree.leaves(ceiling))])


class CeilingLayout(NamedTuple):
    """Where a capped export's carry holds its ceiling EKF's: the fields (with offsets
    past the filter's own) and the :class:`jaxfuse.baselines.ekf.EkfCarry` tree."""

    fields: list[dict]
    treedef: Any


def ceiling_layout(model: nets.FusionModel, ekf_params: ekf.EkfParams) -> CeilingLayout:
    """The layout, from concrete ``ekf_params`` (outside any trace: the starting values
    are read off :func:`jaxfuse.baselines.ekf.init_carry`)."""
    ceiling = ceiling_fields(ekf_params)
    fields, _ = _with_offsets(carry_fields(model) + ceiling)
    treedef = jax.tree.structure(ekf.init_carry(ekf_params, jnp.zeros(schema.STATE_DIM)))
    return CeilingLayout(fields[len(fields) - len(ceiling):], treedef)


def unpack_capped_carry(model: nets.FusionModel, layout: CeilingLayout,
                        vector: chex.Array) -> tuple[jf.FilterCarry, ekf.EkfCarry]:
    """The inverse of :func:`pack_capped_carry`."""
    return (unpack_carry(model, vector),
            jax.tree.unflatten(layout.treedef, _split(vector, layout.fields)))


def pack_cycles(cycles: schema.Cycles) -> tuple[chex.Array, chex.Array]:
    """Frames ``[..., R, 17]`` and epochs ``[..., 13]`` of cycles (or of one cycle)."""
    f, g = cycles.frames, cycles.gnss
    frames = jnp.concatenate([f.imu, f.chassis, f.dt[..., None]], axis=-1).astype(jnp.float32)
    scalars = [g.num_satellites, g.dop, g.solution_type, g.available, g.latency]
    gnss = jnp.concatenate([g.z, g.std, *(jnp.asarray(s, jnp.float32)[..., None]
                                          for s in scalars)], axis=-1)
    return frames, gnss.astype(jnp.float32)


def unpack_cycles(frames: chex.Array, gnss: chex.Array) -> schema.Cycles:
    """The inverse of :func:`pack_cycles`."""
    imu = frames[..., : schema.IMU_DIM]
    chassis = frames[..., schema.IMU_DIM: schema.IMU_DIM + schema.CHASSIS_DIM]
    epochs = schema.GnssEpochs(
        z=gnss[..., 0:4], std=gnss[..., 4:8], num_satellites=gnss[..., 8], dop=gnss[..., 9],
        solution_type=gnss[..., 10].astype(jnp.int32), available=gnss[..., 11] > 0.5,
        latency=gnss[..., 12])
    return schema.Cycles(schema.SensorFrames(imu, chassis, frames[..., -1]), epochs)


def pack_outputs(outputs: jf.FilterOutputs, lead: tuple[int, ...] = (),
                 gain_ceiling: chex.Array | None = None) -> chex.Array:
    extra = [] if gain_ceiling is None else [gain_ceiling]
    return _flatten([*outputs, *extra], lead)


def packed_functions(model: nets.FusionModel, params: chex.ArrayTree,
                     ekf_params: ekf.EkfParams | None = None):
    """``step(carry [C], frames [R, 17], gnss [13]) -> (carry, outputs [W])`` and
    ``scan(carry, frames [N, R, 17], gnss [N, 13]) -> (carry, outputs [N, W])``, with
    ``params`` closed over (they become constants of the exported program); with
    ``ekf_params``, the tuned EKF's weight on each fix caps the position gain."""
    params = jax.tree.map(jnp.asarray, params)
    if ekf_params is not None:
        ekf_params = jax.tree.map(jnp.asarray, ekf_params)
        layout = ceiling_layout(model, ekf_params)

    def step(carry, frames, gnss):
        cycle = unpack_cycles(frames, gnss)
        inputs = jf.CycleInputs(cycle.frames, cycle.gnss)
        if ekf_params is None:
            carry, out = jf.cycle(model, params, unpack_carry(model, carry), inputs)
            return pack_carry(carry), pack_outputs(out)
        carry, bound = unpack_capped_carry(model, layout, carry)
        bound, bound_out = ekf.cycle(ekf_params, bound, cycle)
        carry, out = jf.cycle(model, params, carry, inputs,
                              gain_ceiling=bound_out.position_gain)
        return (pack_capped_carry(carry, bound),
                pack_outputs(out, gain_ceiling=bound_out.position_gain))

    def scan(carry, frames, gnss):
        cycles, lead = unpack_cycles(frames, gnss), (frames.shape[0],)
        if ekf_params is None:
            carry, out = jf.run(model, params, unpack_carry(model, carry), cycles)
            return pack_carry(carry), pack_outputs(out, lead)
        carry, bound = unpack_capped_carry(model, layout, carry)
        bound, bound_out = ekf.run(ekf_params, bound, cycles)
        carry, out = jf.run(model, params, carry, cycles, gain_ceiling=bound_out.position_gain)
        return (pack_capped_carry(carry, bound),
                pack_outputs(out, lead, bound_out.position_gain))

    return step, scan


def _trained_latency_range() -> list[float]:
    """The fix latencies the simulator's receiver population spans (s)."""
    from jaxfuse.sim.config import get_data_config

    gnss = get_data_config("default").gnss
    ranges = [tuple(gnss.latency_range_s)]
    ranges += [tuple(p.latency_range_s) for p in gnss.profiles.values()
               if "latency_range_s" in p]
    return [min(r[0] for r in ranges), max(r[1] for r in ranges)]


def spec_of(model: nets.FusionModel, model_config: ml_collections.ConfigDict, r: int,
            scan_cycles: int, platforms, source: dict,
            ekf_params: ekf.EkfParams | None = None) -> dict:
    """What ``filter.json`` holds, before the artifacts' digests."""
    capped = ekf_params is not None
    carry, carry_size = _with_offsets(
        carry_fields(model) + (ceiling_fields(ekf_params) if capped else []))
    outputs, output_size = _with_offsets(output_fields(r, capped))
    frames, gnss = frame_channels(), gnss_channels()
    f32 = "float32"
    arrays = {
        "carry": {"shape": [carry_size], "dtype": f32, "fields": carry},
        "frames": {"shape": [r, len(frames)], "dtype": f32, "channels": frames},
        "gnss": {"shape": [len(gnss)], "dtype": f32, "channels": gnss},
        "outputs": {"shape": [output_size], "dtype": f32, "fields": outputs},
    }
    return {
        "format": FORMAT, "version": VERSION,
        "predictions_per_update": r, "scan_cycles": scan_cycles,
        "arrays": arrays,
        "functions": {
            "step": {"inputs": {"carry": [carry_size], "frames": [r, len(frames)],
                                "gnss": [len(gnss)]},
                     "outputs": {"carry": [carry_size], "outputs": [output_size]}},
            "scan": {"inputs": {"carry": [carry_size],
                                "frames": [scan_cycles, r, len(frames)],
                                "gnss": [scan_cycles, len(gnss)]},
                     "outputs": {"carry": [carry_size], "outputs": [scan_cycles, output_size]}},
        },
        "latency_s": {
            "accepted": [0.0, schema.MAX_LATENCY],
            "compensated_up_to": "one cycle (R x dt; 0.2 s at R = 20 and 100 Hz): an older "
                                 "fix is compared with the cycle's start",
            "trained": _trained_latency_range(),
        },
        "update_rate_hz_at_100hz_frames": 100.0 / r,
        "gain_ceiling": ("the tuned EKF's weight on each position fix (carry fields "
                         "ceiling.*, output gain_ceiling)" if capped else None),
        "model_config": json.loads(json.dumps(model_config.to_dict())),
        "platforms": list(platforms),
        "jax_version": jax.__version__,
        "source": source,
    }


def export(model: nets.FusionModel, params: chex.ArrayTree,
           model_config: ml_collections.ConfigDict, out_dir: str | Path, r: int = 20,
           scan_cycles: int = 100, platforms=("cpu",), source: dict | None = None,
           ekf_params: ekf.EkfParams | None = None) -> Path:
    """Export the streaming step and the scan of ``model`` with ``params`` into ``out_dir``.

    Args:
      model, params: the filter (evaluation mode: no dropout).
      model_config: the config ``model`` was built from (recorded in ``filter.json``).
      out_dir: the folder to write (created).
      r: predictions per GNSS update; scan_cycles: the scan's N.
      platforms: what the artifacts run on.
      source: where the weights came from (recorded).
      ekf_params: the tuned EKF whose weight on each fix caps the position gain, run in
        the same program; None for FusionNet's gains alone.

    Returns:
      ``out_dir``.
    """
    if r < 1 or scan_cycles < 1:
        raise ValueError(f"r and scan_cycles: expected >= 1, got {r} and {scan_cycles}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = spec_of(model, model_config, r, scan_cycles, platforms, source or {}, ekf_params)
    step, scan = packed_functions(model, params, ekf_params)
    for name, fn in (("step", step), ("scan", scan)):
        shapes = spec["functions"][name]["inputs"].values()
        args = [jax.ShapeDtypeStruct(tuple(s), jnp.float32) for s in shapes]
        exported = jax_export.export(jax.jit(fn), platforms=list(platforms))(*args)
        data = bytes(exported.serialize())
        integrity.atomic_write(out_dir / FILES[name], lambda f, d=data: f.write(d))
        spec["functions"][name] |= {"file": FILES[name],
                                    "sha256": hashlib.sha256(data).hexdigest()}
    text = json.dumps(spec, indent=1).encode()
    integrity.atomic_write(out_dir / SPEC_FILE, lambda f: f.write(text))
    for name in (SPEC_FILE, *FILES.values()):
        os.chmod(out_dir / name, 0o644)  # readable by the service that deploys them
    return out_dir


def load_weights(checkpoint: str | None, pretrained_name: str | None):
    """(model, params, model config, source record) from a checkpoint folder or shipped
    weights (exactly one); the record's ``trained_under_gain_ceiling`` says whether they
    were trained under the tuned EKF's cap (``config.train.gain_ceiling``)."""
    if (checkpoint is None) == (pretrained_name is None):
        raise ValueError("give exactly one of --checkpoint and --pretrained")
    if pretrained_name is not None:
        model, params = pretrained.load(pretrained_name)
        config = pretrained.model_config(pretrained_name)
        capped = bool(pretrained.metadata(pretrained_name).get("gain_ceiling", False))
        return model, params, config, {"pretrained": str(pretrained_name),
                                       "trained_under_gain_ceiling": capped}
    from jaxfuse import training  # orbax: only for checkpoints

    model, params = training.restore_params(checkpoint, None, set_aside=False)
    config = training.checkpoint_model_config(checkpoint)
    return model, params, config, {"checkpoint": str(Path(checkpoint).absolute()),
                                   "trained_under_gain_ceiling":
                                       training.trained_under_ceiling(checkpoint)}


def uncapped_warning(source: dict, ekf_params: ekf.EkfParams | None) -> str | None:
    """What to tell a user who exports weights trained under the tuned EKF's cap without
    that EKF (None where there is nothing to tell): FusionNet's gains alone were never
    trained to stand by themselves."""
    if ekf_params is not None or not source.get("trained_under_gain_ceiling"):
        return None
    return ("these weights were trained under the tuned EKF's cap (config.train.gain_ceiling) "
            "and are exported without it: FusionNet's gains alone, which training never "
            "scored, run (1.3 to 3 times the capped error on held-out logs). Pass "
            "--ekf_params with the EKF they were trained under "
            "(WORKDIR/baselines/ekf_tuned.json).")


def main(argv):
    """Export ``--checkpoint`` (or ``--pretrained``) into ``--out`` (see the module doc)."""
    del argv
    cli.require(cli.OUT)
    if (cli.CHECKPOINT.value is None) == (cli.PRETRAINED.value is None):
        raise app.UsageError("--checkpoint or --pretrained: give exactly one")
    model, params, config, source = load_weights(cli.CHECKPOINT.value, cli.PRETRAINED.value)
    if cli.FEATURE_DTYPE.value is not None:
        model = model.clone(feature_dtype=cli.FEATURE_DTYPE.value)
        config = ml_collections.ConfigDict(config.to_dict()
                                           | {"feature_dtype": model.feature_dtype})
    ekf_params = None
    if cli.EKF_PARAMS.value is not None:
        ekf_params = ekf.load_params(cli.EKF_PARAMS.value)
        source["gain_ceiling_ekf"] = str(Path(cli.EKF_PARAMS.value).absolute())
    warning = uncapped_warning(source, ekf_params)
    if warning is not None:
        warnings.warn(warning, stacklevel=1)
    out = export(model, params, config, cli.OUT.value, _R.value, _SCAN_CYCLES.value,
                 tuple(_PLATFORMS.value), source, ekf_params)
    spec = json.loads((out / SPEC_FILE).read_text())
    print(f"exported to {out}: R = {spec['predictions_per_update']}, scan of "
          f"{spec['scan_cycles']} cycles, platforms {spec['platforms']}; "
          f"carry [{spec['arrays']['carry']['shape'][0]}], frames "
          f"{spec['arrays']['frames']['shape']}, gnss {spec['arrays']['gnss']['shape']}, "
          f"outputs [{spec['arrays']['outputs']['shape'][0]}]"
          + ("; position gain capped by the tuned EKF's" if ekf_params is not None else ""))


if __name__ == "__main__":
    cli.run(main)
