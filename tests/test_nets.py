"""The networks: sizes from the config, paper structure, dropout, absent inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default, paper, tiny
from jaxfuse import filter as jf
from jaxfuse import nets, schema


def test_parameter_shapes_follow_the_paper_structure(model, params):
    p = params["params"]
    motion = p["motion_net"]["MLP_0"]
    assert len(motion) == 7  # seven hidden layers
    assert motion["Dense_4"]["kernel"].shape[-1] == model.motion_feature_dim  # Q at the fifth
    assert p["motion_net"]["Dense_0"]["kernel"].shape == (8, 3)  # delta u
    assert len(p["measurement_net"]["encoder"]) == 4  # four linear layers, then the LSTM
    assert "cell" in p["measurement_net"]
    assert len(p["classifier"]) == 2  # two linear layers
    fusion = p["fusion_net"]
    # The encoder's one dense layer, as its window block and the rest; then the decoder.
    window_in = fusion["window_block"]["kernel"].shape[0]
    step_in = fusion["step_block"]["kernel"].shape[0]
    # [R_n, window, tilde r_n, log(1 + |r| / c), log(1 + unaided_s), log(1 + |v|),
    #  log(1 + bias_age_s / tau)]
    assert window_in + step_in == model.measurement_lstm + 20 * model.motion_feature_dim + 11
    assert "bias" not in fusion["window_block"]
    assert len(fusion["decoder_mlp"]) == 2 and "cell" in fusion
    assert fusion["output"]["kernel"].shape[-1] == 4  # o


def test_split_encoder_equals_one_dense_layer_over_the_concatenation(model, params):
    """FusionNet's encoder in two blocks is the paper's single layer over [R, window, r]."""
    fusion = params["params"]["fusion_net"]
    rng = np.random.default_rng(0)
    feature = rng.normal(size=model.measurement_lstm).astype(np.float32)
    window = rng.normal(size=(20, model.motion_feature_dim)).astype(np.float32)
    r = rng.normal(size=nets.INNOVATION_FEATURES).astype(np.float32)  # innovation features
    kernel = np.concatenate([fusion["step_block"]["kernel"][: model.measurement_lstm],
                             fusion["window_block"]["kernel"],
                             fusion["step_block"]["kernel"][model.measurement_lstm :]])
    pre = np.concatenate([feature, window.ravel(), r]) @ kernel + fusion["step_block"]["bias"]
    slope = model.fusion_encoder_negative_slope
    single = np.where(pre > 0, pre, slope * pre)
    split = model.apply(params, {"feature": feature, "window": window, "r": r},
                        method=lambda m, x: jax.nn.leaky_relu(
                            m.fusion_net.step_block(jnp.concatenate([x["feature"], x["r"]]))
                            + m.project_window(x["window"]), slope))
    np.testing.assert_allclose(split, single, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("slope", [0.0, 0.01])
def test_fusion_encoder_units_below_zero_learn_only_when_leaky(params, slope):
    """Every encoder unit pushed below zero (a bias of -100): with ReLU (0) no gradient
    reaches its weights and the gain is one constant whatever the innovation, for good
    (the plateau some ReLU runs stuck on); leaky units still learn and still pass it."""
    config = tiny.get_model_config()
    config.fusion_encoder_negative_slope = slope
    model = nets.make_model(config)
    dead = jax.tree.map(lambda a: a, params)
    bias = dead["params"]["fusion_net"]["step_block"]["bias"]
    dead["params"]["fusion_net"]["step_block"]["bias"] = jnp.full_like(bias, -100.0)
    carry = model.initial_lstm_carry(model.fusion_lstm)
    feature = jnp.ones(model.measurement_lstm)
    window = model.apply(dead, jnp.ones((20, model.motion_feature_dim)), method="project_window")

    def gains(p, innovation):
        _, o = model.apply(p, carry, feature, window, innovation, method="fuse")
        return jax.nn.sigmoid(o)

    innovation = jnp.linspace(-1.0, 1.0, nets.INNOVATION_FEATURES)
    grad = jax.grad(lambda p: gains(p, innovation).sum())(dead)
    per_unit = np.abs(grad["params"]["fusion_net"]["step_block"]["kernel"]).sum(axis=0)
    change = np.abs(gains(dead, innovation) - gains(dead, -innovation)).max()
    if slope == 0.0:
        assert np.all(per_unit == 0.0) and change == 0.0
    else:
        assert np.all(per_unit > 0.0) and change > 0.0


def test_untrained_model_is_dead_reckoning_with_configured_gain(model):
    params = jf.init_params(model, jax.random.key(0))
    delta_u, q = model.apply(params, jnp.ones(6), jnp.ones(10), method="motion")
    np.testing.assert_array_equal(delta_u, 0.0)
    assert q.shape == (model.motion_feature_dim,)
    carry = model.initial_lstm_carry(model.fusion_lstm)
    window = model.apply(params, jnp.ones((20, model.motion_feature_dim)),
                         method="project_window")
    _, o = model.apply(
        params, carry, jnp.ones(model.measurement_lstm), window,
        jnp.ones(nets.INNOVATION_FEATURES), method="fuse",
    )
    np.testing.assert_allclose(o, model.gain_logit_init)


def test_dropout_only_in_training(model, params):
    frame = (jnp.ones((32, 6)), jnp.ones((32, 10)))
    eval_a = model.apply(params, *frame, method="motion")
    eval_b = model.apply(params, *frame, method="motion")
    train = model.apply(params, *frame, False, method="motion", rngs={"dropout": jax.random.key(0)})
    np.testing.assert_array_equal(eval_a[0], eval_b[0])
    assert not np.allclose(eval_a[1], train[1])


def test_motion_net_as_rows_under_vmap_equals_the_plain_layers(model, params):
    """``vmapped_rows`` changes how the dense layers batch, not what they compute: outputs
    and gradients equal the plain vmap's, and a vmap over parameters (an ensemble) batches
    its kernels as usual."""
    rng = np.random.default_rng(4)
    imu = jnp.asarray(rng.normal(size=(5, 20, 6)), jnp.float32)
    chassis = jnp.asarray(rng.normal(size=(5, 20, 10)), jnp.float32)

    def motion_loss(params, vmapped_rows):
        delta_u, q = jax.vmap(lambda i, c: model.apply(params, i, c, True, vmapped_rows,
                                                       method="motion"))(imu, chassis)
        return jnp.sum(delta_u**2) + jnp.sum(jnp.sin(q))

    value_and_grad = jax.jit(jax.value_and_grad(motion_loss), static_argnums=1)
    plain, plain_grad = value_and_grad(params, False)
    rows, rows_grad = value_and_grad(params, True)
    np.testing.assert_allclose(rows, plain, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(plain_grad), jax.tree.leaves(rows_grad), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * float(jnp.max(jnp.abs(a))))
    ensemble = jax.tree.map(lambda p: jnp.stack([p, 0.5 * p]), params)
    np.testing.assert_allclose(
        jax.jit(jax.vmap(lambda p: motion_loss(p, True)))(ensemble),
        [plain, value_and_grad(jax.tree.map(lambda p: 0.5 * p, params), False)[0]], rtol=1e-6)


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_dropout_keep_rate_and_independence(rate):
    keys = jax.random.split(jax.random.key(3), 64)
    masks = np.asarray(jax.vmap(lambda k: nets.dropout_keep(k, (20, 128), rate))(keys))
    assert masks.dtype == bool and masks.shape == (64, 20, 128)
    assert abs(masks.mean() - (1 - rate)) < 0.01  # 164k draws: 4 sigma is 0.005 at 0.5
    flat = masks.reshape(64, -1).astype(float)
    # Masks of vmapped windows (consecutive keys) and of neighbouring activations.
    assert abs(np.corrcoef(flat[:-1].ravel(), flat[1:].ravel())[0, 1]) < 0.02
    assert abs(np.corrcoef(flat[:, :-1].ravel(), flat[:, 1:].ravel())[0, 1]) < 0.02
    again = np.asarray(nets.dropout_keep(keys[5], (20, 128), rate))
    np.testing.assert_array_equal(again, masks[5])


def test_gnss_quality_inputs_flag_absent_fields():
    gnss = schema.GnssEpochs(
        z=jnp.array([1.0, 2.0, 3.0, jnp.nan]),
        std=jnp.array([0.01, 0.01, jnp.nan, -1.0]),
        num_satellites=jnp.array(jnp.nan),
        dop=jnp.array(2.5),
        solution_type=jnp.array(int(schema.SolutionType.UNKNOWN)),
        available=jnp.array(True),
        latency=jnp.array(0.0),
    )
    x = nets.gnss_quality_inputs(gnss)
    assert np.isfinite(x).all()
    np.testing.assert_allclose(x[:2], [0.0, 0.0])  # satellites not reported
    np.testing.assert_allclose(x[2:6], [-2.0, -2.0, 0.0, -4.0])  # log10 std, floored
    np.testing.assert_allclose(x[6:10], [1.0, 1.0, 0.0, 1.0])  # std present flags
    np.testing.assert_allclose(x[10:12], [0.5, 1.0])  # dop / 5 and present
    np.testing.assert_allclose(x[12:17], 0.0)  # unknown solution type: no one-hot
    np.testing.assert_allclose(x[17:21], [1.0, 1.0, 1.0, 0.0])  # heading unmeasured
    np.testing.assert_allclose(x[21], 1.0)


def test_innovation_features_layout():
    """[tanh(r / c), log(1 + |r| / c), log(1 + unaided s), log(1 + |speed|), log(1 + bias
    age / 60 s)]; a reversing car's speed reads like a forward one's."""
    r = jnp.array([[10.0, -10.0, 0.5, -0.2], [0.0, 0.0, 0.0, 0.0]])
    c = jnp.array([5.0, 5.0, 1.0, 0.2])
    x = np.asarray(nets.innovation_features(r, c, jnp.array([3.0, -1.0]), jnp.array([-1.5, 20.0]),
                                            jnp.array([0.0, 120.0])))
    assert x.shape == (2, nets.INNOVATION_FEATURES)
    np.testing.assert_allclose(x[0, :4], np.tanh([2.0, -2.0, 0.5, -1.0]), rtol=1e-6)
    np.testing.assert_allclose(x[0, 4:8], np.log1p([2.0, 2.0, 0.5, 1.0]), rtol=1e-6)
    np.testing.assert_allclose(x[:, 8], np.log1p([3.0, 0.0]), rtol=1e-6)  # clock floored at 0
    np.testing.assert_allclose(x[:, 9], np.log1p([1.5, 20.0]), rtol=1e-6)
    np.testing.assert_allclose(x[:, 10], np.log1p([0.0, 2.0]), rtol=1e-6)


def test_saved_model_configs_get_the_fields_added_since_at_their_old_values():
    old = default.get_model_config()
    del old["fusion_encoder_negative_slope"]  # saved before the field existed: ReLU
    assert nets.with_added_fields(old).fusion_encoder_negative_slope == 0.0
    assert nets.make_model(nets.with_added_fields(old)).fusion_encoder_negative_slope == 0.0
    new = default.get_model_config()
    new.fusion_encoder_negative_slope = 0.01
    assert nets.with_added_fields(new.to_dict()).fusion_encoder_negative_slope == 0.01


def test_an_unknown_feature_dtype_is_refused_by_name():
    with pytest.raises(ValueError, match=r"feature_dtype.*float16"):
        nets.matmul_dtype("float16")


def test_bfloat16_features_round_only_the_input_only_matmuls(model, params, drive):
    """Same parameters; MotionNet's corrections move, the recurrence is float32."""
    bf16 = model.clone(feature_dtype="bfloat16")
    shapes = jax.tree.map(jnp.shape, jf.init_params(bf16, jax.random.key(0)))
    assert shapes == jax.tree.map(jnp.shape, params)
    carry = jf.init_carry(model, jnp.asarray(drive.initial_state))
    cycles = jax.tree.map(jnp.asarray, schema.drive_cycles(drive))
    features = {dtype: jf.input_features(model.clone(feature_dtype=dtype), params, carry, cycles)
                for dtype in ("float32", "bfloat16")}
    for name in ("delta_u", "projected_windows", "measurement_encoding"):
        a, b = (np.asarray(getattr(features[d], name)) for d in ("float32", "bfloat16"))
        assert b.dtype == np.float32
        assert 0.0 < np.abs(a - b).max() < 0.02 * np.abs(a).max() + 1e-6, name


def test_widths_come_from_the_config():
    config = default.get_model_config()
    config.motion_hidden = (8, 8, 8, 8, 5, 8, 8)
    model = nets.make_model(config)
    params = jf.init_params(model, jax.random.key(0))
    assert params["params"]["motion_net"]["MLP_0"]["Dense_4"]["kernel"].shape == (8, 5)


def test_parameter_counts_at_paper_sizes():
    model = nets.make_model(paper.get_model_config())
    counts = nets.parameter_counts(jf.init_params(model, jax.random.key(0)))
    # MotionNet: 16->128, 3x 128->128, 128->64, 2x 64->64, 64->3 (weights + biases).
    expected_motion = (16 * 128 + 128) + 3 * (128 * 128 + 128) + (128 * 64 + 64) + 2 * (
        64 * 64 + 64
    ) + (64 * 3 + 3)
    assert counts["motion_net"] == expected_motion
    assert counts["classifier"] == (64 * 64 + 64) + (64 * 3 + 3)
    assert sum(counts.values()) == sum(x.size for x in jax.tree.leaves(model.init(
        jax.random.key(0), jnp.zeros(6), jnp.zeros(10), jax.tree.map(
            jnp.asarray, schema.GnssEpochs(np.zeros(4), np.ones(4), 0.0, 1.0, 0, True, 0.0))
    )))
