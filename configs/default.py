"""Default configuration: the paper's model and losses, sized to train on a 2-core CPU.

Widths are smaller than ``configs/paper.py``'s (the paper gives only layer counts and the
64-d features); the structure, the losses, their weights and the two training stages are
the paper's. ``python train.py`` uses this file.
"""

import ml_collections


def get_model_config() -> ml_collections.ConfigDict:
    """The networks (jaxfuse.nets.make_model)."""
    m = ml_collections.ConfigDict()
    # MotionNet: seven hidden layers; the fifth (index 4) gives the motion feature Q.
    m.motion_hidden = (64, 64, 64, 64, 32, 32, 32)
    m.motion_feature_layer = 4
    # MeasurementNet: four dense layers then an LSTM whose state is R.
    m.measurement_hidden = (64, 64, 64, 64)
    m.measurement_lstm = 32
    m.classifier_hidden = 32
    # FusionNet: one-layer encoder, LSTM, decoder of two hidden layers plus the output.
    m.fusion_encoder = 64
    m.fusion_lstm = 64
    m.fusion_decoder = (64, 32)
    m.motion_window = 20  # m of eq:fusion_net, fixed by the model
    m.dropout = 0.1
    # FusionNet's encoder: ReLU (0), or leaky ReLU with this slope. The encoder is the LSTM's
    # only input, and with ReLU and the paper's 1e-2 learning rate its units die early:
    # runs that stuck with one constant gain for every fix kept 4 to 15 of 64 active, the
    # shipped run 29. A leaky unit still passes a gradient, which Adam scales up: five of
    # six leaky runs had their validation loss below 700 by step 400 (the shipped ReLU run
    # by step 700; two collapsed ones never). But full main jobs with 0.01 came out worse
    # than with ReLU for both seeds tried (docs/experiments.md, "Where the learned filter
    # loses, and where it wins"). configs/ablation.py uses 0.01.
    m.fusion_encoder_negative_slope = 0.0
    # Operand dtype of the matmuls that read the inputs alone (MotionNet, MeasurementNet's
    # dense layers, FusionNet's window block): "bfloat16" runs them on the bf16 matrix units
    # of recent CPUs and GPUs, sums and the recurrence staying float32. How a trained
    # model runs, not what it learns: evaluate and export take --feature_dtype.
    m.feature_dtype = "float32"
    # c of eq:inno: the innovation at which tanh starts to saturate (m, m, m/s, rad).
    m.innovation_scale = (5.0, 5.0, 1.0, 0.2)
    # sigmoid(-1) = 0.27: the untrained filter trusts GNSS a little, like a cautious EKF.
    m.gain_logit_init = -1.0
    # Fixed input divisors: typical magnitudes of each channel (schema order).
    m.imu_scale = (3.0, 3.0, 9.81, 0.2, 0.2, 0.3)
    m.chassis_scale = (15.0, 15.0, 15.0, 15.0, 15.0, 3.0, 1.0, 3.0, 3.0, 0.3)
    return m


def get_loss_config() -> ml_collections.ConfigDict:
    """Weights of eq:loss_rel / eq:loss_abs and the validity thresholds (Section III)."""
    loss = ml_collections.ConfigDict()
    loss.alpha = (1e3, 1e3, 1e3, 1e5)
    # Not the paper's (1, 1, 1, 10): with metre-level fixes the position term outweighs a
    # 0.03 rad heading error a thousandfold. At 100 a 0.03 rad error costs what 0.3 m
    # does; 1000 (0.03 rad as 1 m) made the test set's heading 0.026 rad but its position
    # 4 % and the trip's 28 % worse in one run, for the learned filter and the EKF fitted
    # on it.
    loss.beta = (1.0, 1.0, 10.0, 100.0)
    # Not the paper's 1: its errors are decimetres, ours (a receiver mixture) metres, and
    # at 1 m the absolute loss is L1 over most of them while every table is an RMSE.
    loss.huber_delta = 3.0
    loss.validity_thresholds = (1.0, 0.5, 0.1)  # m, m/s, rad
    loss.relative_weight = 1.0
    loss.validity_weight = 1.0
    loss.absolute_weight = 1.0
    # Not in the paper: cross entropy of the gain against a target (see
    # jaxfuse.losses.gain_supervision_loss); without it the gains collapse to a constant.
    # Per component (x, y, v, psi). 0.3 on the position: at 1, with the validity labels
    # as targets, it pulled the gains of metre-level receivers (whose fixes are rarely
    # "valid" by the 1 m threshold, yet worth a small gain) below what the absolute loss
    # wants. 0.03 on speed and heading:
    # nearly every Doppler speed and course is "valid" by 0.5 m/s and 0.1 rad, so a
    # stronger pull drives those gains to 1 and the filter copies the noise the EKF
    # smooths; the absolute loss sets them, and the labels still push down wild ones.
    # None on the heading: even at 0.03 it held the heading gain at about half of every
    # course, 2 to 8 times too much once the gyro bias is learnt (README); wild courses
    # are the outlier features' and the recovery rule's to refuse.
    loss.gain_weight = (0.3, 0.3, 0.03, 0.0)
    # The position gains' targets: "validity", the labels (1 for a fix within 1 m); or
    # "one_step", the gain that would have put each update nearest the truth
    # (jaxfuse.losses.one_step_position_gain), each epoch weighted by its innovation
    # squared up to one_step_scale (m). one_step lowers the open-sky gains on city drives
    # from 0.10-0.20 to 0.02-0.06, but over two seeds of each target its errors stayed
    # within the spread between runs, better on some drive sets and worse on others
    # (docs/experiments.md, "Where the learned filter loses"), so the default stays the
    # labels.
    loss.gain_target = "validity"
    loss.one_step_scale = 1.0
    return loss


def get_train_config() -> ml_collections.ConfigDict:
    """Optimiser, the two stages, logging and checkpoints (jaxfuse.training)."""
    t = ml_collections.ConfigDict()
    t.learning_rate = 1e-2  # the paper's initial rate
    t.weight_decay = 1e-4
    t.grad_clip_norm = 1.0
    # Validation and best/ use the parameters averaged over about the last 100 steps.
    t.average_decay = 0.99
    t.warmup_steps = 20
    t.batch_size = 64
    # Stage 1: 5 s segments; stage 2: fine-tuning on 20 s segments (paper: 3000 + 600
    # epochs; here sized for ~15 minutes on 2 cores: 75 x 32 + 12 x 20 steps).
    t.short_epochs = 32
    t.long_epochs = 20
    t.log_every = 5
    t.checkpoint_every = 100
    t.keep_checkpoints = 3
    t.validation_segments = 32
    # A trained model to start from (fine-tuning): a checkpoint folder or the name of
    # shipped weights ("default"); its model config replaces config.model. "": scratch.
    t.init = ""
    # Modules left as they are (no update, no weight decay): e.g. ("motion_net",) to
    # fine-tune only the measurement side on a new receiver. (): train them all.
    t.frozen = ()
    # Cap the learned position gain in training and validation by the tuned EKF's weight
    # on each fix, as evaluation caps it; the EKF is fitted first, on the same data
    # (jaxfuse.pipeline.train). Off: FusionNet's gains alone, the paper's training.
    t.gain_ceiling = False
    return t


def get_augment_config() -> ml_collections.ConfigDict:
    """Training-time randomisation of the receiver's reports (jaxfuse.augment)."""
    a = ml_collections.ConfigDict()
    # Each quality field absent in a quarter of the segments, all at once in 15 %: about
    # 1 in 5 segments looks like a logger that reports none (comma2k19's u-blox).
    a.mask_prob = 0.25
    a.all_absent_prob = 0.15
    # Each segment's fix errors (and std) x0.4 to x2.5, position and speed/heading apart:
    # a class of receiver spans that between makes and antennas (notes), and a receiver
    # that reports no std shows its accuracy only through its innovations.
    a.error_scale = (0.4, 2.5)
    # Receivers' conventions: std from an optimistic 1 sigma to a 95 % figure (x2.45 for a
    # 2-D 95 % radius); HDOP to PDOP/GDOP (about 1.5-2.5x HDOP); GPS-only to four
    # constellations (about half to twice the 18 of an open road, notes).
    a.std_scale = (0.5, 2.5)
    a.dop_scale = (1.0, 2.5)
    a.satellites_scale = (0.5, 2.0)
    # About one wild fix per 20 s segment (100 epochs); half claim RTK fixed with 2 cm.
    a.outlier_prob = 0.01
    a.outlier_range_m = (20.0, 5000.0)
    a.outlier_good_flags = 0.5
    # Where a filter that has run for a while may be: metres, a few tenths of m/s, ~2 deg.
    a.initial_error_std = (2.0, 2.0, 0.3, 0.03)
    # A quarter of the segments start as after an outage of 2 s to 3 min (tunnels run
    # minutes): dead reckoning on MEMS gyros and CAN speed drifts about 0.3 m per second
    # of outage and 0.09 deg/s (the tuned EKF ends the trip's 176 s tunnel 97 m off).
    a.outage_start_prob = 0.25
    a.outage_start_s = (2.0, 180.0)
    a.outage_error_rate = (0.3, 0.3, 0.0, 0.0015)
    # A quarter start exactly at the truth, told so (unaided_s = 0), as every evaluation
    # here starts both filters and the tuned EKF is told with its 0.1 m initial std;
    # without them the learned filter cannot trust a known start and the EKF can (with a
    # 2 m initial std the tuned EKF's test RMSE goes from 2.81 to 4.24 m, benchmarks/
    # ekf_known_start.py). The rest (initial_error_std) are said to be 7 s old: 2 m at
    # the 0.3 m/s drift above.
    a.exact_start_prob = 0.25
    a.perturbed_start_age_s = 7.0
    # Half the segments' filters start with a converged gyro bias estimate (the segment's
    # own bias, 0.03 deg/s off, learnt for 1 to 15 min), as a filter that has run for
    # minutes and stood at lights has; the rest with none, as after power-on. Trained
    # only on the cold 20 s starts, where a 0.25 deg/s bias drifts 5 deg, the gains took
    # half of every course over ground, also where the estimate had long converged.
    a.warm_bias_prob = 0.5
    a.warm_bias_residual = 0.0005  # rad/s
    a.warm_bias_age_s = (60.0, 900.0)
    return a


def get_baselines_config() -> ml_collections.ConfigDict:
    """Fitting the tuned EKF and training Agrobot (jaxfuse.baselines.prepare)."""
    b = ml_collections.ConfigDict()
    b.ekf_fit_steps = 150  # Adam steps on the EKF's noise parameters
    # The Huber delta of the EKF's fitting loss (m; the learned filter's is loss.huber_delta).
    # The paper's 1 fits it better than the learned filter's 3 on the simulator (RMSEs,
    # fitted before the covariance's closed form): test set 2.0395 against 2.3277 m
    # (seed 0) and 2.0889 against 2.4031 (seed 1), trip 5.069 against 5.733 and 7.259
    # against 9.373; about the same on comma2k19 (0.3229 against 0.3263, 0.3307 against
    # 0.3007) and the city drives.
    b.ekf_huber_delta = 1.0
    b.agrobot_steps = 1500  # TCN steps at batch 64 (its code trains 3000 epochs)
    b.agrobot_max_windows = 20000
    return b


def get_logs_config() -> ml_collections.ConfigDict:
    """Recorded drives to train and test on (jaxfuse.training_data, jaxfuse.io.segments)."""
    lc = ml_collections.ConfigDict()
    # Open-format log folders or comma2k19 segment/route folders (or folders of them).
    lc.train = ()
    lc.test = ()  # held out: evaluated beside the simulator's test set as split "logs"
    # Share of each stage's segments that are simulated when logs are given: enough of
    # the receiver and car mixture to keep what the simulator taught (0: logs only).
    lc.sim_share = 0.25
    lc.overlap = 0.5  # share of a window that the next one repeats
    lc.validation_fraction = 0.2  # of the drives, held out whole
    # At most this many segments per stage for fitting the tuned EKF and Agrobot (they
    # sample minibatches from these; memory stays bounded for long logs).
    lc.baseline_segments = 2048
    return lc


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.model = get_model_config()
    config.loss = get_loss_config()
    config.train = get_train_config()
    config.augment = get_augment_config()
    config.baselines = get_baselines_config()
    config.logs = get_logs_config()
    from jaxfuse.sim.config import get_data_config

    config.data = get_data_config("default")
    return config
