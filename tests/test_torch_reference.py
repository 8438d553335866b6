"""The PyTorch reference (benchmarks/torch_reference.py) against jaxfuse, at tiny sizes."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import tiny
from conftest import synthetic_drive
from jaxfuse import training

torch = pytest.importorskip(
    "torch", reason="the PyTorch reference needs torch: pip install -e '.[torch]'"
)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import torch_reference as tr  # noqa: E402  (only once torch is known to be importable)

TOLERANCE = 1e-4  # relative to each output's magnitude (floor 1): float32 rounding only
DELAY = 8  # the simulated receiver's 80 ms fix latency at 100 Hz


@pytest.mark.parametrize("delay", [0, DELAY])
def test_outputs_agree_with_jaxfuse(model, params, delay):
    """Scan and streaming outputs over 20 cycles with missing epochs and NaN components,
    with and without the delayed-fix comparison."""
    report = tr.check_equality(model.clone(gnss_delay_steps=delay), params)
    assert set(report) >= {"predicted", "updated", "validity_logits", "gain",
                           "streaming_updated", "streaming_gain"}
    worst = {name: d["rel"] for name, d in report.items() if d["rel"] > TOLERANCE}
    assert not worst, tr.format_report(report)


def test_loss_and_gradient_agree_with_jaxfuse(model, params):
    batch = synthetic_drive(num_cycles=6, batch=3)
    loss_config = tiny.get_config().loss
    report = tr.check_loss_equality(model.clone(gnss_delay_steps=DELAY), params, loss_config,
                                    batch)
    worst = {name: d["rel"] for name, d in report.items() if d["rel"] > TOLERANCE}
    assert not worst, tr.format_report(report)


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
