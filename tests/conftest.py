"""Shared fixtures: a tiny model, its parameters and synthetic cycles (no simulator), and
the main job (``python train.py``) on the tiny config, run once per session."""

import contextlib
import io
import os
from pathlib import Path

# Compiles dominate a CPU test run: share them between tests and the subprocesses that
# tests start (train.py runs) through JAX's persistent cache. Set before jax is imported.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Tests check what is computed, not how fast: XLA's cheaper compile pipeline cuts compile
# time by about a fifth (benchmarks measure the optimised one).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import tiny
from jaxfuse import filter as jf
from jaxfuse import nets, schema

# Fixtures that run train() in this process: their tests reuse the main job's compiled
# steps (training.compiled_steps), so pytest-xdist keeps them on one worker.
_TRAINS_IN_PROCESS = {"main_job", "uninterrupted"}


def pytest_collection_modifyitems(items):
    for item in items:
        if _TRAINS_IN_PROCESS.intersection(item.fixturenames):
            item.add_marker(pytest.mark.xdist_group("trains_in_process"))
    # The longest work first, so that neither worker is left with it while the other idles.
    items.sort(key=lambda item: not (item.get_closest_marker("xdist_group")
                                     or item.get_closest_marker("slow")))


def tiny_model_config():
    return tiny.get_model_config()


def synthetic_drive(num_cycles: int, r: int = 20, seed: int = 0, batch: int | None = None,
                    reversing: bool = False):
    """A smooth circular-ish drive with noisy GNSS, built without the simulator; with
    ``reversing`` the car goes backwards all the way (signed speed, fixes of the car's own
    speed and heading)."""
    rng = np.random.default_rng(seed)
    shape = () if batch is None else (batch,)
    t_steps = num_cycles * r
    dt = np.full((*shape, t_steps), 0.01, np.float32)
    speed = 8.0 + 2.0 * np.sin(np.linspace(0, 3, t_steps)) + rng.normal(0, 0.1, (*shape, 1))
    speed = -speed if reversing else speed
    accel = np.gradient(speed, 0.01, axis=-1)
    yaw_rate = 0.1 * np.cos(np.linspace(0, 5, t_steps)) * np.ones((*shape, 1))
    psi0 = rng.uniform(-np.pi, np.pi, shape)
    heading = psi0[..., None] + np.cumsum(yaw_rate * 0.01, axis=-1)
    heading_before = np.concatenate([psi0[..., None], heading[..., :-1]], axis=-1)
    x = np.cumsum(np.cos(heading_before) * speed * 0.01, axis=-1)
    y = np.cumsum(np.sin(heading_before) * speed * 0.01, axis=-1)
    truth = np.stack([x, y, speed, (heading + np.pi) % (2 * np.pi) - np.pi], -1)
    initial = np.stack([np.zeros(shape), np.zeros(shape), speed[..., 0], psi0], -1)
    imu = rng.normal(0, 0.05, (*shape, t_steps, 6))
    imu[..., 2] += 9.81
    imu[..., 5] = yaw_rate
    chassis = rng.normal(0, 0.02, (*shape, t_steps, 10))
    chassis[..., 0] = speed
    chassis[..., 1:5] = np.abs(speed)[..., None]  # tone wheels read no direction
    chassis[..., 7] = accel
    chassis[..., 9] = yaw_rate
    epoch_truth = truth[..., r - 1 :: r, :]
    z = epoch_truth + rng.normal(0, 1, epoch_truth.shape) * np.array([1.0, 1.0, 0.1, 0.02])
    available = rng.uniform(size=(*shape, num_cycles)) > 0.2
    z = np.where(available[..., None], z, np.nan)
    gnss = schema.GnssEpochs(
        z=z.astype(np.float32),
        std=np.broadcast_to(np.float32([0.5, 0.5, 0.5, 0.02]), z.shape).copy(),
        num_satellites=np.full(available.shape, 15.0, np.float32),
        dop=np.full(available.shape, 1.2, np.float32),
        solution_type=np.full(available.shape, int(schema.SolutionType.SINGLE), np.int32),
        available=available,
        latency=np.zeros(available.shape, np.float32),
    )
    frames = schema.SensorFrames(imu.astype(np.float32), chassis.astype(np.float32), dt)
    return schema.Drive(
        frames=frames,
        gnss=gnss,
        truth=truth.astype(np.float32),
        initial_state=initial.astype(np.float32),
        environment=np.zeros(available.shape, np.int32),
    )


@pytest.fixture(scope="session")
def model():
    return nets.make_model(tiny_model_config())


@pytest.fixture(scope="session")
def params(model):
    params = jf.init_params(model, jax.random.key(0))
    # Non-zero output layers, so tests see a filter whose corrections and gains vary.
    return jax.tree.map(
        lambda p: p + 0.05 * jax.random.normal(jax.random.key(1), p.shape), params
    )


@pytest.fixture(scope="session")
def drive():
    return synthetic_drive(num_cycles=10)


@pytest.fixture(scope="session")
def jitted_run(model):
    return jax.jit(lambda params, carry, cycles: jf.run(model, params, carry, cycles))


@pytest.fixture(scope="session")
def zero_params(params):
    return jax.tree.map(jnp.zeros_like, params)


@pytest.fixture(scope="session", autouse=True)
def agrobot_evaluated_optimised():
    """Agrobot's evaluation (its TCN and the TCN's Jacobian on every cycle) runs six times
    slower on XLA's cheaper pipeline: 82 s of the tiny main job's 118 s report, against
    14 s optimised. Only that compile takes the optimised pipeline, so the compiles that
    the train.py subprocesses share with the main job keep their cache keys."""
    from jaxfuse import evaluate
    from jaxfuse.baselines import agrobot

    run_method = evaluate.run_method
    cheaper = jax.config.values["jax_disable_most_optimizations"]

    def optimised_for_agrobot(method, drive):
        if method.run is not agrobot.run:
            return run_method(method, drive)
        jax.config.update("jax_disable_most_optimizations", False)
        try:
            return run_method(method, drive)  # compiled (synchronously) inside this call
        finally:
            jax.config.update("jax_disable_most_optimizations", cheaper)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(evaluate, "run_method", optimised_for_agrobot)
        yield


@pytest.fixture(scope="session")
def main_job(tmp_path_factory):
    """``python train.py --config configs/tiny.py --workdir W``, in this process (its
    compiled steps are shared with the other tests): ``(W, stdout)``."""
    from absl import flags

    import train

    workdir = tmp_path_factory.mktemp("main_job")
    config_file = Path(__file__).resolve().parents[1] / "configs" / "tiny.py"
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["train.py", f"--config={config_file}", f"--workdir={workdir}"])
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            train.main([])
    finally:
        flags.FLAGS.unparse_flags()
    return workdir, out.getvalue()


def turning_drive():
    """A 20 s drive circling through 7 rad at a varying yaw rate and speed (30 m/s of
    change in all), its IMU and chassis in the schema's frame (x forward, y left, z up)
    and its truth and fixes consistent with them."""
    drive = synthetic_drive(100, seed=5)
    t = np.asarray(drive.frames.dt).size
    speed = 8.0 + 4.0 * np.sin(np.linspace(0.0, 12.0, t))
    yaw_rate = 0.35 + 0.1 * np.cos(np.linspace(0.0, 5.0, t))
    psi0 = float(drive.initial_state[3])
    heading = psi0 + np.cumsum(yaw_rate * 0.01)
    before = np.concatenate([[psi0], heading[:-1]])
    x, y = np.cumsum(np.cos(before) * speed * 0.01), np.cumsum(np.sin(before) * speed * 0.01)
    truth = np.stack([x, y, speed, np.angle(np.exp(1j * heading))], -1)
    imu, chassis = np.array(drive.frames.imu), np.array(drive.frames.chassis)
    imu[:, 0], imu[:, schema.IMU_GZ] = np.gradient(speed, 0.01), yaw_rate
    chassis[:, schema.CHASSIS_SPEED] = speed
    chassis[:, 1:5] = speed[:, None]
    chassis[:, schema.CHASSIS_YAW_RATE] = yaw_rate
    z = np.array(drive.gnss.z)
    fixes = truth[19::20] + np.random.default_rng(5).normal(0, 1, z.shape) * [0.3, 0.3, 0.1, 0.02]
    z = np.where(np.isnan(z), np.nan, fixes).astype(np.float32)
    return drive._replace(frames=drive.frames._replace(imu=imu, chassis=chassis),
                          truth=truth.astype(np.float32),
                          initial_state=np.float32([0.0, 0.0, speed[0], psi0]),
                          gnss=drive.gnss._replace(z=z))
