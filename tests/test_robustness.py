"""Property tests: no GNSS input a real receiver produces makes a filter's state NaN,
infinite or unbounded.

Hypothesis draws epoch sequences mixing good fixes with the receiver's worst: fixes
thousands of km away, NaN and inf values, zero satellites, negative, zero or huge
reported standard deviations, NaN or infinite DOP, solution types outside the enum, and
headings off by multiples of 2 pi. The frames (the car's own IMU and chassis) stay
plausible: their bad values are refused before the filter (see tests/test_validation.py).
Shapes are fixed, so each filter compiles once for all examples.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import synthetic_drive
from jaxfuse import evaluate, schema
from jaxfuse.baselines import ekf

NUM_CYCLES = 12
_GARBAGE_M = 5e6  # a fix 5,000 km away

_values = st.sampled_from([0.0, np.nan, np.inf, -np.inf, -1.0, 1e-30, 1e30])
_positions = st.one_of(
    st.floats(-5.0, 5.0),  # a good fix: offset from the truth, m
    st.sampled_from([np.nan, np.inf, -np.inf, _GARBAGE_M, -_GARBAGE_M]),
)


@st.composite
def garbage_epochs(draw):
    """Per epoch: offsets from the truth (or absurd values), quality fields, flags."""
    n = NUM_CYCLES
    lists = lambda strategy: draw(st.lists(strategy, min_size=n, max_size=n))
    offsets = np.array([lists(_positions) for _ in range(4)], np.float64).T
    turns = np.array(lists(st.integers(-3, 3)), np.float64)  # psi off by k * 2 pi
    std = np.array([lists(st.one_of(_values, st.floats(0.01, 50.0))) for _ in range(4)]).T
    return {
        "offsets": offsets,
        "turns": turns,
        "std": std,
        "num_satellites": np.array(lists(st.sampled_from([0.0, np.nan, 4.0, 30.0]))),
        "dop": np.array(lists(st.sampled_from([0.0, np.nan, np.inf, 1.0, 1e4]))),
        "solution_type": np.array(lists(st.integers(-5, 12)), np.int32),
        "available": np.array(lists(st.booleans())),
        # Inside jit a latency is clipped to the cycle; NaN reads as 0 (validation refuses
        # both before the filter).
        "latency": np.array(lists(st.sampled_from([0.0, 0.05, 0.2, 5.0, np.nan]))),
    }


@pytest.fixture(scope="module")
def clean():
    return synthetic_drive(NUM_CYCLES, seed=3)


def _with_epochs(drive, epochs):
    truth = schema.epoch_truth(drive).astype(np.float64)
    z = truth + epochs["offsets"]
    z[:, 3] += 2 * np.pi * epochs["turns"]
    gnss = schema.GnssEpochs(
        z=z.astype(np.float32),
        std=epochs["std"].astype(np.float32),
        num_satellites=epochs["num_satellites"].astype(np.float32),
        dop=epochs["dop"].astype(np.float32),
        solution_type=epochs["solution_type"],
        available=epochs["available"],
        latency=epochs["latency"].astype(np.float32),
    )
    return drive._replace(gnss=gnss), z


@pytest.fixture(scope="module")
def methods(model, params):
    """Each filter jitted once: (initial_state, cycles) -> outputs."""
    chosen = {
        "learned": evaluate.learned_method(model, params),
        "ekf_paper": ekf.paper_method(),
        "ekf_tuned": ekf.tuned_method(ekf.tuned_initial_params()),
    }

    def runner(method):
        def run(initial_state, cycles):
            carry = method.init_carry(method.params, initial_state)
            return method.run(method.params, carry, cycles)[1]

        return jax.jit(run)

    return {name: runner(method) for name, method in chosen.items()}


def _check_bounded(name, outputs, drive, z):
    predicted = np.asarray(outputs.predicted)
    updated = np.asarray(outputs.updated)
    assert np.isfinite(predicted).all() and np.isfinite(updated).all(), name
    for states in (predicted, updated):
        assert np.all(np.abs(states[..., 3]) <= np.pi + 1e-5), f"{name}: heading not wrapped"
    # Position: no further than the farthest finite fix plus the distance driven.
    finite = np.isfinite(z[:, :2]) & drive.gnss.available[:, None]
    farthest = np.max(np.abs(np.where(finite, z[:, :2], 0.0)))
    driven = float(np.sum(np.abs(drive.frames.chassis[:, 0]) * drive.frames.dt))
    bound = max(farthest, np.abs(drive.initial_state[:2]).max()) + 2 * driven + 1.0
    assert np.abs(updated[:, :2]).max() <= bound, name
    assert np.abs(predicted[..., :2]).max() <= bound, name


@pytest.mark.parametrize("name", ["learned", "ekf_paper", "ekf_tuned"])
@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(epochs=garbage_epochs())
def test_garbage_fixes_keep_the_state_finite_and_bounded(name, methods, clean, epochs):
    drive, z = _with_epochs(clean, epochs)
    outputs = methods[name](jnp.asarray(drive.initial_state), schema.drive_cycles(drive))
    _check_bounded(name, outputs, drive, z)
    if name == "learned":
        gain = np.asarray(outputs.gain)
        assert np.all((gain >= 0) & (gain <= 1))
        # Without a message only the chassis-measured speed gets a gain.
        assert np.all(gain[~drive.gnss.available][:, [0, 1, 3]] == 0)


def test_a_whole_drive_of_garbage_keeps_the_learned_state_finite(methods, clean):
    """Every epoch thousands of km away, with negative std, no DOP and plenty of
    satellites (so no filter may skip them for lack of geometry)."""
    n = NUM_CYCLES
    epochs = {
        "offsets": np.full((n, 4), _GARBAGE_M),
        "turns": np.full(n, 3.0),
        "std": np.full((n, 4), -1.0),
        "num_satellites": np.full(n, 30.0),
        "dop": np.full(n, np.nan),
        "solution_type": np.full(n, 99, np.int32),
        "available": np.ones(n, bool),
        "latency": np.full(n, 0.08),
    }
    drive, z = _with_epochs(clean, epochs)
    for name, run in methods.items():
        _check_bounded(name, run(jnp.asarray(drive.initial_state), schema.drive_cycles(drive)),
                       drive, z)
