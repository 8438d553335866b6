"""Bad input at the public entry points: a clear error naming the field, the index, the
expectation and the value, or a warning and the documented repair."""

import jax
import ml_collections
import numpy as np
import pytest

from configs import tiny
from conftest import synthetic_drive
from jaxfuse import filter as jf
from jaxfuse import schema, training
from jaxfuse.baselines import ekf, run_method


def _edit(drive, path: str, index, value):
    """A copy of ``drive`` with ``drive.<path>[index] = value``."""
    group, field = path.split(".")
    arrays = getattr(drive, group)._asdict()
    array = np.array(arrays[field])
    array[index] = value
    return drive._replace(**{group: getattr(drive, group)._replace(**{field: array})})


BAD_INPUTS = [
    ("frames.dt", 5, 0.0, r"frames.dt: expected finite step lengths in \(0, 1.0\] s, got 0 at"),
    ("frames.dt", 5, -0.01, r"frames.dt: .* got -0.01 at index \[5\]"),
    ("frames.imu", (7, 5), np.nan,
     r"frames.imu\[..., 5\] \(gz\): expected finite values, got nan at index \[7\]"),
    ("frames.imu", (7, 5), 25.0,
     r"frames.imu\[..., 5\] \(gz\): expected \|value\| <= 10 rad/s, got 25 .*deg/s"),
    ("frames.imu", (7, 2), 9810.0, r"frames.imu\[..., 2\] \(az\): .*m/s\^2, got 9810"),
    ("frames.chassis", (3, 0), 300.0,
     r"frames.chassis\[..., 0\] \(speed\): .*<= 100 m/s, got 300 at index \[3\].*km/h"),
    ("frames.chassis", (3, 5), 540.0,
     r"frames.chassis\[..., 5\] \(steering_wheel_angle\).*rad, got 540.*degrees"),
    ("frames.chassis", (3, 9), np.inf,
     r"frames.chassis\[..., 9\] \(yaw_rate\): expected finite values, got inf"),
    ("gnss.z", (2, 3), 180.0,
     r"gnss.z\[..., 3\] \(psi\): expected \|value\| <= 6.283 rad, got 180.*degrees"),
    ("gnss.z", (2, 2), 300.0, r"gnss.z\[..., 2\] \(v\): expected \|value\| <= 100 m/s.*km/h"),
    ("gnss.z", (2, 0), np.inf,
     r"gnss.z\[..., 0\] \(x\): expected finite values or NaN \(missing\), got inf at "),
    ("gnss.std", (2, 0), -1.0, r"gnss.std: expected >= 0 or NaN .* got -1 at index \[2, 0\]"),
    ("gnss.num_satellites", 2, -3.0, r"gnss.num_satellites: expected >= 0"),
    ("gnss.dop", 2, np.inf, r"gnss.dop: expected finite values or NaN"),
    ("gnss.solution_type", 2, 9, r"gnss.solution_type: expected one of \[-1, 0, 1, 2, 3, 4\]"),
]


@pytest.fixture(scope="module")
def clean():
    return synthetic_drive(6, seed=4)


@pytest.mark.parametrize(("path", "index", "value", "message"), BAD_INPUTS,
                         ids=[f"{p}={v}" for p, _, v, _ in BAD_INPUTS])
def test_bad_values_are_refused_with_field_index_and_value(clean, path, index, value, message):
    with pytest.raises(ValueError, match=message):
        schema.validate_drive(_edit(clean, path, index, value))


def test_clean_drive_passes_unchanged(clean):
    checked = schema.validate_drive(clean)
    for a, b in zip(jax.tree.leaves(clean), jax.tree.leaves(checked), strict=True):
        np.testing.assert_array_equal(a, b)


def test_fix_without_position_becomes_a_missing_epoch(clean):
    epoch = int(np.flatnonzero(clean.gnss.available)[0])
    bad = _edit(clean, "gnss.z", (epoch, 1), np.nan)
    with pytest.warns(schema.InputWarning, match=r"1 available epoch\(s\) have no finite position"):
        checked = schema.validate_drive(bad)
    assert not checked.gnss.available[epoch]
    assert checked.gnss.available.sum() == clean.gnss.available.sum() - 1


def test_the_filter_entry_points_validate(model, params, clean):
    bad_drive = _edit(clean, "frames.imu", (7, 5), np.nan)
    bad = schema.drive_cycles(bad_drive)
    carry = jf.init_carry(model, clean.initial_state)
    with pytest.raises(ValueError, match=r"frames.imu\[..., 5\] \(gz\): expected finite"):
        jf.make_run(model)(params, carry, bad)
    one = jf.CycleInputs(*jax.tree.map(lambda a: a[0], bad))
    with pytest.raises(ValueError, match=r"frames.imu\[..., 5\] \(gz\): expected finite"):
        jf.make_step(model)(params, carry, one)
    with pytest.raises(ValueError, match=r"frames.imu\[..., 5\] \(gz\): expected finite"):
        run_method(ekf.paper_method(), jax.tree.map(lambda a: a[None], bad_drive))


def test_validation_passes_through_a_callers_jit(model, params, clean):
    """Inside an outer jit the values are traced: the run is not refused, and stays a
    differentiable component (shapes are still checked at trace time)."""
    cycles = schema.drive_cycles(clean)
    carry = jf.init_carry(model, clean.initial_state)
    run = jf.make_run(model)
    out = jax.jit(lambda c: run(params, carry, c)[1].updated)(cycles)
    assert np.isfinite(out).all()


def test_training_refuses_bad_data_naming_the_split(tmp_path):
    short = synthetic_drive(25, batch=4, seed=1)
    long_ = synthetic_drive(100, batch=4, seed=2)
    truth = np.array(long_.truth)
    truth[1, 10, 0] = np.nan
    data = training.TrainingData((short, long_._replace(truth=truth)), long_)
    with pytest.raises(ValueError, match=r"stages\[1\].truth: expected finite .* \[1, 10, 0\]"):
        training.train(tiny.get_config(), tmp_path, data=data)
    frames = short.frames._replace(dt=np.zeros_like(short.frames.dt))
    data = training.TrainingData((short._replace(frames=frames), long_), long_)
    with pytest.raises(ValueError, match=r"frames.dt: expected finite step lengths"):
        training.train(tiny.get_config(), tmp_path, data=data)


def test_configs_in_the_repository_pass_the_check():
    from configs import default, paper

    for module in (default, tiny, paper):
        training.check_config(module.get_config(), default.get_config())


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: setattr(c.train, "learing_rate", 1e-3), r"config.train.learing_rate: unknown"),
        (lambda c: c.model.__setattr__("motion_hidden", ("64",)),
         r"config.model.motion_hidden: expected a tuple"),
        (lambda c: c.train.__delattr__("batch_size"), r"config.train.batch_size: missing"),
        (lambda c: setattr(c.data, "gnss", ml_collections.ConfigDict(
            {**c.data.gnss.to_dict(), "latency_s": "80 ms"})),
         r"config.data.gnss.latency_s: expected a float like 0.08, got str '80 ms'"),
    ],
    ids=["typo", "element-type", "missing", "wrong-type"],
)
def test_config_with_unknown_keys_or_wrong_types_is_refused(edit, message):
    """ml_collections refuses some retypings at assignment; a config file can still build
    any of these (a typo creates a key, a new ConfigDict replaces a group)."""
    from configs import default

    config = tiny.get_config()
    edit(config)
    with pytest.raises(ValueError, match=message):
        training.check_config(config, default.get_config())


def test_train_py_refuses_a_bad_config_file(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    bad = tmp_path / "bad.py"
    bad.write_text("from configs import tiny\n\ndef get_config():\n    c = tiny.get_config()\n"
                   "    c.train.batchsize = 8\n    return c\n")
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "train.py", f"--config={bad}", "--noevaluate",
                          f"--workdir={tmp_path / 'w'}"], cwd=repo, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "config.train.batchsize: unknown key" in out.stderr
