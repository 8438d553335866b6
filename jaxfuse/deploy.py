"""Run an exported learned filter (:mod:`jaxfuse.export`) with only jax and numpy.

This module imports no Flax and none of jaxfuse's model code (``tests/test_export.py``
runs it in a process where ``import flax`` fails); everything it needs is in the export's
``filter.json``::

    from jaxfuse import deploy

    f = deploy.load("exported/")                 # checks digests, compiles once
    carry = f.init_carry([x, y, v, psi])         # flat [C]
    frames = f.pack_frames(imu, chassis, dt)     # [R, 17]: imu [R, 6], chassis [R, 10], dt [R]
    gnss = f.pack_gnss(z, std, num_satellites, dop, solution_type, available, latency)  # [13]
    carry, out = f.step(carry, frames, gnss)     # one cycle; the old carry is consumed
    f.unpack_outputs(out)["updated"]             # [4] x, y, v, psi

``step`` and ``scan`` check shapes (a message names the field, the shape the export was
taken for and the one given) and, with ``load(..., validate=True)`` (the default), the
values, as :func:`jaxfuse.schema.validate_inputs` does in-process. ``step_compiled`` and
``scan_compiled`` are the ahead-of-time compiled executables themselves, with no check at
all: the lowest latency, for a caller that checked its stream already. The carry argument
is donated: its buffer becomes the next carry's, so pass each call the carry the previous
one returned (a numpy carry is copied first, which is fine too).

For the lowest latency on a CPU, run the process with ``JAX_CPU_ENABLE_ASYNC_DISPATCH=false``
(each call then runs on the calling thread instead of being handed to a worker thread)
and pin it to one core (``taskset -c 0``): no hand-over between cores, and the weights
stay in that core's caches as far as they fit. The README's latency section gives the
figures.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import jax
import numpy as np
from jax import export as jax_export

SPEC_FILE = "filter.json"
FORMAT = "jaxfuse.exported_filter"
_F32_MAX = float(np.finfo(np.float32).max)


class InputWarning(UserWarning):
    """Input that was usable after a documented repair (a fix without a position)."""


def _shape_text(shape) -> str:
    return "[" + ", ".join(str(int(s)) for s in shape) + "]"


def _fields(spec: dict) -> dict[str, tuple[int, tuple[int, ...]]]:
    return {f["name"]: (f["offset"], tuple(f["shape"])) for f in spec["fields"]}


class ExportedFilter:
    """The exported step and scan, compiled, with the packing helpers of their layout.

    Attributes:
      spec: the export's ``filter.json``.
      device: where the executables run (the default device, or the CPU where the
        export is for the CPU only).
      r: predictions per update (R); scan_cycles: the scan's N.
      step_compiled: ``(carry [C], frames [R, 17], gnss [13]) -> (carry, outputs [W])``,
        unchecked.
      scan_compiled: ``(carry, frames [N, R, 17], gnss [N, 13]) -> (carry, outputs
        [N, W])``, unchecked.
    """

    def __init__(self, spec: dict, step_compiled, scan_compiled, validate: bool,
                 device: jax.Device):
        self.spec = spec
        self.device = device
        self.r = int(spec["predictions_per_update"])
        self.scan_cycles = int(spec["scan_cycles"])
        self.step_compiled = step_compiled
        self.scan_compiled = scan_compiled
        self.validate = validate
        arrays = spec["arrays"]
        self._carry = arrays["carry"]
        self._outputs = _fields(arrays["outputs"])
        self._frame_names = [c["name"] for c in arrays["frames"]["channels"]]
        self._gnss_names = [c["name"] for c in arrays["gnss"]["channels"]]
        frames = arrays["frames"]["channels"]
        self._frame_bounds = np.array([_F32_MAX if c.get("limit") is None else c["limit"]
                                       for c in frames[:-1]])
        self._frame_units = [c["unit"] for c in frames]
        self._max_dt = frames[-1]["range"][1]
        gnss = {c["name"]: c for c in arrays["gnss"]["channels"]}
        self._z_bounds = np.array([_F32_MAX if gnss[f"z.{n}"].get("limit") is None
                                   else gnss[f"z.{n}"]["limit"] for n in ("x", "y", "v", "psi")])
        self._solution_types = np.array(gnss["solution_type"]["values"], np.float32)
        self._latency_range = gnss["latency"]["range"]

    # ---- packing -------------------------------------------------------------------
    def init_carry(self, initial_state, unaided_s: float = 0.0,
                   yaw_rate_bias: float = 0.0, bias_age_s: float = 0.0,
                   speed_scale: float = 1.0, scale_evidence_s: float = 0.0,
                   ceiling_initial_std=None) -> jax.Array:
        """The carry of a filter starting at ``initial_state`` ``[4]`` (x, y, v, psi),
        dead-reckoned for ``unaided_s`` seconds (0: known exactly; a start from one GNSS
        fix should say a few seconds; see ``jaxfuse.filter.init_carry``), with the gyro
        bias estimate ``yaw_rate_bias`` (rad/s; e.g. the last drive's) learnt for
        ``bias_age_s`` seconds (the last drive's carry's), and the chassis speed's scale
        estimate ``speed_scale`` resting on ``scale_evidence_s`` seconds of GNSS speed
        (the last drive's carry's; 1 and 0: unknown). An export capped by the tuned EKF
        (``spec["gain_ceiling"]``) starts that EKF at ``initial_state`` too, with its
        fitted initial std, or ``ceiling_initial_std`` ``[4]`` (m, m, m/s, rad: for a
        start from a fix, say)."""
        carry = np.zeros(self._carry["shape"], np.float32)
        fields = _fields(self._carry)
        offset, shape = fields["state"]
        initial_state = np.asarray(initial_state, np.float32).reshape(shape)
        carry[offset: offset + 4] = initial_state
        for field in self._carry["fields"]:
            offset, size = field["offset"], int(np.prod(field["shape"]))
            if "initial" in field:
                carry[offset: offset + size] = field["initial"]
            if field.get("from_initial_state"):
                carry[offset: offset + size] = initial_state
        if ceiling_initial_std is not None:
            if "ceiling.covariance" not in fields:
                raise ValueError("ceiling_initial_std: this export has no gain ceiling; "
                                 "expected None, or export with --ekf_params")
            std = np.asarray(ceiling_initial_std, np.float32)
            if std.shape != (4,) or not np.all(np.isfinite(std) & (std > 0)):
                raise ValueError(f"ceiling_initial_std: expected 4 positive stds (m, m, m/s, "
                                 f"rad), got {std.tolist()}")
            offset, _ = fields["ceiling.covariance"]
            carry[offset: offset + 16] = np.diag(std**2).ravel()
        carry[fields["unaided_s"][0]] = unaided_s
        if "yaw_rate_bias" in fields:
            carry[fields["yaw_rate_bias"][0]] = yaw_rate_bias
        elif yaw_rate_bias:
            raise ValueError("yaw_rate_bias: this export (version 1) carries no gyro bias "
                             "estimate; expected 0.0, or re-export the model")
        if "bias_age_s" in fields:
            carry[fields["bias_age_s"][0]] = bias_age_s
        elif bias_age_s:
            raise ValueError("bias_age_s: this export carries no bias age; expected 0.0, "
                             "or re-export the model")
        ranges = {f["name"]: f.get("range") for f in self._carry["fields"]}
        for name, value, unknown in (("speed_scale", speed_scale, 1.0),
                                     ("scale_evidence_s", scale_evidence_s, 0.0)):
            if name in fields:
                low, high = ranges[name] or (0.0, np.inf)
                if not low <= value <= high:
                    raise ValueError(f"{name}: {value} is outside the estimate's range "
                                     f"[{low}, {high}]; expected e.g. the last drive's "
                                     f"carry, or {unknown} for none")
                carry[fields[name][0]] = value
            elif value != unknown:
                raise ValueError(f"{name}: this export (version 2 or older) carries no speed "
                                 f"scale estimate; expected {unknown}, or re-export the model")
        return jax.device_put(carry, self.device)

    def unpack_carry(self, carry) -> dict[str, np.ndarray]:
        """The flat carry as named arrays (``filter.json``'s carry fields)."""
        return self._unpack(np.asarray(carry), _fields(self._carry))

    def unpack_outputs(self, outputs) -> dict[str, np.ndarray]:
        """Outputs ``[..., W]`` as named arrays: ``predicted [..., R, 4]``, ``updated``,
        ``validity_logits``, ``gain`` and ``measurement``."""
        return self._unpack(np.asarray(outputs), self._outputs)

    @staticmethod
    def _unpack(vector: np.ndarray, fields) -> dict[str, np.ndarray]:
        lead = vector.shape[:-1]
        return {name: vector[..., o: o + int(np.prod(s))].reshape((*lead, *s))
                for name, (o, s) in fields.items()}

    @staticmethod
    def pack_frames(imu, chassis, dt) -> np.ndarray:
        """Frames ``[..., R, 17]`` from imu ``[..., R, 6]``, chassis ``[..., R, 10]`` and dt
        ``[..., R]`` (channel order and units: ``spec['arrays']['frames']``)."""
        return np.concatenate([np.asarray(imu, np.float32), np.asarray(chassis, np.float32),
                               np.asarray(dt, np.float32)[..., None]], axis=-1)

    @staticmethod
    def pack_gnss(z, std, num_satellites, dop, solution_type, available, latency) -> np.ndarray:
        """An epoch ``[..., 13]``: z and std ``[..., 4]``, then the scalars ``[...]``
        (solution type as its integer value, available as 1 or 0)."""
        scalars = [np.asarray(a, np.float32)[..., None]
                   for a in (num_satellites, dop, solution_type, available, latency)]
        return np.concatenate([np.asarray(z, np.float32), np.asarray(std, np.float32),
                               *scalars], axis=-1)

    # ---- checks --------------------------------------------------------------------
    def _checked(self, name: str, array, expected: tuple[int, ...], what: str):
        shape = tuple(np.shape(array))
        if shape != expected:
            raise ValueError(
                f"{name}: expected shape {_shape_text(expected)} ({what}), got "
                f"{_shape_text(shape)}; this export was taken for R = {self.r} and a scan "
                f"of {self.scan_cycles} cycles (python -m jaxfuse.export --export_r ... "
                f"--export_scan_cycles ... for others)")
        if getattr(array, "dtype", None) != np.float32:
            if not np.issubdtype(np.asarray(array).dtype, np.floating):
                raise ValueError(f"{name}: expected float32 values, got "
                                 f"{np.asarray(array).dtype}")
            array = np.asarray(array, np.float32)
        return array

    def _refuse(self, field: str, mask: np.ndarray, values: np.ndarray, expected: str):
        if np.any(mask):
            index = [int(i) for i in np.argwhere(mask)[0]]
            raise ValueError(f"{field}: expected {expected}, got "
                             f"{float(values[tuple(index)]):.6g} at index {index}")

    def _validate(self, frames, gnss):
        """:func:`jaxfuse.schema.validate_inputs`'s rules on packed arrays; returns the
        epochs with fixes that have no finite position turned into missing epochs."""
        frames, gnss = np.asarray(frames), np.asarray(gnss)
        sensors, dt = frames[..., :-1], frames[..., -1]
        z, std, quality = gnss[..., 0:4], gnss[..., 4:8], gnss[..., 8:10]
        solution, available, latency = gnss[..., 10], gnss[..., 11], gnss[..., 12]
        lo, hi = self._latency_range
        nan_ok = lambda a: np.nan_to_num(a, nan=0.0, posinf=-1.0, neginf=-1.0)
        good = (np.all(np.abs(sensors) <= self._frame_bounds)
                and np.all((dt > 0) & (dt <= self._max_dt))
                and np.all(np.abs(np.where(np.isnan(z), 0.0, z)) <= self._z_bounds)
                and np.all(nan_ok(std) >= 0) and np.all(nan_ok(quality) >= 0)
                and np.all(np.isin(solution, self._solution_types))
                and np.all((available == 0) | (available == 1))
                and np.all((latency >= lo) & (latency <= hi)))
        if not good:
            self._refuse("frames[..., 16] (dt)", ~((dt > 0) & (dt <= self._max_dt)), dt,
                         f"finite step lengths in (0, {self._max_dt}] s")
            for c, bound in enumerate(self._frame_bounds):
                column = sensors[..., c]
                label = f"frames[..., {c}] ({self._frame_names[c]})"
                self._refuse(label, ~np.isfinite(column), column, "finite values")
                self._refuse(label, np.abs(column) > bound, column,
                             f"|value| <= {bound:.4g} {self._frame_units[c]}")
            for c in range(12):
                column = gnss[..., c]
                label = f"gnss[..., {c}] ({self._gnss_names[c]})"
                self._refuse(label, np.isinf(column), column, "finite values or NaN")
                if c < 4:
                    self._refuse(label, np.abs(column) > self._z_bounds[c], column,
                                 f"|value| <= {self._z_bounds[c]:.4g}")
                elif c < 10:
                    self._refuse(label, column < 0, column, ">= 0 or NaN (not reported)")
            self._refuse("gnss[..., 10] (solution_type)", ~np.isin(solution,
                         self._solution_types), solution,
                         f"one of {self._solution_types.astype(int).tolist()}")
            self._refuse("gnss[..., 11] (available)", ~((available == 0) | (available == 1)),
                         available, "1 (a message) or 0 (none)")
            self._refuse("gnss[..., 12] (latency)", ~((latency >= lo) & (latency <= hi)),
                         latency, f"a fix age in [{lo}, {hi}] s")
        lost = (available == 1) & ~np.isfinite(z[..., :2]).all(-1)
        if np.any(lost):
            warnings.warn(f"gnss: {int(lost.sum())} available epoch(s) have no finite "
                          f"position; they are treated as missing epochs", InputWarning,
                          stacklevel=3)
            gnss = gnss.copy()
            gnss[..., 11] = np.where(lost, 0.0, available)
        return gnss

    # ---- the filter ----------------------------------------------------------------
    def step(self, carry, frames, gnss):
        """One cycle: ``(carry [C], frames [R, 17], gnss [13]) -> (carry, outputs [W])``."""
        c, f, g = self._check(carry, frames, gnss, ())
        return self._compiled("step")(c, f, g)

    def scan(self, carry, frames, gnss):
        """``scan_cycles`` cycles at once: frames ``[N, R, 17]``, gnss ``[N, 13]`` ->
        (carry, outputs ``[N, W]``)."""
        c, f, g = self._check(carry, frames, gnss, (self.scan_cycles,))
        return self._compiled("scan")(c, f, g)

    def _compiled(self, name: str):
        compiled = getattr(self, f"{name}_compiled")
        if compiled is None:
            raise ValueError(f"{name}: not compiled; load(..., functions=(..., {name!r}))")
        return compiled

    def run(self, carry, frames, gnss):
        """Any number of cycles: the scan over each ``scan_cycles`` (when compiled), then a
        step per cycle left over. Returns (carry, outputs ``[N, W]`` as numpy)."""
        n, pieces = np.shape(frames)[0], []
        scanned = 0 if self.scan_compiled is None else n - n % self.scan_cycles
        for start in range(0, scanned, self.scan_cycles):
            carry, out = self.scan(carry, frames[start: start + self.scan_cycles],
                                   gnss[start: start + self.scan_cycles])
            pieces.append(np.asarray(out))
        for i in range(scanned, n):
            carry, out = self.step(carry, frames[i], gnss[i])
            pieces.append(np.asarray(out)[None])
        width = self.spec["arrays"]["outputs"]["shape"][0]
        return carry, (np.concatenate(pieces) if pieces else np.zeros((0, width), np.float32))

    def _check(self, carry, frames, gnss, lead: tuple[int, ...]):
        arrays = self.spec["arrays"]
        what = "N = {} cycles, ".format(*lead) if lead else ""
        carry = self._checked("carry", carry, tuple(arrays["carry"]["shape"]),
                              "the flat carry of init_carry or of the previous call")
        frames = self._checked("frames", frames, (*lead, *arrays["frames"]["shape"]),
                               f"{what}R = {self.r} steps x {', '.join(self._frame_names)}")
        gnss = self._checked("gnss", gnss, (*lead, *arrays["gnss"]["shape"]),
                             f"{what}{', '.join(self._gnss_names)}")
        if self.validate:
            gnss = self._validate(frames, gnss)
        return carry, frames, gnss


def _device(platforms: list[str]) -> jax.Device:
    """The default device if the export runs on its platform, else the CPU if it does."""
    device = jax.devices()[0]
    names = {device.platform, *(["cuda", "rocm"] if device.platform == "gpu" else [])}
    if names & set(platforms):
        return device
    if "cpu" in platforms:
        return jax.devices("cpu")[0]
    raise ValueError(f"platforms: the export runs on {platforms}, this process has "
                     f"{device.platform} and no CPU platform in the export")


def _compile(path: Path, record: dict, device: jax.Device):
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise ValueError(f"{path}: damaged (its digest differs from {SPEC_FILE}'s)")
    exported = jax_export.deserialize(bytearray(data))
    sharding = jax.sharding.SingleDeviceSharding(device)
    args = [jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding)
            for a in exported.in_avals]
    return jax.jit(exported.call, donate_argnums=0).lower(*args).compile()


def load(directory: str | Path, validate: bool = True,
         functions: tuple[str, ...] = ("step", "scan")) -> ExportedFilter:
    """The exported filter in ``directory`` (written by ``python -m jaxfuse.export``),
    compiled for this machine.

    Args:
      directory: the export's folder.
      validate: whether ``step``, ``scan`` and ``run`` check input values on the host.
      functions: which of the artifacts to compile (a vehicle that streams needs only
        ``("step",)``; the others are then None).

    Raises:
      FileNotFoundError: no export there.
      ValueError: not an export of this format, or an artifact that differs from its digest.
    """
    directory = Path(directory)
    if not (directory / SPEC_FILE).exists():
        raise FileNotFoundError(f"{directory / SPEC_FILE}: no exported filter")
    spec = json.loads((directory / SPEC_FILE).read_text())
    if spec.get("format") != FORMAT:
        raise ValueError(f"{directory / SPEC_FILE}: not an exported filter ({spec.get('format')})")
    unknown = set(functions) - set(spec["functions"])
    if unknown:
        raise ValueError(f"functions: expected some of {sorted(spec['functions'])}, got "
                         f"{sorted(unknown)}")
    device = _device(spec["platforms"])
    step, scan = (_compile(directory / spec["functions"][name]["file"], spec["functions"][name],
                           device) if name in functions else None for name in ("step", "scan"))
    return ExportedFilter(spec, step, scan, validate, device)
