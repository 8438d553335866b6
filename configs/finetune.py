"""Fine-tuning the shipped default model on your own logs.

    python train.py --config configs/finetune.py --logs LOGS --logs_test HELD_OUT --workdir DIR

Starts from ``jaxfuse/pretrained/default`` (the main job's model, with its model config),
at a tenth of the default learning rate, so that a few hundred steps adapt it to a
receiver or car without forgetting the simulator's mixture, a quarter of which stays in
every batch (``logs.sim_share``).

The loss keeps the paper's relative and absolute terms but drops the gain supervision and
most of the validity term: a trained model's gains no longer need the supervision that
keeps them from collapsing early in training, and at full weight those two terms (whose
labels call most metre-level fixes invalid) pull the gains below what the absolute loss
wants. Fine-tuned on 15 simulated drives of the held-out receiver (README, "Train on your
own logs"), position RMSE on 5 others was 1.735 m with the default weights and 1.680 m
with these (every module trained); the shipped model scores 1.517 m there zero-shot.

MotionNet is left as the simulator trained it (``train.frozen``): the simulator already
varies the car (wheelbase, steering ratio, speed scale, IMU biases, scale factors and
mounting) per route, and a new receiver changes nothing the motion step sees. Fine-tuned
this way on the same 15 drives, 1.583 m on the 5 (all modules: 1.680 m), and on 45
further drives of that receiver 1.824 m against the shipped model's 1.884 m (all
modules: 1.842 m). For a car far outside that variety, train it too:
``--config.train.frozen="()"``.
"""

from configs import default


def get_config():
    config = default.get_config()
    t = config.train
    t.init = "default"
    t.learning_rate = 1e-3
    t.warmup_steps = 10
    t.batch_size = 32
    t.short_epochs = 4
    t.long_epochs = 4
    t.checkpoint_every = 25
    t.frozen = ("motion_net",)
    config.logs.sim_share = 0.25
    config.loss.gain_weight = (0.0,) * 4
    config.loss.validity_weight = 0.1
    return config
