"""A tiny configuration for tests: small widths, a few steps, a handful of segments."""

from configs import default


def get_model_config():
    m = default.get_model_config()
    m.motion_hidden = (16, 16, 16, 16, 8, 8, 8)
    m.measurement_hidden = (16, 16, 16, 16)
    m.measurement_lstm = 8
    m.classifier_hidden = 8
    m.fusion_encoder = 16
    m.fusion_lstm = 16
    m.fusion_decoder = (16, 8)
    return m


def get_config():
    config = default.get_config()
    config.model = get_model_config()
    t = config.train
    t.batch_size = 4
    t.short_epochs = 1
    t.long_epochs = 1
    t.warmup_steps = 1
    t.log_every = 1
    t.checkpoint_every = 2
    t.validation_segments = 4
    b = config.baselines
    b.ekf_fit_steps = 3
    b.agrobot_steps = 5
    b.agrobot_max_windows = 256
    from jaxfuse.sim.config import get_data_config

    config.data = get_data_config("tiny")
    # Four batches of 4 short segments, two of long ones plus 4 for validation: the
    # shapes and step count of the training tests' data, so one process compiles the
    # train step once for both (training.compiled_steps).
    config.data.train_short.num_segments = 16
    config.data.train_long.num_segments = 12
    return config
