"""Training: it learns, resumes exactly (also after kill -9), and shards over devices."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import tiny
from conftest import synthetic_drive
from jaxfuse import filter as jf
from jaxfuse import nets, pipeline, schema, training
from jaxfuse.baselines import ekf

REPO = Path(__file__).resolve().parents[1]


def _synthetic_data():
    short = synthetic_drive(25, batch=16, seed=1)
    long_ = synthetic_drive(100, batch=12, seed=2)
    return training.TrainingData(
        (short, jax.tree.map(lambda a: a[:8], long_)), jax.tree.map(lambda a: a[8:], long_)
    )


@pytest.fixture(scope="module")
def data():
    return _synthetic_data()


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("uninterrupted")
    _, state = training.train(tiny.get_config(), workdir, data=data)
    return workdir, state


def _params_equal(a, b):
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_training_reduces_the_loss_and_logs_metrics(uninterrupted, data):
    """The validation loss (dropout and randomisation off) falls from the initial
    parameters; the logged training losses are of randomised batches, too noisy over a
    few steps to compare."""
    workdir, state = uninterrupted
    config = tiny.get_config()
    model = nets.make_model(config.model)
    eval_loss = training.make_eval_loss(model, config.loss)
    initial = jf.init_params(model, jax.random.key(config.seed))
    before = float(eval_loss(initial, data.validation).total)
    assert float(eval_loss(state.params, data.validation).total) < before
    rows = [eval(line, {"NaN": float("nan")}) for line in (workdir / "metrics.jsonl").open()]
    assert all({"step", "loss"} <= r.keys() for r in rows if "loss" in r)
    assert any("validation_loss" in r for r in rows)
    assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))
    assert int(state.step) == 6


def test_resume_equals_uninterrupted_run(data, uninterrupted, tmp_path):
    config = tiny.get_config()
    training.train(config, tmp_path, data=data, stop_after=3)  # checkpoints at step 2
    _, resumed = training.train(config, tmp_path, data=data)
    assert _params_equal(resumed.params, uninterrupted[1].params)


def test_restored_checkpoint_serves_the_filter(uninterrupted, data):
    workdir, state = uninterrupted
    model, params = training.restore_params(workdir / "checkpoints", tiny.get_config())
    assert _params_equal(params, state.params)
    from jaxfuse import filter as jf
    from jaxfuse import schema

    drive = jax.tree.map(lambda a: a[0], data.validation)
    carry = jf.init_carry(model, drive.initial_state)
    _, out = jf.make_run(model)(params, carry, schema.drive_cycles(drive))
    assert np.isfinite(out.updated).all()


def test_compiled_steps_are_reused_for_the_same_settings_only():
    config = tiny.get_config()
    first = training.compiled_steps(config, 10)
    config.train.checkpoint_every = 7  # no part of the step
    assert training.compiled_steps(config, 10) is first
    config.train.learning_rate *= 2
    assert training.compiled_steps(config, 10) is not first
    assert training.compiled_steps(tiny.get_config(), 11) is not first


def test_frozen_modules_get_no_update_and_unknown_ones_are_named():
    config = tiny.get_config().train
    params = {"params": {"motion_net": {"w": np.ones(3, np.float32)},
                         "fusion_net": {"w": np.ones(3, np.float32)}}}
    grads = jax.tree.map(np.ones_like, params)
    config.frozen = ("motion_net",)
    optimizer = training.make_optimizer(config, total_steps=10)
    state = optimizer.init(params)
    for _ in range(3):
        updates, state = optimizer.update(grads, state, params)
        params = jax.tree.map(lambda p, u: p + u, params, updates)
    np.testing.assert_array_equal(params["params"]["motion_net"]["w"], 1.0)
    assert np.all(params["params"]["fusion_net"]["w"] < 1.0)
    config.frozen = ("motion_nets",)
    with pytest.raises(ValueError, match=r"config.train.frozen: 'motion_nets'.*fusion_net"):
        training.make_optimizer(config, total_steps=10).init(params)


def test_bad_batch_size_is_refused_with_the_field_named(data, tmp_path):
    config = tiny.get_config()
    config.train.batch_size = 1000
    with pytest.raises(ValueError, match=r"config\.train\.batch_size"):
        training.train(config, tmp_path, data=data)


_MULTI_DEVICE = textwrap.dedent(
    """
    import jax, numpy as np, sys
    sys.path.insert(0, "tests")
    from configs import tiny
    from conftest import synthetic_drive
    from jaxfuse import filter as jf, nets, training
    config = tiny.get_config()
    model = nets.make_model(config.model)
    optimizer = training.make_optimizer(config.train, 10)
    batch = synthetic_drive(10, batch=4, seed=5)
    results = []
    for n in (1, 4):
        mesh = training.data_mesh(jax.devices()[:n])
        params = jf.init_params(model, jax.random.key(0))
        state = training.replicate(
            training.init_state(params, optimizer), mesh)
        step = training.make_train_step(model, optimizer, config.loss, 0)
        losses = []
        for _ in range(3):
            state, terms = step(state, training.shard_batch(batch, mesh))
            losses.append(float(terms.total))
        results.append(losses)
    print(results)
    """
)


@pytest.mark.slow
def test_data_parallel_loss_equals_single_device():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    out = subprocess.run(
        [sys.executable, "-c", _MULTI_DEVICE], cwd=REPO, env=env, capture_output=True,
        text=True, check=True, timeout=600,
    )
    one, four = eval(out.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(four, one, rtol=1e-4)
    assert one[-1] < one[0]


def test_batch_loss_runs_motion_net_once_over_the_batch_as_each_segment_would():
    """batch_loss runs MotionNet over every segment's windows outside the vmap over
    segments; its loss terms and gradient equal each segment's filter run alone."""
    model = nets.make_model(tiny.get_model_config())
    params = jf.init_params(model, jax.random.key(0))
    batch = jax.tree.map(jax.numpy.asarray, synthetic_drive(25, batch=3, seed=5))
    loss_config = tiny.get_config().loss

    def per_segment(params):
        terms = jax.vmap(lambda d: training.segment_loss(model, params, d, loss_config))(batch)
        return jax.tree.map(jax.numpy.mean, terms)

    def batched(params):
        return training.batch_loss(model, params, batch, loss_config)

    def total(loss):
        def value(params):
            terms = loss(params)
            return terms.total, terms
        return value

    (_, expected), expected_grad = jax.jit(jax.value_and_grad(total(per_segment),
                                                              has_aux=True))(params)
    (_, got), grad = jax.jit(jax.value_and_grad(total(batched), has_aux=True))(params)
    for name in expected._fields:
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=1e-6,
                                   err_msg=name)
    for a, b in zip(jax.tree.leaves(expected_grad), jax.tree.leaves(grad), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * float(np.max(np.abs(a))))


def test_a_ceiling_in_training_caps_the_filter_as_evaluation_does(model, params):
    """Under :class:`training.Ceiling` a known start's cap is the tuned EKF's position
    gains from that start (what evaluation caps with), a start dead-reckoned for a minute
    is capped less at first, and the capped loss is another loss with a finite gradient."""
    batch = jax.tree.map(jnp.asarray, synthetic_drive(25, batch=2, seed=5))
    tuned = ekf.tuned_initial_params()
    ceiling = training.Ceiling(tuned, jnp.float32([0.3, 0.3, 0.0, 0.0015]))
    one = jax.tree.map(lambda a: a[0], batch)
    cycles = schema.drive_cycles(one)
    loss_config = tiny.get_config().loss

    def total(params, ceiling):
        return training.batch_loss(model, params, batch, loss_config, ceiling=ceiling).total

    @jax.jit  # one compile for every figure of the test
    def figures(params, ceiling):
        caps = [training.ceiling_gains(ceiling, one.initial_state, jnp.float32(age), cycles)
                for age in (0.0, 60.0)]
        return (caps, ekf.position_gains(tuned, one.initial_state, cycles),
                jax.value_and_grad(total)(params, ceiling), total(params, None))

    (known, lost), evaluation_cap, (capped, grads), free = figures(params, ceiling)
    np.testing.assert_allclose(known, evaluation_cap, rtol=1e-5)
    first_fix = int(np.argmax(np.asarray(one.gnss.available)))
    assert float(lost[first_fix]) > 2 * float(known[first_fix])
    assert float(capped) != float(free)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    fusion = jax.tree.leaves(grads["params"]["fusion_net"])
    assert any(float(jnp.max(jnp.abs(g))) > 0 for g in fusion)


def test_gain_ceiling_without_the_ekf_is_refused_with_the_field_named(data, tmp_path):
    config = tiny.get_config()
    config.train.gain_ceiling = True
    with pytest.raises(ValueError, match=r"config\.train\.gain_ceiling"):
        training.train(config, tmp_path, data=data)


@pytest.mark.parametrize("gain_ceiling", [False, True])
def test_a_job_under_the_ceiling_fits_the_ekf_first_and_trains_under_it(
        data, tmp_path, monkeypatch, gain_ceiling):
    config = tiny.get_config()
    config.train.gain_ceiling = gain_ceiling
    tuned = ekf.tuned_initial_params()
    ekf.save_params(tuned, tmp_path / "ekf.json")
    calls = []

    def prepare_baselines(config, directory, drives):
        calls.append(("baselines", directory))
        return tmp_path / "ekf.json", tmp_path / "agrobot"

    monkeypatch.setattr(pipeline.prepare, "prepare_baselines", prepare_baselines)
    monkeypatch.setattr(pipeline.training, "train",
                        lambda config, workdir, data, ceiling: calls.append(("train", ceiling)))
    assert pipeline.train(config, tmp_path, data=data) is data
    if not gain_ceiling:
        assert calls == [("train", None)]
        return
    assert [what for what, _ in calls] == ["baselines", "train"]
    assert calls[0][1] == tmp_path / "baselines"
    ceiling = calls[1][1]
    np.testing.assert_array_equal(ceiling.ekf_params.log_process_std, tuned.log_process_std)
    np.testing.assert_allclose(ceiling.drift_per_s, config.augment.outage_error_rate)


def test_a_checkpoint_says_whether_it_was_trained_under_the_ceiling(uninterrupted):
    assert training.trained_under_ceiling(uninterrupted[0] / "best") is False


def _checkpoint_steps(workdir: Path) -> set[int]:
    return {int(p.name) for p in (workdir / "checkpoints").glob("[0-9]*") if p.name.isdigit()}


@pytest.mark.slow
def test_killed_then_resumed_matches_uninterrupted(tmp_path):
    """train.py killed with SIGKILL (after a checkpoint appears, plus a random delay that
    lands in training, evaluating or saving) resumes and ends with the same parameters as
    a run that was never interrupted. It trains on recorded drives (``--logs``), the data
    path with an on-disk cache that a kill can interrupt; in-memory simulated data resumes
    alike (``test_resume_equals_uninterrupted_run``)."""
    from jaxfuse.sim import datasets

    drives = datasets.write_logs(datasets.drives_config(
        tiny.get_config().data, "spp_sbas", 2, 60.0, seed=5), tmp_path / "logs")
    # Two drives (one validates): 6 steps, a checkpoint after each, so that the kill
    # lands before the end; the tiny main job's shapes and schedule, so the processes
    # find its train step in the persistent compilation cache.
    command = [sys.executable, "train.py", "--config", "configs/tiny.py", "--noevaluate",
               f"--logs={drives[0]},{drives[1]}", "--sim_share=0",
               "--config.train.checkpoint_every=1"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    killed = tmp_path / "killed"
    clean = tmp_path / "clean"
    # The uninterrupted reference runs beside the killed runs (its own process).
    reference_log = tmp_path / "clean.log"
    reference_run = subprocess.Popen([*command, f"--workdir={clean}"], cwd=REPO, env=env,
                                     stdout=subprocess.DEVNULL,
                                     stderr=reference_log.open("w"))
    rng = np.random.default_rng(0)
    proc = subprocess.Popen([*command, f"--workdir={killed}"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if (killed / "checkpoints").exists() and _checkpoint_steps(killed):
            break
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 0.3))
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    subprocess.run([*command, f"--workdir={killed}"], cwd=REPO, env=env, check=True,
                   capture_output=True, timeout=600)
    assert reference_run.wait(timeout=600) == 0, reference_log.read_text()[-3000:]
    config = tiny.get_config()
    _, resumed = training.restore_params(killed / "checkpoints", config)
    _, reference = training.restore_params(clean / "checkpoints", config)
    assert _params_equal(resumed, reference)


def _damage(step_dir: Path, how: str):
    for file in (step_dir / "state").rglob("d/*"):
        data = bytearray(file.read_bytes())
        if how == "truncate":
            file.write_bytes(bytes(data[: len(data) // 2]))
        else:
            data[len(data) // 2] ^= 0xFF
            file.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_damaged_checkpoint_is_detected_and_the_previous_one_used(
    data, uninterrupted, tmp_path, capsys, how
):
    config = tiny.get_config()
    training.train(config, tmp_path, data=data, stop_after=5)  # checkpoints at 2 and 4
    _damage(tmp_path / "checkpoints" / "4", how)
    capsys.readouterr()
    _, resumed = training.train(config, tmp_path, data=data)
    out = capsys.readouterr().out
    assert "checkpoints/4: damaged checkpoint" in out and "at step 2" in out
    assert (tmp_path / "checkpoints-damaged" / "4").is_dir()
    assert _params_equal(resumed.params, uninterrupted[1].params)
    # Evaluation's restore does the same on its own folder.
    _damage(tmp_path / "checkpoints" / "6", how)
    _, params = training.restore_params(tmp_path / "checkpoints", config)
    assert "checkpoints/6: damaged checkpoint" in capsys.readouterr().out
    assert _params_equal(params, training.restore_params(tmp_path / "checkpoints", config)[1])


def test_same_seed_gives_bit_identical_loss_curves_and_outputs(data, uninterrupted, tmp_path):
    def curve(workdir):
        rows = [json.loads(line) for line in (workdir / "metrics.jsonl").open()]
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]

    model, again = training.train(tiny.get_config(), tmp_path, data=data)
    assert curve(tmp_path) == curve(uninterrupted[0])  # floats compared exactly
    assert _params_equal(again.params, uninterrupted[1].params)
    from jaxfuse import filter as jf
    from jaxfuse import schema

    drive = jax.tree.map(lambda a: a[0], data.validation)
    run = jf.make_run(model)
    outputs = [
        run(state.params, jf.init_carry(model, drive.initial_state), schema.drive_cycles(drive))
        for state in (again, uninterrupted[1])
    ]
    assert _params_equal(*outputs)


def test_checkpoint_of_another_model_is_refused_not_set_aside(uninterrupted, data, tmp_path):
    import shutil

    workdir, _ = uninterrupted
    shutil.copytree(workdir / "checkpoints", tmp_path / "checkpoints")
    config = tiny.get_config()
    config.model.fusion_lstm = 12  # a different network
    with pytest.raises(ValueError, match=r"saved by a different model or optimiser"):
        training.train(config, tmp_path, data=data)
    # Restore builds the model from the checkpoint's own config and names what differs.
    with pytest.raises(ValueError, match=r"config\.model\.fusion_lstm \(checkpoint 16, given 12\)"):
        training.restore_params(tmp_path / "checkpoints", config)
    model, _ = training.restore_params(tmp_path / "checkpoints")
    assert model.fusion_lstm == 16
    assert not (tmp_path / "checkpoints-damaged").exists()


def test_a_restore_error_that_is_not_damage_moves_nothing(uninterrupted, data, tmp_path,
                                                          monkeypatch):
    """An Orbax upgrade, a device mismatch or running out of memory is not damage: it
    propagates, and every checkpoint and best/ stays where it was."""
    import shutil

    import orbax.checkpoint as ocp

    workdir, _ = uninterrupted
    for folder in ("checkpoints", "best"):
        shutil.copytree(workdir / folder, tmp_path / folder)
    def steps():
        return {f: sorted(p.name for p in (tmp_path / f).iterdir())
                for f in ("checkpoints", "best")}

    before = steps()

    def fail(*args, **kwargs):
        raise RuntimeError("simulated device mismatch")

    monkeypatch.setattr(ocp.CheckpointManager, "restore", fail)
    with pytest.raises(RuntimeError, match="device mismatch"):
        training.train(tiny.get_config(), tmp_path, data=data)
    with pytest.raises(RuntimeError, match="device mismatch"):
        training.restore_params(tmp_path / "best", set_aside=False)
    assert steps() == before and before["best"]
    assert not (tmp_path / "checkpoints-damaged").exists()


def test_a_missing_checkpoint_folder_is_named_and_not_created(tmp_path):
    missing = tmp_path / "no_run" / "best"
    with pytest.raises(FileNotFoundError, match="no_run/best is not a folder"):
        training.restore_params(missing, set_aside=False)
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        training.checkpoint_model_config(missing)
    assert not (tmp_path / "no_run").exists()


def test_an_empty_checkpoint_folder_is_refused_with_what_to_pass(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint there carries a model config"):
        training.restore_params(tmp_path, set_aside=False)
