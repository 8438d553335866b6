"""Fine-tuning the shipped default model on your own logs.

    python train.py --config configs/finetune.py --logs LOGS --logs_test HELD_OUT --workdir DIR

Starts from ``jaxfuse/pretrained/default`` (the main job's model, with its model config)
and trains on the logs alone (``logs.sim_share`` 0) for 8 epochs of each stage at 3e-3,
three tenths of the default learning rate.

The loss keeps the paper's relative and absolute terms but drops the gain supervision and
most of the validity term: a trained model's gains no longer need the supervision that
keeps them from collapsing early in training, and at full weight those two terms (whose
labels call most metre-level fixes invalid) pull the gains below what the absolute loss
wants.

MotionNet is left as the simulator trained it (``train.frozen``): the simulator already
varies the car (wheelbase, steering ratio, speed scale, IMU biases, scale factors and
mounting) per route. For a car far outside that variety, train it too:
``--config.train.frozen="()"``.

Measured against the previous settings (a quarter of every batch simulated, 4 epochs
at 1e-3; README, "Train on your own logs"), position RMSE in m:

* 12 six-minute city drives made without our simulator (``benchmarks/city_drives.py
  --seed 7``), evaluated on its 9 drives of seed 1: 20 s windows 1.375 zero-shot, 1.110
  with the previous settings, 0.688 with these; whole drives 3.134, 2.888 and 2.520.
  The tuned EKF fitted on the same logs: 0.351 and 1.460.
* 15 drives of the held-out receiver (``l1l5_module``, seed 2026), evaluated on the other
  5: 1.227 zero-shot, 1.240 with the previous settings, 1.207 with these (the EKF fitted
  on the 15 logs: 1.199); on 45 further drives (seed 4242) 1.222 with these against that
  EKF's 1.279.
* The simulated test set after fine-tuning: 1.983 (city) and 2.031 (l1l5) m against the
  shipped model's 2.032: nothing of the simulator was forgotten.
"""

from configs import default


def get_config():
    config = default.get_config()
    t = config.train
    t.init = "default"
    t.learning_rate = 3e-3
    t.warmup_steps = 10
    t.batch_size = 32
    t.short_epochs = 8
    t.long_epochs = 8
    t.checkpoint_every = 25
    t.frozen = ("motion_net",)
    config.logs.sim_share = 0.0
    config.loss.gain_weight = (0.0,) * 4
    config.loss.validity_weight = 0.1
    return config
