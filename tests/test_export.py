"""The exported filter (jaxfuse.export) run by jaxfuse.deploy: the same outputs as the
in-process filter, without Flax, and refusing shapes it was not exported for."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl import flags

from conftest import synthetic_drive, tiny_model_config
from jaxfuse import deploy, evaluate, export, pretrained, schema
from jaxfuse import filter as jf
from jaxfuse.baselines import ekf

REPO = Path(__file__).resolve().parents[1]
SCAN_CYCLES = 4
TOLERANCE = dict(rtol=1e-6, atol=1e-6)
FIELDS = ("predicted", "updated", "validity_logits", "gain", "measurement")


@pytest.fixture(scope="module")
def exported_dir(model, params, tmp_path_factory):
    return export.export(model, params, tiny_model_config(), tmp_path_factory.mktemp("export"),
                         r=20, scan_cycles=SCAN_CYCLES)


@pytest.fixture(scope="module")
def exported(exported_dir):
    return deploy.load(exported_dir)


@pytest.fixture(scope="module")
def packed(drive):
    frames, gnss = export.pack_cycles(schema.drive_cycles(drive))
    return np.asarray(frames), np.asarray(gnss)


def _assert_outputs_equal(exported, packed_outputs, outputs):
    """Each output field within 1e-6 of its own scale (at least 1): one float32 rounding
    of a logit of 4 is already 5e-7, and the exported step, its weights constants, rounds
    some sums in another order than the in-process step."""
    got = exported.unpack_outputs(packed_outputs)
    for name in FIELDS:
        want = np.asarray(getattr(outputs, name))
        scale = max(1.0, float(np.nanmax(np.abs(want), initial=0.0)))
        np.testing.assert_allclose(got[name], want, err_msg=name, rtol=TOLERANCE["rtol"],
                                   atol=TOLERANCE["atol"] * scale)


def test_exported_step_equals_the_in_process_step_over_a_drive(model, params, drive,
                                                                exported, packed):
    step = jf.make_step(model)
    carry = jf.init_carry(model, drive.initial_state)
    flat = exported.init_carry(drive.initial_state)
    cycles = schema.drive_cycles(drive)
    assert not cycles.gnss.available.all()  # missing epochs are part of the drive
    for n in range(cycles.frames.dt.shape[0]):
        carry, out = step(params, carry, jf.CycleInputs(*jax.tree.map(lambda a, n=n: a[n],
                                                                      tuple(cycles))))
        flat, packed_out = exported.step(flat, packed[0][n], packed[1][n])
        _assert_outputs_equal(exported, packed_out, out)
    np.testing.assert_allclose(np.asarray(flat), np.asarray(export.pack_carry(carry)),
                               **TOLERANCE)
    assert exported.unpack_carry(flat)["state"] == pytest.approx(np.asarray(carry.state),
                                                                 rel=1e-6, abs=1e-6)


def test_exported_scan_and_run_equal_the_in_process_run(model, params, drive, exported,
                                                        packed):
    cycles = schema.drive_cycles(drive)
    carry, out = jf.make_run(model)(params, jf.init_carry(model, drive.initial_state), cycles)
    start = exported.init_carry(drive.initial_state)
    _, scanned = exported.scan(start, packed[0][:SCAN_CYCLES], packed[1][:SCAN_CYCLES])
    _assert_outputs_equal(exported, scanned, jax.tree.map(lambda a: a[:SCAN_CYCLES], out))
    # 10 cycles: two scans of 4, then two steps.
    flat, outputs = exported.run(exported.init_carry(drive.initial_state), *packed)
    assert outputs.shape[0] == cycles.frames.dt.shape[0]
    _assert_outputs_equal(exported, outputs, out)
    np.testing.assert_allclose(np.asarray(flat), np.asarray(export.pack_carry(carry)),
                               **TOLERANCE)


def test_an_export_capped_by_the_tuned_ekf_runs_the_filter_as_evaluation_does(
        model, params, drive, packed, tmp_path):
    """With the tuned EKF's parameters the export runs that EKF in the same program and
    caps the position gain by its weight on each fix: evaluation's capped filter
    (``evaluate.learned_method``), its carry starting as ``ekf.init_carry`` does."""
    tuned = ekf.tuned_initial_params()
    directory = export.export(model, params, tiny_model_config(), tmp_path, r=20,
                              scan_cycles=SCAN_CYCLES, ekf_params=tuned)
    capped = deploy.load(directory, functions=("scan",))  # one compile: the scan
    assert capped.spec["gain_ceiling"] and capped.spec["version"] == export.VERSION
    cycles = jax.tree.map(lambda a: a[:SCAN_CYCLES], schema.drive_cycles(drive))
    method = evaluate.learned_method(model, params, gain_ceiling=tuned)
    _, out = jax.jit(method.run)(params, method.init_carry(params, drive.initial_state),
                                 cycles)
    bound_carry, bound = ekf.run(tuned, ekf.init_carry(tuned, drive.initial_state), cycles)
    start = capped.init_carry(drive.initial_state)
    ceiling_start = {k: v for k, v in capped.unpack_carry(start).items()
                     if k.startswith("ceiling.")}
    assert list(ceiling_start) == [f"ceiling.{k}" for k in (
        "state", "covariance", "rejected", "noise.total", "noise.weight", "noise.prior",
        "yaw_rate_bias", "speed_scale", "scale_evidence_s")]
    for got, want in zip(ceiling_start.values(), jax.tree.leaves(
            ekf.init_carry(tuned, drive.initial_state)), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-6)
    carry, scanned = capped.scan(start, packed[0][:SCAN_CYCLES], packed[1][:SCAN_CYCLES])
    _assert_outputs_equal(capped, scanned, out)
    got = capped.unpack_outputs(scanned)
    np.testing.assert_allclose(got["gain_ceiling"], bound.position_gain, atol=1e-6)
    assert (np.asarray(out.gain)[:, 0] < 0.2).any()  # the cap binds (FusionNet's: 0.27)
    np.testing.assert_allclose(capped.unpack_carry(carry)["ceiling.covariance"],
                               bound_carry.covariance, rtol=1e-5, atol=1e-7)
    wider = capped.unpack_carry(capped.init_carry(drive.initial_state,
                                                  ceiling_initial_std=[2.0, 2.0, 0.5, 0.1]))
    np.testing.assert_allclose(np.diag(wider["ceiling.covariance"]), [4.0, 4.0, 0.25, 0.01],
                               rtol=1e-6)
    with pytest.raises(ValueError, match="ceiling_initial_std: expected 4 positive"):
        capped.init_carry(drive.initial_state, ceiling_initial_std=[2.0, 2.0])


def test_exported_carry_says_how_old_its_start_is_its_gyro_bias_and_speed_scale(
        model, exported, drive):
    start = dict(unaided_s=120.0, yaw_rate_bias=0.003, bias_age_s=300.0, speed_scale=1.02,
                 scale_evidence_s=45.0)
    flat = exported.init_carry(drive.initial_state, **start)
    carry = jf.init_carry(model, drive.initial_state, **start)
    np.testing.assert_array_equal(np.asarray(flat), np.asarray(export.pack_carry(carry)))
    named = exported.unpack_carry(flat)
    assert named["unaided_s"] == pytest.approx(120.0)
    assert named["yaw_rate_bias"] == pytest.approx(0.003)
    assert named["bias_age_s"] == pytest.approx(300.0)
    assert named["speed_scale"] == pytest.approx(1.02)
    assert named["scale_evidence_s"] == pytest.approx(45.0)
    # Unsaid, the scale is unknown: 1, not the zeros the rest of the carry starts with.
    assert exported.unpack_carry(exported.init_carry(drive.initial_state))["speed_scale"] == 1.0
    with pytest.raises(ValueError, match="ceiling_initial_std: this export has no gain"):
        exported.init_carry(drive.initial_state, ceiling_initial_std=[2.0, 2.0, 0.5, 0.1])
    for bad in (dict(speed_scale=0.0), dict(speed_scale=1.5), dict(scale_evidence_s=-1.0)):
        with pytest.raises(ValueError, match=f"{next(iter(bad))}: .* outside"):
            exported.init_carry(drive.initial_state, **bad)


def test_a_version_1_export_starts_without_a_gyro_bias_and_refuses_one(exported, drive):
    """Exports written before the carry held the gyro bias and speed scale estimates
    (version 1): a start without them works, a start with one is refused, naming the
    field."""
    spec = json.loads(json.dumps(exported.spec))
    carry = spec["arrays"]["carry"]
    carry["fields"] = [f for f in carry["fields"] if f["name"] not in (
        "yaw_rate_bias", "bias_age_s", "speed_scale", "scale_evidence_s")]
    old = deploy.ExportedFilter(spec, None, None, validate=True, device=exported.device)
    named = old.unpack_carry(old.init_carry(drive.initial_state, unaided_s=7.0))
    np.testing.assert_array_equal(named["state"], np.asarray(drive.initial_state, np.float32))
    assert named["unaided_s"] == pytest.approx(7.0) and "yaw_rate_bias" not in named
    with pytest.raises(ValueError, match=r"yaw_rate_bias.*version 1"):
        old.init_carry(drive.initial_state, yaw_rate_bias=0.003)
    with pytest.raises(ValueError, match=r"bias_age_s.*re-export"):
        old.init_carry(drive.initial_state, bias_age_s=60.0)
    with pytest.raises(ValueError, match=r"speed_scale.*version 2 or older"):
        old.init_carry(drive.initial_state, speed_scale=1.02)


def test_filter_json_gives_shapes_channels_units_r_and_latency(exported_dir, model):
    spec = json.loads((exported_dir / export.SPEC_FILE).read_text())
    frames = spec["arrays"]["frames"]
    assert frames["shape"] == [20, 17] and frames["dtype"] == "float32"
    names = [c["name"] for c in frames["channels"]]
    assert names[: schema.IMU_DIM] == [f"imu.{n}" for n in schema.IMU_CHANNELS]
    assert names[schema.IMU_DIM: -1] == [f"chassis.{n}" for n in schema.CHASSIS_CHANNELS]
    assert names[-1] == "dt" and all(c["unit"] for c in frames["channels"])
    gnss = [c["name"] for c in spec["arrays"]["gnss"]["channels"]]
    assert gnss[:4] == ["z.x", "z.y", "z.v", "z.psi"] and gnss[-3:] == [
        "solution_type", "available", "latency"]
    carry = spec["arrays"]["carry"]
    assert carry["shape"] == [int(export.pack_carry(jf.init_carry(model, jnp.zeros(4))).size)]
    assert spec["predictions_per_update"] == 20 and spec["scan_cycles"] == SCAN_CYCLES
    assert spec["latency_s"]["accepted"] == [0.0, schema.MAX_LATENCY]
    assert spec["model_config"]["motion_hidden"] == list(tiny_model_config().motion_hidden)
    assert spec["functions"]["step"]["inputs"]["frames"] == [20, 17]


def test_an_export_refuses_another_shape_naming_the_field(exported, packed, drive):
    carry = exported.init_carry(drive.initial_state)
    r40 = np.concatenate([packed[0][0], packed[0][1]])  # 40 frames: a 2.5 Hz cycle
    with pytest.raises(ValueError, match=r"frames: expected shape \[20, 17\] .*got \[40, 17\]"):
        exported.step(carry, r40, packed[1][0])
    with pytest.raises(ValueError, match=r"gnss: expected shape \[13\] .*got \[12\]"):
        exported.step(carry, packed[0][0], packed[1][0][:12])
    with pytest.raises(ValueError, match=r"frames: expected shape \[4, 20, 17\] .*got \[3, 20"):
        exported.scan(carry, packed[0][:3], packed[1][:3])
    with pytest.raises(ValueError, match=r"carry: expected shape"):
        exported.step(carry[:-1], packed[0][0], packed[1][0])


def test_deploy_validates_values_as_the_schema_does(exported, packed, drive):
    carry = exported.init_carry(drive.initial_state)
    frames = packed[0][0].copy()
    frames[3, 6] = 36.0 * 3.6  # km/h in the speed channel
    with pytest.raises(ValueError, match=r"chassis.speed.*got 129.6 at index \[3\]"):
        exported.step(carry, frames, packed[1][0])
    gnss = packed[1][0].copy()
    gnss[12] = 80.0  # milliseconds
    with pytest.raises(ValueError, match=r"latency.*\[0.0, 1.0\] s"):
        exported.step(carry, packed[0][0], gnss)
    gnss = packed[1][0].copy()
    gnss[0], gnss[11] = np.nan, 1.0  # a message without a position: a missing epoch
    with pytest.warns(deploy.InputWarning, match="no finite position"):
        _, out = exported.step(carry, packed[0][0], gnss)
    assert exported.unpack_outputs(out)["gain"][:2].tolist() == [0.0, 0.0]


def test_a_damaged_artifact_is_refused(exported_dir, tmp_path):
    for name in (export.SPEC_FILE, *export.FILES.values()):
        (tmp_path / name).write_bytes((exported_dir / name).read_bytes())
    data = bytearray((tmp_path / export.FILES["step"]).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / export.FILES["step"]).write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged"):
        deploy.load(tmp_path)


def test_deploy_runs_in_a_process_where_flax_does_not_import(exported_dir, exported, packed,
                                                            drive, tmp_path):
    carry = exported.init_carry(drive.initial_state)
    _, expected = exported.step(carry, packed[0][0], packed[1][0])
    np.savez(tmp_path / "case.npz", state=drive.initial_state, frames=packed[0][0],
             gnss=packed[1][0], expected=np.asarray(expected))
    script = textwrap.dedent(f"""
        import sys
        sys.modules["flax"] = None  # import flax raises ImportError
        import numpy as np
        from jaxfuse import deploy
        case = np.load({str(tmp_path / "case.npz")!r})
        f = deploy.load({str(exported_dir)!r}, functions=("step",))
        _, out = f.step(f.init_carry(case["state"]), case["frames"], case["gnss"])
        np.testing.assert_allclose(np.asarray(out), case["expected"], rtol=1e-6, atol=1e-6)
        loaded = sorted(m for m in sys.modules if m.startswith(("flax", "jaxfuse.", "chex",
                                                                 "optax", "orbax")))
        assert loaded == ["flax", "jaxfuse.deploy"], loaded  # "flax": the None stub
        print("ok", f.unpack_outputs(out)["updated"].tolist())
    """)
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok")


@pytest.mark.parametrize("feature_dtype", [None, "bfloat16"])
def test_export_command_on_the_shipped_weights(tmp_path, feature_dtype):
    from jaxfuse.export import main

    flags.FLAGS.unparse_flags()
    try:
        flags.FLAGS(["prog", "--pretrained=default", f"--out={tmp_path}",
                     "--export_scan_cycles=2"]
                    + ([f"--feature_dtype={feature_dtype}"] if feature_dtype else []))
        main([])
    finally:
        flags.FLAGS.unparse_flags()
    f = deploy.load(tmp_path, functions=("step",))
    assert f.spec["source"] == {"pretrained": "default", "trained_under_gain_ceiling": False}
    model, params = pretrained.load()
    model = model.clone(feature_dtype=feature_dtype or "float32")
    assert f.spec["model_config"]["feature_dtype"] == model.feature_dtype
    drive = synthetic_drive(num_cycles=3, seed=1)
    cycles = schema.drive_cycles(drive)
    frames, gnss = (np.asarray(a) for a in export.pack_cycles(cycles))
    carry = jf.init_carry(model, drive.initial_state)
    step, steps = jf.make_step(model), []
    for n in range(cycles.frames.dt.shape[0]):  # step against step: the same fusions
        carry, out = step(params, carry, jf.CycleInputs(*jax.tree.map(lambda a, n=n: a[n],
                                                                      tuple(cycles))))
        steps.append(out)
    _, packed_out = f.run(f.init_carry(drive.initial_state), frames, gnss)
    _assert_outputs_equal(f, packed_out, jax.tree.map(lambda *a: jnp.stack(a), *steps))


def test_export_command_with_ekf_params_records_the_ceiling(tmp_path):
    """``--ekf_params`` on the command line: filter.json names the EKF it caps by and
    holds its starting carry (artifacts not compiled here: the capped test above runs
    one)."""
    from jaxfuse.export import main

    tuned = ekf.tuned_initial_params()
    ekf.save_params(tuned, tmp_path / "ekf.json")
    flags.FLAGS.unparse_flags()
    try:
        flags.FLAGS(["prog", "--pretrained=default", f"--out={tmp_path / 'out'}",
                     "--export_scan_cycles=2", f"--ekf_params={tmp_path / 'ekf.json'}"])
        main([])
    finally:
        flags.FLAGS.unparse_flags()
    spec = json.loads((tmp_path / "out" / export.SPEC_FILE).read_text())
    assert spec["gain_ceiling"] and spec["source"]["gain_ceiling_ekf"].endswith("ekf.json")
    fields = {f["name"]: f for f in spec["arrays"]["carry"]["fields"]}
    np.testing.assert_allclose(fields["ceiling.covariance"]["initial"],
                               np.diag(np.exp(2.0 * np.asarray(tuned.log_initial_std))).ravel(),
                               rtol=1e-6)
    assert fields["ceiling.state"]["from_initial_state"]
    assert [f["name"] for f in spec["arrays"]["outputs"]["fields"]][-1] == "gain_ceiling"


def test_weights_trained_under_the_ceiling_exported_without_it_get_a_warning():
    tuned = ekf.tuned_initial_params()
    capped = {"checkpoint": "W/best", "trained_under_gain_ceiling": True}
    warning = export.uncapped_warning(capped, None)
    assert "--ekf_params" in warning and "gain_ceiling" in warning
    assert export.uncapped_warning(capped, tuned) is None
    assert export.uncapped_warning({**capped, "trained_under_gain_ceiling": False}, None) is None
