"""Fine-tuning the shipped default model on your own logs.

    python train.py --config configs/finetune.py --logs LOGS --logs_test HELD_OUT --workdir DIR

Starts from ``jaxfuse/pretrained/default`` (the main job's model, with its model config)
and trains for 8 epochs of each stage at 3e-3, three tenths of the default learning rate,
on the logs with a quarter of every stage simulated (``logs.sim_share`` 0.25): the
simulator's canyons, tunnels and wild fixes keep what the model learnt of them, which a
few drives rarely show. On the logs alone the fine-tuned model did better on the
validation drives but followed bad fixes in canyons of the held-out ones (below).

The loss keeps the paper's relative and absolute terms but drops the gain supervision and
most of the validity term: a trained model's gains no longer need the supervision that
keeps them from collapsing early in training, and at full weight those two terms (whose
labels call most metre-level fixes invalid) pull the gains below what the absolute loss
wants.

Training runs under the tuned EKF's cap (``train.gain_ceiling``): the job fits the EKF
on the same segments first, and every training and validation step caps the learned
position gain by its weight on each fix, as evaluation and ``jaxfuse.export --ekf_params``
run the filter. Measured on 2026-12-23 against the same fine-tune without the cap in
training, both evaluated capped (position RMSE, m): the held-out receiver's 5 drives
1.1925 against 1.2237 (the EKF fitted on the same logs 1.2027); the 9 city drives
1.504 against 1.526 (their EKF 1.350); heading 0.0102 against 0.0099 rad there. Weights
so trained lean on the cap (FusionNet's gains alone: 1.567 and 4.454 m on those drives),
so export them with ``--ekf_params WORKDIR/baselines/ekf_tuned.json``.

MotionNet is left as the simulator trained it (``train.frozen``): the simulator already
varies the car (wheelbase, steering ratio, speed scale, IMU biases, scale factors and
mounting) per route. For a car far outside that variety, train it too:
``--config.train.frozen="()"``.

Measured on 2026-12-22 against the logs alone (``--sim_share 0``, these settings
before), position RMSE in m (README, "Train on your own logs"):

* 15 drives of the held-out receiver (``l1l5_module``, seed 2026), evaluated on the other
  5: 1.227 zero-shot; 1.296 on the logs alone, 1.190 with the quarter simulated. The EKF
  fitted on the 15 logs alone: 1.198; on the same mixture: 1.203. On the logs alone the
  validation drives' RMSE fell 15 % while the held-out drives' rose: 58 % of their windows
  improved, but canyon windows with fixes 5 to 20 m off got several times worse.
* 12 six-minute city drives made without our simulator (``benchmarks/city_drives.py
  --seed 7``), evaluated on its 9 drives of seed 1, whole: 3.134 zero-shot; 2.712 on the
  logs alone, 2.504 with the quarter simulated (20 s windows 0.796; 0.753 on the logs
  alone in an earlier run). The EKF fitted on the same mixture: 1.350 (0.336).
* The simulated test set after fine-tuning: 1.977 (city) and 2.085 (l1l5) m against the
  shipped model's 2.032.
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
    t.gain_ceiling = True
    config.logs.sim_share = 0.25
    config.loss.gain_weight = (0.0,) * 4
    config.loss.validity_weight = 0.1
    return config
