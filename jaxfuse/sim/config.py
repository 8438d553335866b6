"""Every simulator parameter, with the reason for its magnitude: the one place they live.

Sources are the table in ``shared/notes/sensor-realism.md`` (cited as "notes"); "est." marks a
judgement where no source gave a number. Each value below carries its reason beside it.

The simulated world, effect by effect
-------------------------------------
Vehicle (:mod:`~jaxfuse.sim.vehicle`)
  Kinematic bicycle about the rear axle: yaw rate = v tan(delta) / wheelbase. Speed follows
  cycloidal S-curves between block target speeds, each as short as the longitudinal
  acceleration and jerk limits allow; turns are planned so that v^2 kappa stays under the
  lateral limit and delta under the steering lock. Grade and bank vary smoothly with
  distance (a road-crown offset plus a few sinusoids), so gravity leaks into the
  accelerometers although the 2D state has no slope.
Manoeuvres (:mod:`~jaxfuse.sim.scenarios`)
  cruise (with gentle curves), high speed, accelerate and brake to a stop, hard brake (with
  hard acceleration), standing still, left and right turns at intersections, U-turns,
  roundabouts (entry, circulation, exit deflections), lane changes, nudging, slow creeping
  and reversing. Environments are stretches along the road (open sky, urban canyon, dense
  canopy, tunnel, overpass); after a tunnel or overpass comes a time-based re-acquisition.
IMU (:mod:`~jaxfuse.sim.sensors`)
  Mounting misalignment, scale factor, turn-on bias, bias random walk, white noise and
  speed-dependent road vibration on the accelerometers; each is zero to switch it off.
Chassis
  Wheel speeds from rigid-body kinematics (track width, front-wheel steer), tyre radius
  scale errors (common and per wheel), slip of the driven wheels under acceleration and of
  all wheels under braking, a zero reading below the tone-wheel threshold, CAN quantisation,
  a delay of a few samples; the nominal speed is the mean of the wheels signed by the gear;
  steering wheel angle = road-wheel angle x ratio + offset, quantised; a stationary flag;
  the ESC's accelerations (which see gravity too) and yaw rate with their own bias, noise
  and quantisation.
GNSS (:mod:`~jaxfuse.sim.gnss`)
  Solution type from a slowly varying quality process against per-environment shares;
  position error = base noise (by solution type x HDOP x environment) + NLOS multipath
  (Gauss-Markov in the along/cross-track frame, decorrelating with time and distance,
  growing and fading as the car enters and leaves a canyon) + re-acquisition jumps +
  rare wild outliers. The reported std only knows the base noise and HDOP, so under
  multipath it understates the error by the factor the NLOS term adds: the paper's
  central problem. Tunnels give no fix, or (per receiver) stale repeated fixes or
  dead-reckoned extrapolations flagged only by few satellites and DOP 99.99. Doppler speed
  is signed like the truth (the ENU Doppler velocity projected on the vehicle axis, as a
  dual-antenna receiver's heading allows). Dual-antenna heading is sub-degree when its
  moving-base solution is fixed, noisier when float, invalid (NaN) or garbage otherwise,
  and worse, unreported, when slow. Fixes lag the truth by a latency.

Config layout
-------------
``seed``, ``imu_rate_hz``, ``gnss_rate_hz``, ``dt_jitter``, ``warmup_s``, groups ``vehicle``,
``driving``, ``road``, ``imu``, ``chassis``, ``environment``, ``gnss``, and one group per split
(``train_short``, ``train_long``, ``test``, ``trip``) with ``num_segments``, ``duration_s``,
``segments_per_route`` and the driving/environment mixes it uses.
"""

from __future__ import annotations

import math

import ml_collections

DEG = math.pi / 180.0
KMH = 1.0 / 3.6

SPLITS = ("train_short", "train_long", "test", "trip")
ENV_NAMES = ("open_sky", "urban_canyon", "dense_canopy", "tunnel", "overpass", "reacquisition")


def _vehicle() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            wheelbase_m=2.7,  # mid-size car (RAV4 2.66 m, Camry 2.82 m)
            track_width_m=1.6,  # same class, rear track 1.57-1.62 m
            steering_ratio=16.9,  # notes: RAV4 16.9 (Prius 15.7, Corolla 18.3)
            max_road_wheel_angle_rad=35.0 * DEG,  # lock: radius L/tan ~3.9 m, within the
            # 7.3 m AASHTO design turning radius that U-turns are planned to
        )
    )


def _mix(**weights: float) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(weights)


def _driving() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            accel_max=2.0,  # m/s^2, comfortable launch (est.; typical 1-2.5)
            accel_hard=3.5,  # m/s^2, full-throttle mid-size car (~0-100 km/h in 8 s)
            decel_max=3.0,  # m/s^2, just under the 3.4 AASHTO design value (notes)
            decel_hard=5.0,  # m/s^2, "most drivers exceed 4.5 in urgent stops" (notes)
            jerk_max=2.5,  # m/s^3, comfortable, in the 0.5-15 range (notes)
            jerk_hard=10.0,  # m/s^3, near the ~12 reference driver of UNECE R157 (notes)
            lat_accel_max=3.0,  # m/s^2, "balanced" passenger comfort (notes: 2 slow, 4 fast)
            lane_change_lat_accel=1.5,  # m/s^2, lane changes are gentler than turns (est.)
            urban_speed=(6.0, 15.0),  # m/s, 22-54 km/h city cruising (est.)
            high_speed=(22.0, 33.0),  # m/s, 80-120 km/h expressway
            turn_speed=(3.0, 8.0),  # m/s, intersection turns (before the lateral limit)
            turn_radius_m=(8.0, 20.0),  # intersection corner radii (est.)
            u_turn_radius_m=(6.0, 9.0),  # around the 7.3 m AASHTO design radius (notes)
            roundabout_radius_m=(10.0, 25.0),  # driving line inside 21-61 m inscribed
            # diameters (TxDOT, notes)
            reverse_speed=(0.8, 2.5),  # m/s, parking manoeuvres (est.)
            creep_speed=(0.2, 1.5),  # m/s, traffic-jam creeping, partly below the
            # tone-wheel threshold on purpose
            hard_fraction=0.15,  # share of stops and launches that are hard (est.)
            mixes=ml_collections.ConfigDict(
                dict(
                    # Relative frequencies of manoeuvres. "train" covers everything the
                    # paper names; "urban" is the trail trip: slower, turn-rich.
                    train=_mix(
                        cruise=4.0,
                        high_speed=1.0,
                        stop=1.5,
                        hard_brake=0.5,
                        standstill=0.7,
                        turn_left=1.2,
                        turn_right=1.2,
                        u_turn=0.5,
                        roundabout=0.5,
                        lane_change=1.5,
                        nudge=0.8,
                        creep=0.6,
                        reverse=0.4,
                    ),
                    urban=_mix(
                        cruise=3.0,
                        high_speed=0.0,
                        stop=2.0,
                        hard_brake=0.2,
                        standstill=0.8,
                        turn_left=1.5,
                        turn_right=1.5,
                        u_turn=0.6,
                        roundabout=0.8,
                        lane_change=1.2,
                        nudge=0.8,
                        creep=0.6,
                        reverse=0.1,
                    ),
                )
            ),
        )
    )


def _road() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            grade_std=0.025,  # rad, ~2.5 % rms; city streets rarely exceed 6-8 % (notes)
            grade_max=0.10,  # rad, clip: steep but legal (6-18 % by road class, notes)
            bank_std=0.01,  # rad, undulation of cross-slope (est.)
            crown_std=0.02,  # rad, 2 % drainage crown/superelevation offset (notes 2-8 %)
            bank_max=0.08,  # rad, 8 % superelevation maximum (notes)
            wavelength_m=(150.0, 1500.0),  # hills and dips along a route (est.)
        )
    )


def _imu() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            gyro_noise_density=0.008 * DEG,  # rad/s/sqrt(Hz), BMI160 class (notes 0.003-0.014)
            accel_noise_density=120e-6 * 9.81,  # m/s^2/sqrt(Hz), MTi-1 (notes 60-150 ug)
            accel_vibration_per_speed=0.004,  # (m/s^2)/(m/s): road and engine vibration
            # dominate a car's accelerometer noise, ~0.1 m/s^2 at 25 m/s (est.)
            gyro_bias_rw=10.0 * DEG / 3600.0 / math.sqrt(600.0),  # rad/s/sqrt(s): drifts by
            # the ~10 deg/h bias instability of automotive MEMS over 10 min (notes)
            accel_bias_rw=1e-4,  # m/s^2/sqrt(s): ~4 mg over 30 min (est.; the 5e-5 m/s^2
            # drift of the mid-grade preset in the notes is a tactical-grade figure)
            gyro_turn_on_bias=0.15 * DEG,  # rad/s, 1 sigma; ~0.5 deg/s (ICM-42688, notes)
            # taken as a 3-sigma bound for an automotive part
            accel_turn_on_bias=0.05,  # m/s^2, 1 sigma; ~15 mg (ASM330LHH, notes) at 3 sigma
            gyro_scale_factor=0.001,  # 0.1 %, ASM330LHH class (notes)
            accel_scale_factor=0.003,  # 0.3 %, same (notes)
            misalignment_rad=1.5 * DEG,  # 1 sigma per axis, notes' 1-3 deg estimate
        )
    )


def _chassis() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            tyre_common_scale_std=0.015,  # loaded vs nominal radius and wear, shared by the
            # four tyres (notes: ~3 % loaded/unloaded, ~2 % wear)
            tyre_wheel_scale_std=0.005,  # per-wheel pressure/wear differences (est.),
            # together 1-3 % per wheel as in the notes
            wheel_speed_quantum=0.01 * KMH,  # m/s, 0.01 km/h per bit (Toyota DBC, notes)
            wheel_speed_min=1.5 * KMH,  # m/s, tone wheels read zero below 1-2 km/h (notes)
            slip_per_g=0.05,  # slip ratio per g of longitudinal accel: ~1.5 % at 0.3 g,
            # within "normal driving under 1-2 %", ~25 % at 5 m/s^2 braking is avoided by ABS
            # (est.); driven (front) wheels slip forward under traction, all wheels
            # backward under braking
            delay_steps=3,  # 30 ms CAN delay at 100 Hz (est. "a few samples")
            steering_offset_std=0.8 * DEG,  # rad at the steering wheel: "a few tenths to
            # degrees" (notes)
            steering_quantum=0.1 * DEG,  # rad, 0.1 deg fraction signal (opendbc, notes)
            stationary_speed=0.02,  # m/s, standstill flag threshold (est.)
            esc_accel_noise=0.03,  # m/s^2 per sample (est.; ESC sensors are filtered)
            esc_accel_bias=0.05,  # m/s^2, 1 sigma (est., like the IMU's turn-on bias)
            esc_accel_quantum=0.036,  # m/s^2 per bit (Toyota, notes)
            esc_yaw_noise=0.1 * DEG,  # rad/s per sample (est.)
            esc_yaw_bias=0.2 * DEG,  # rad/s, 1 sigma (est.)
            esc_yaw_quantum=0.244 * DEG,  # rad/s per bit (Toyota, notes)
        )
    )


def _env_mix(**weights: float) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(weights)


def _environment() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            # Stretch lengths along the road, metres (est. from city blocks and structures).
            length_m=ml_collections.ConfigDict(
                dict(
                    open_sky=(150.0, 1200.0),
                    urban_canyon=(150.0, 900.0),
                    dense_canopy=(80.0, 400.0),
                    tunnel=(80.0, 600.0),
                    overpass=(15.0, 40.0),
                )
            ),
            canyon_severity_log_std=0.5,  # canyon-to-canyon spread of NLOS bias size (est.)
            reacquisition_s=ml_collections.ConfigDict(
                dict(
                    # Notes: a held fix recovers in seconds; a lost one takes seconds to
                    # minutes to re-initialise RTK.
                    tunnel=(10.0, 40.0),
                    overpass=(2.0, 6.0),
                )
            ),
            mixes=ml_collections.ConfigDict(
                dict(
                    # Stretch frequencies; with the lengths above "train" drives about two
                    # thirds of its distance under open sky and a quarter in canyons.
                    train=_env_mix(
                        open_sky=0.45,
                        urban_canyon=0.30,
                        dense_canopy=0.12,
                        tunnel=0.05,
                        overpass=0.08,
                    ),
                    urban=_env_mix(
                        open_sky=0.35,
                        urban_canyon=0.38,
                        dense_canopy=0.10,
                        tunnel=0.08,
                        overpass=0.09,
                    ),
                )
            ),
        )
    )


def _gnss_env(**values) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(values)


def _gnss() -> ml_collections.ConfigDict:
    # Per-environment columns (est. unless noted):
    #   p_fixed/p_float/p_dgnss: share of epochs of each solution type (rest single point);
    #   p_drop: share of epochs with no message; noise_mult: base-noise factor;
    #   nlos_along_m/nlos_cross_m: NLOS bias std (cross-track is worse: the street hides the
    #   satellites across it; notes: lateral 8-15 m, > 30 m at intersections);
    #   sats_mean/sats_sd; hdop_geometry: HDOP factor for sky-view shape;
    #   doppler_std: m/s; heading_p_fixed/heading_p_float; heading_p_garbage: share of
    #   non-fixed epochs with a wrong heading; outlier_rate: wild outliers per epoch.
    env = ml_collections.ConfigDict(
        dict(
            open_sky=_gnss_env(
                p_fixed=0.88,
                p_float=0.07,
                p_dgnss=0.04,  # RTK fixed with episodes
                p_drop=0.005,
                noise_mult=1.0,
                nlos_along_m=0.0,
                nlos_cross_m=0.0,
                sats_mean=18.0,
                sats_sd=2.0,
                hdop_geometry=0.9,  # notes: ~18, HDOP ~1
                doppler_std=0.03,  # notes: 0.03 m/s RMS
                heading_p_fixed=0.95,
                heading_p_float=0.04,
                heading_p_garbage=0.02,
                outlier_rate=1e-4,
            ),
            urban_canyon=_gnss_env(
                p_fixed=0.03,
                p_float=0.10,
                p_dgnss=0.35,
                p_drop=0.05,
                noise_mult=1.2,
                nlos_along_m=5.0,
                nlos_cross_m=12.0,
                sats_mean=9.0,
                sats_sd=2.5,
                hdop_geometry=1.4,
                doppler_std=0.3,  # notes: 0.1-0.5 m/s in canyons
                heading_p_fixed=0.35,
                heading_p_float=0.30,
                heading_p_garbage=0.1,
                outlier_rate=1e-3,
            ),
            dense_canopy=_gnss_env(
                p_fixed=0.15,
                p_float=0.40,
                p_dgnss=0.30,  # intermittent float
                p_drop=0.15,
                noise_mult=2.5,  # notes: 15-20 dB attenuation
                nlos_along_m=1.0,
                nlos_cross_m=2.5,  # poor cross-track geometry (notes)
                sats_mean=11.0,
                sats_sd=2.5,
                hdop_geometry=1.2,
                doppler_std=0.12,
                heading_p_fixed=0.5,
                heading_p_float=0.3,
                heading_p_garbage=0.08,
                outlier_rate=5e-4,
            ),
            tunnel=_gnss_env(
                p_fixed=0.0,
                p_float=0.0,
                p_dgnss=0.0,
                p_drop=1.0,
                noise_mult=5.0,
                nlos_along_m=0.0,
                nlos_cross_m=0.0,
                sats_mean=1.5,
                sats_sd=1.0,
                hdop_geometry=5.0,
                doppler_std=1.0,
                heading_p_fixed=0.0,
                heading_p_float=0.0,
                heading_p_garbage=1.0,
                outlier_rate=0.0,
            ),
            overpass=_gnss_env(
                p_fixed=0.0,
                p_float=0.0,
                p_dgnss=0.2,
                p_drop=0.7,
                noise_mult=3.0,
                nlos_along_m=3.0,
                nlos_cross_m=6.0,
                sats_mean=6.0,
                sats_sd=2.0,
                hdop_geometry=2.0,
                doppler_std=0.5,
                heading_p_fixed=0.1,
                heading_p_float=0.2,
                heading_p_garbage=0.5,
                outlier_rate=1e-3,
            ),
            reacquisition=_gnss_env(
                # Used for the sats/noise/heading of re-acquiring epochs; the solution
                # type comes from the place's shares capped by the progress ladder below.
                p_fixed=0.0,
                p_float=0.0,
                p_dgnss=0.0,
                p_drop=0.05,
                noise_mult=2.0,
                nlos_along_m=0.0,
                nlos_cross_m=0.0,
                sats_mean=8.0,
                sats_sd=2.0,
                hdop_geometry=1.3,
                doppler_std=0.1,
                heading_p_fixed=0.4,
                heading_p_float=0.3,
                heading_p_garbage=0.1,
                outlier_rate=2e-3,
            ),
        )
    )
    return ml_collections.ConfigDict(
        dict(
            latency_s=0.08,  # notes: the comma2k19 u-blox fixes lag their truth by ~80 ms
            antenna_baseline_m=1.0,  # dual-antenna baseline on a car roof (est.)
            # Per solution type [NONE, SINGLE, DGNSS, RTK_FLOAT, RTK_FIXED], per axis:
            actual_std_m=(0.0, 2.0, 0.7, 0.2, 0.015),  # notes: single 2-5 m (good module
            # 1.5), DGNSS 0.4-2, float 0.1-0.3, fixed 1-3 cm; times HDOP and environment
            reported_std_m=(0.0, 1.5, 0.5, 0.15, 0.01),  # receivers are mildly optimistic
            # even in open sky (PX4 #9549, notes); they never see the NLOS term
            nlos_weight=(0.0, 1.0, 0.8, 0.3, 0.0),  # how much NLOS bias reaches each type:
            # a fixed RTK solution implies clean carrier phase (est.)
            base_tau_s=5.0,  # correlation of the base error (code multipath ~tens of s
            # open-sky, notes; shorter here as type changes reshuffle it)
            base_white_share=0.4,  # share of base-error variance that is white (est.)
            quality_tau_s=12.0,  # solution-type episodes last seconds to tens of seconds
            drop_tau_s=2.0,  # dropped epochs come in bursts (est.)
            sats_tau_s=20.0,  # satellites rise, set and get masked slowly (est.)
            nlos=ml_collections.ConfigDict(
                dict(
                    enabled=True,
                    tau_s=20.0,  # notes: NLOS biases decorrelate over seconds to tens of s
                    decorrelation_m=40.0,  # ... faster with speed: tau_eff ~4 s at 10 m/s
                )
            ),
            reacquisition=ml_collections.ConfigDict(
                dict(
                    jump_std_m=4.0,  # notes: a lost fix drops to DGNSS with jumps of metres
                    # Progress fractions at which single, DGNSS, float, fixed become allowed.
                    ladder=(0.0, 0.25, 0.5, 0.8),
                )
            ),
            tunnel=ml_collections.ConfigDict(
                dict(
                    # Receiver behaviour in outages, per receiver (route): silent, repeat
                    # the last fix with its flags (stale), or extrapolate it (dead reckoning).
                    p_stale=0.25,
                    p_dead_reckoning=0.15,  # est.: as some receivers do (issue)
                    stale_dop=99.99,  # the u-blox convention for "no geometry"
                    dr_std_growth=1.0,  # m/s of reported std growth while dead reckoning
                )
            ),
            outliers=ml_collections.ConfigDict(
                dict(
                    enabled=True,
                    magnitude_m=(20.0, 2000.0),  # log-uniform; the paper's raw-GNSS RMSE of
                    # 1,593 m says km-scale ones occur
                )
            ),
            doppler=ml_collections.ConfigDict(
                dict(
                    tau_s=1.0,  # Doppler multipath is short-lived (est.)
                    reported_std=0.04,  # m/s per unit HDOP: honest in open sky (0.03
                    # actual, notes), several times too small under multipath
                )
            ),
            heading=ml_collections.ConfigDict(
                dict(
                    fixed_std_rad=0.2 * DEG,  # at 1 m baseline, inverse in baseline (notes)
                    float_std_rad=3.0 * DEG,  # est.
                    reported_float_std_rad=1.0 * DEG,  # optimistic like the position (est.)
                    reported_garbage_std_rad=2.0 * DEG,  # garbage looks plausible (est.)
                    slow_speed=1.0,  # m/s below which the heading is unreliable (issue)
                    slow_std_mult=5.0,  # static multipath does not average out (est.)
                    slow_garbage_boost=3.0,  # garbage is that much likelier when slow (est.)
                    tau_s=10.0,  # heading-solution episodes (est.)
                )
            ),
            env=env,
        )
    )


def _split(num_segments: int, duration_s: float, segments_per_route: int, **kw):
    return ml_collections.ConfigDict(
        dict(
            num_segments=num_segments,
            duration_s=duration_s,
            segments_per_route=segments_per_route,
            **kw,
        )
    )


# Segment counts per scale: (train_short, train_long, test, trip duration in s).
_SCALES = {
    # A handful of segments for other modules' unit tests; generates in well under 1 s.
    "tiny": (8, 4, 4, 120.0),
    # CPU-sized: ~20 min of training on 2 cores. 1,600 short (2.2 h) and 400 long (2.2 h)
    # segments keep the paper's ~1:1 ratio of poor-GNSS short to long data at ~1/7 of its
    # short count; 160 test segments (53 min) give per-environment errors with a few
    # percent of sampling noise; the trip is the full 30 min.
    "default": (1600, 400, 160, 1800.0),
    # The paper's Table I: 10,719 short + 18,869 long training, 1,062 test, 29.2 min trip.
    "paper": (10719, 18869, 1062, 1800.0),
}


def get_data_config(scale: str = "default") -> ml_collections.ConfigDict:
    """The simulator and dataset configuration.

    Args:
      scale: ``"tiny"``, ``"default"`` or ``"paper"``: only the segment counts (and the
        trip length for tiny) differ.

    Returns:
      A ConfigDict with every vehicle, sensor, environment and split parameter.
    """
    if scale not in _SCALES:
        raise ValueError(f"scale: expected one of {sorted(_SCALES)}, got {scale!r}")
    n_short, n_long, n_test, trip_s = _SCALES[scale]
    cfg = ml_collections.ConfigDict()
    cfg.scale = scale
    cfg.seed = 0
    cfg.imu_rate_hz = 100.0  # paper: IMU and chassis at 100 Hz
    cfg.gnss_rate_hz = 5.0  # paper: GNSS at 5 Hz; must divide imu_rate_hz
    cfg.dt_jitter = 0.0  # relative std of sample spacing (real CAN is irregular); off
    cfg.warmup_s = 10.0  # simulated before a route's first segment so delays, latency
    # and re-acquisition after an earlier tunnel have a history
    cfg.vehicle = _vehicle()
    cfg.driving = _driving()
    cfg.road = _road()
    cfg.imu = _imu()
    cfg.chassis = _chassis()
    cfg.environment = _environment()
    cfg.gnss = _gnss()
    # Routes hold several consecutive segments: cheap to generate (no warm-up per
    # segment) yet short enough that a shuffled batch still mixes many routes.
    cfg.train_short = _split(
        n_short,
        5.0,
        4,
        candidate_windows=16,  # 5 s windows per route of which 4 are kept: 2 where GNSS
        poor_per_route=2,  # is poorest (poor share ~1/2 overall), 2 at random
        driving_mix="train",
        environment_mix="train",
    )
    cfg.train_long = _split(n_long, 20.0, 4, driving_mix="train", environment_mix="train")
    cfg.test = _split(n_test, 20.0, 4, driving_mix="train", environment_mix="train")
    cfg.trip = _split(
        1,
        trip_s,
        1,
        driving_mix="urban",
        environment_mix="urban",
        min_tunnels=2,  # the paper's trail trip passes tunnels; make sure ours does
    )
    return cfg
