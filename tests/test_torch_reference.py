"""The PyTorch reference (the benchmarks/torch_reference package) against jaxfuse, at tiny
sizes."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import tiny
from conftest import synthetic_drive
from jaxfuse import filter as jf
from jaxfuse import schema, training

torch = pytest.importorskip(
    "torch", reason="the PyTorch reference needs torch: pip install -e '.[torch]'"
)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import torch_reference as tr  # noqa: E402  (only once torch is known to be importable)

TOLERANCE = 1e-5  # relative to each output's magnitude (floor 1): float32 rounding only
LATENCIES = [0.0, 0.085]  # s: none, and a fix age between prediction steps (interpolated)


@pytest.mark.parametrize("latency", LATENCIES)
def test_outputs_agree_with_jaxfuse(model, params, latency):
    """Scan and streaming outputs and final carries over 20 cycles with missing epochs,
    fixes whose flags deny geometry, NaN components and uneven steps, with and without fix
    latency; and over 70 cycles of a filter started 150 m and 0.6 rad off consistent
    fixes, which the recovery rule resets (the streaming filters swap carries on the
    way)."""
    report = tr.check_equality(model, params, latency=latency)
    names = {"predicted", "updated", "validity_logits", "gain", "measurement",
             "streaming_updated", "streaming_gain", "streaming_measurement",
             "carry_lost_s", "carry_lost_offset", "streaming_carry_lost_s"}
    assert set(report) >= names | {f"recovery_{name}" for name in names}
    worst = {name: d["rel"] for name, d in report.items() if d["rel"] > TOLERANCE}
    assert not worst, tr.format_report(report)


RECOVERY_HANDOFF = tr.checks.RECOVERY_CYCLES // 3


def test_the_recovery_resets_both_filters_at_the_same_cycles(model, params):
    """Started LOST_BY off fixes that agree with one another, with gains that refuse
    them, both implementations (scan and streaming, the streaming ones after swapping
    carries with the recovery clocks part counted) stay lost until the clocks reach
    RECOVERY_S on usable epochs, then reset the position and later the heading to the
    fix, once each, at the same cycles; a filter on track is never reset."""
    cycles = tr.recovery_cycles(latency=0.0)
    refusing = tr.refusing_params(params)
    lost = np.add(tr.START, tr.LOST_BY).astype(np.float32)
    report, outputs = tr.compare(model, refusing, cycles, lost, handoff=RECOVERY_HANDOFF)
    worst = {name: d["rel"] for name, d in report.items() if d["rel"] > TOLERANCE}
    assert not worst, tr.format_report(report)

    found = {name: tr.resets(out) for name, out in outputs.items()}
    position, heading = found["jax"]["position"], found["jax"]["heading"]
    assert len(position) == 1 and len(heading) == 1, found
    for name, got in found.items():
        np.testing.assert_array_equal(got["position"], position, err_msg=name)
        np.testing.assert_array_equal(got["heading"], heading, err_msg=name)
    # The clock counted usable epochs for RECOVERY_S, after the handoff.
    assert position[0] > RECOVERY_HANDOFF and heading[0] > RECOVERY_HANDOFF
    usable_s = np.where(np.asarray(schema.usable(cycles.gnss)),
                        cycles.frames.dt.sum(-1), 0.0)
    assert usable_s[: position[0] + 1].sum() >= 5.0  # jf.RECOVERY_S

    z = cycles.gnss.z
    for name, out in outputs.items():
        error = np.hypot(*(out.updated[:, :2] - z[:, :2]).T)
        n, k = position[0], heading[0]
        # Lost until the reset (the wild fix aside): the gains never brought it back.
        assert np.nanmin(error[tr.checks.WILD_CYCLE + 1 : n]) > 100.0, name
        np.testing.assert_allclose(out.updated[n, :2], z[n, :2], atol=1e-3, err_msg=name)
        np.testing.assert_allclose(out.updated[k, 3], z[k, 3], atol=1e-5, err_msg=name)
        np.testing.assert_array_equal(out.gain[n, :2], 1.0)
        assert out.gain[n, 3] < 0.5 and out.gain[k, 0] < 0.5

    # The batched torch filter (the training path) resets the lost vehicle alone.
    tm = tr.from_jaxfuse(model, refusing)
    batch = tr.to_torch(jax.tree.map(lambda a: np.stack([a, a]), cycles))
    starts = torch.as_tensor(np.stack([lost, np.asarray(tr.START, np.float32)]))
    carry, out = tr.make_run(tm)(tr.init_carry(tm, starts), batch)
    gain = out.gain.numpy()
    np.testing.assert_allclose(gain[0], outputs["torch"].gain, rtol=1e-6, atol=1e-7)
    assert not (gain[1] == 1.0).any()
    assert carry.lost_s.shape == (2, 2) and carry.lost_offset.shape == (2, 3)


def test_carries_convert_both_ways(model, params):
    """Every field of a jaxfuse carry survives the trip to torch and back (mid-recovery:
    the clocks and offsets non-zero), and a carry without the recovery fields is refused."""
    cycles = tr.recovery_cycles(RECOVERY_HANDOFF, latency=0.0)
    refusing = tr.refusing_params(params)
    carry = jf.init_carry(model, jnp.asarray(np.add(tr.START, tr.LOST_BY), jnp.float32))
    carry, _ = jf.make_run(model)(refusing, carry, jax.tree.map(jnp.asarray, cycles))
    assert (np.asarray(carry.lost_s) > 0).all() and (np.asarray(carry.lost_offset) != 0).all()
    there = tr.carry_from_jaxfuse(carry)
    assert all(isinstance(t, torch.Tensor) for t in jax.tree.leaves(there))
    back = tr.carry_to_jaxfuse(there)
    assert jax.tree.structure(back) == jax.tree.structure(carry)
    for a, b in zip(jax.tree.leaves(carry), jax.tree.leaves(back), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(TypeError):
        tr.carry_from_jaxfuse(tuple(carry)[:4])


def test_the_check_covers_latency_and_the_geometry_gate():
    """The check's inputs hold what the filter must handle: fixes without geometry among
    available epochs, fix ages between steps and beyond the cycle."""
    gnss = tr.check_cycles(latency=0.085).gnss
    flagged = gnss.available & ~np.asarray(schema.usable(gnss))
    assert flagged.any()
    assert (gnss.latency % 0.01 > 1e-4).any() and (gnss.latency > 0.2).any()
    assert not tr.check_cycles(latency=0.0).gnss.latency.any()


@pytest.mark.parametrize(("latency", "gain_target"),
                         [(latency, "one_step") for latency in LATENCIES]
                         + [(LATENCIES[-1], "validity")])
def test_loss_and_gradient_agree_with_jaxfuse(model, params, latency, gain_target):
    """Loss terms and the gradient on an un-augmented batch, some of whose fixes deny
    their geometry (the validity term counts usable epochs only; the gain term the
    measured components, the chassis speed included), labelled against the truth at
    each fix's measurement time, with either target of the position's gains."""
    batch = tr.with_receiver_flags(synthetic_drive(num_cycles=6, batch=3), latency)
    loss_config = tiny.get_config().loss
    loss_config.gain_target = gain_target
    report = tr.check_loss_equality(model, params, loss_config, batch)
    worst = {name: d["rel"] for name, d in report.items() if d["rel"] > TOLERANCE}
    assert not worst, tr.format_report(report)


def test_measurement_is_the_fix_or_the_chassis_speed(model, params):
    """The measurement output: the fix's finite components on usable epochs (less a speed
    the chassis contradicts), the cycle's last corrected control speed where no usable
    GNSS speed exists, NaN elsewhere; gains are zero exactly where nothing was measured."""
    cycles = tr.check_cycles(latency=0.085)
    tm = tr.from_jaxfuse(model, params)
    initial = torch.tensor([1.0, -2.0, 10.0, 0.5])
    torch_cycles = tr.to_torch(cycles)
    _, out = tr.make_run(tm)(tr.init_carry(tm, initial), torch_cycles)
    with torch.no_grad():
        u_hat = tr.model.prepare(tm, torch_cycles.frames, torch_cycles.gnss).u_hat.numpy()
    measurement, gain = out.measurement.numpy(), out.gain.numpy()
    chassis_speed = np.asarray(cycles.frames.chassis)[:, -1, schema.CHASSIS_SPEED]
    z = np.asarray(schema.screened(cycles.gnss, chassis_speed).z)
    used = np.asarray(schema.usable(cycles.gnss))
    from_gnss = used[:, None] & np.isfinite(z)
    assert (~from_gnss[:, 2]).any() and (used & np.isnan(z[:, 2])).any()
    np.testing.assert_array_equal(measurement[from_gnss], z[from_gnss])
    chassis = ~from_gnss[:, 2]
    np.testing.assert_array_equal(measurement[chassis, 2], u_hat[chassis, -1, 0])
    measured = from_gnss.copy()
    measured[:, 2] = True
    np.testing.assert_array_equal(np.isfinite(measurement), measured)
    assert (gain[~measured] == 0).all() and (gain[measured] > 0).all()


def test_nan_positions_are_compared_exactly():
    """A NaN on one side only fails any tolerance; NaN on both sides is no difference."""
    a = np.array([[1.0, np.nan, 2.0, 0.0]])
    same = tr.checks._differences("m", a, a.copy(), wrapped=True)["m"]
    assert same == {"max_abs": 0.0, "rel": 0.0}
    moved = tr.checks._differences("m", a, np.array([[1.0, 3.0, np.nan, 0.0]]), True)["m"]
    assert moved["rel"] == np.inf


@pytest.mark.parametrize("latency", LATENCIES)
def test_fix_truth_matches_schema(latency):
    batch = tr.with_receiver_flags(synthetic_drive(num_cycles=6, batch=3), latency)
    want = np.asarray(schema.fix_truth(batch))
    got = tr.fix_truth(tr.to_torch(batch)).numpy()
    diff = want - got
    diff[..., 3] = (diff[..., 3] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-5)


def test_usable_matches_schema():
    gnss = tr.check_cycles(latency=0.085).gnss
    np.testing.assert_array_equal(tr.usable(tr.to_torch(gnss)).numpy(),
                                  np.asarray(schema.usable(gnss)))


@pytest.mark.parametrize("latency", [0.0, 0.003, 0.085, 0.2, 0.5, -1.0, float("nan")])
def test_state_at_fix_matches_schema(latency):
    """The interpolation against schema.state_at_fix, headings crossing +-pi included."""
    rng = np.random.default_rng(0)
    predicted = rng.normal(0, 1, (5, 20, 4)).astype(np.float32)
    predicted[..., 3] = np.pi - 0.01 + 0.002 * np.arange(20)  # wraps within the cycle
    predicted[..., 3] = (predicted[..., 3] + np.pi) % (2 * np.pi) - np.pi
    start = rng.normal(0, 1, (5, 4)).astype(np.float32)
    dt = rng.uniform(0.008, 0.012, (5, 20)).astype(np.float32)
    ages = np.full(5, latency, np.float32)
    want = np.asarray(schema.state_at_fix(start, predicted, dt, ages))
    got = tr.state_at_fix(*tr.to_torch((start, predicted, dt, ages))).numpy()
    diff = want - got
    diff[..., 3] = (diff[..., 3] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-5)


def test_weights_round_trip(model, params):
    copied = tr.jaxfuse_tree(tr.from_jaxfuse(model, params), lambda p: p)
    assert jax.tree.structure(copied) == jax.tree.structure(jax.tree.map(np.asarray, params))
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(copied), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)


def test_optimizer_matches_make_optimizer():
    """Clipping, AdamW and the warm-up cosine schedule against training.make_optimizer, on
    gradients large enough to be clipped."""
    train_config = tiny.get_config().train
    total_steps = 6
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=5).astype(np.float32)
    grads = [rng.normal(0, 3, size=5).astype(np.float32) for _ in range(total_steps)]

    optimizer = training.make_optimizer(train_config, total_steps)

    @jax.jit  # one compile instead of one per optax operation
    def update(x, state, g):
        updates, state = optimizer.update(g, state, x)
        return optax.apply_updates(x, updates), state

    x, state = jnp.asarray(x0), optimizer.init(jnp.asarray(x0))
    for g in grads:
        x, state = update(x, state, jnp.asarray(g))

    p = torch.nn.Parameter(torch.as_tensor(x0.copy()))
    torch_optimizer = tr.make_optimizer([p], train_config)
    for step, g in enumerate(grads):
        p.grad = torch.as_tensor(g)
        tr.apply_gradients(torch_optimizer, train_config, total_steps, step)
    np.testing.assert_allclose(p.detach().numpy(), np.asarray(x), rtol=1e-5, atol=1e-6)


def test_train_step_lowers_the_loss(model, params):
    """A few steps on one fixed batch lower its (dropout-free) loss."""
    config = tiny.get_config()
    batch = tr.to_torch(synthetic_drive(num_cycles=5, batch=4, seed=3))
    torch.manual_seed(0)
    tm = tr.from_jaxfuse(model, params)
    train_step = tr.make_train_step(tm, config.train, config.loss, total_steps=20)

    def eval_loss():
        tm.eval()
        with torch.no_grad():
            return float(tr.batch_loss(tm, batch, config.loss).total)

    before = eval_loss()
    terms = [train_step(batch) for _ in range(6)]
    assert all(np.isfinite(float(t.total)) for t in terms)
    assert eval_loss() < 0.95 * before
