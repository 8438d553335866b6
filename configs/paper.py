"""The paper's settings (Section IV): paper-sized networks, batch 8192, 3000 + 600 epochs on
paper-scale data. Meant for a GPU; on a CPU use configs/default.py.

The paper gives layer counts and the 64-d motion and measurement features; the other
widths below are ours.
"""

from configs import default


def get_model_config():
    m = default.get_model_config()
    m.motion_hidden = (128, 128, 128, 128, 64, 64, 64)  # the fifth gives the 64-d Q
    m.measurement_hidden = (128, 128, 128, 64)
    m.measurement_lstm = 64  # the paper's 64-d measurement feature
    m.classifier_hidden = 64
    m.fusion_encoder = 256
    m.fusion_lstm = 128
    m.fusion_decoder = (128, 64)
    return m


def get_config():
    config = default.get_config()
    config.model = get_model_config()
    t = config.train
    t.batch_size = 8192
    t.short_epochs = 3000
    t.long_epochs = 600
    t.warmup_steps = 200
    t.log_every = 50
    t.checkpoint_every = 500
    t.validation_segments = 1024
    from jaxfuse.sim.config import get_data_config

    config.data = get_data_config("paper")
    return config
