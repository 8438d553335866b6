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
  road/engine vibration on all six axes (a level ~ speed^0.5 plus an idle part; white noise
  plus a 10-20 Hz mount resonance and a 1-2 Hz body mode, anchored on comma2k19); each is
  zero to switch it off.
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
  rare wild outliers (20 m to 2 km) that carry the receiver's best-looking flags (an RTK
  receiver's say RTK fixed with a ~2 cm std). The reported std only knows the base noise
  and HDOP, so under multipath it understates the error by the factor the NLOS term adds:
  the paper's central problem. Tunnels give no fix, or (per receiver) stale repeated
  fixes or dead-reckoned extrapolations flagged only by few satellites and DOP 99.99.
  Fixes lag the truth by the route's latency, reported per epoch (``GnssEpochs.latency``).
Receiver population (``gnss.profiles``)
  Each route draws one receiver profile from its split's ``receiver_mix`` (a Weyl sequence
  over the routes, so every run of routes holds the mix's proportions) and a latency
  uniform in the profile's ``latency_range_s`` (within 0-0.2 s). A profile overrides the
  receiver model above and sets its conventions: which fields it reports (NaN, or type
  UNKNOWN, where not), its best solution type, its update rate, the std convention
  (1 sigma or 95 %), HDOP or PDOP, how satellites are counted, and its heading:

  * ``rtk_dual``: the paper's receiver (the defaults above): RTK, signed Doppler speed
    along the vehicle axis and a dual-antenna heading, sub-degree when its moving-base
    solution is fixed, noisier when float, invalid (NaN) or garbage otherwise, worse and
    unreported when slow.
  * ``spp_sbas``: single-point / SBAS module, 1.5-5 m open sky, tens of metres in canyons.
  * ``logger``: position, speed and course only (comma2k19's u-blox log): no std, DOP,
    satellites or type; metre-level error, strongly correlated in time.
  * ``phone``: 1 Hz (every 5th epoch), metres, long multipath, optimistic accuracy, no
    DOP or type.
  * ``l1l5_module`` (``gnss.held_out``: in no training split, in test as a zero-shot
    receiver): dual-frequency, std as a 95 % figure, PDOP, satellites of four
    constellations (25-35), DGNSS / RTK float at best.

  Every profile but ``rtk_dual`` has a single antenna: z[2] is the unsigned ground speed
  and z[3] the course over ground (the Doppler velocity's direction: heading + pi when
  reversing), NaN below the profile's ``course_min_speed``. Splits may force the tunnel
  behaviour (``tunnel_mode``): the trip's receiver repeats stale, RTK-looking fixes.
Vehicle and sensor variety (``variety``)
  Per route (splits with ``vehicle_variety``; the trip keeps the paper's one car):
  wheelbase 2.5-3.1 m, steering ratio 14-19, a CAN speed scale error of +-2 %, IMU
  turn-on biases x0.5-3 and scale factors x0.5-5, an IMU mounting tilt of up to 4 deg
  pitch and 2 deg roll, IMU vibration x0.3-3 with its own resonances; and with some
  probability a car lacks its wheel speeds, steering angle, ESC accelerations and yaw
  rate, or stationary flag. Those channels are then
  derived from the others exactly as the readers derive them
  (:func:`jaxfuse.io.logformat.derive_missing_chassis`).

Config layout
-------------
``seed``, ``imu_rate_hz``, ``gnss_rate_hz``, ``dt_jitter``, ``warmup_s``, groups ``vehicle``,
``driving``, ``road``, ``imu``, ``chassis``, ``environment``, ``gnss`` (with ``profiles`` and
``held_out``), ``variety``, and one group per split (``train_short``, ``train_long``,
``test``, ``trip``) with ``num_segments``, ``duration_s``, ``segments_per_route``, the
driving/environment/receiver mixes it uses, ``tunnel_mode`` and ``vehicle_variety``.
"""

from __future__ import annotations

import math

import ml_collections

from jaxfuse.schema import SolutionType

DEG = math.pi / 180.0
KMH = 1.0 / 3.6

SPLITS = ("train_short", "train_long", "test", "trip")
TRAIN_SPLITS = ("train_short", "train_long")
# Receiver profiles (cfg.gnss.profiles); the held-out one is in test only (zero-shot).
RECEIVER_PROFILES = ("rtk_dual", "spp_sbas", "logger", "phone", "l1l5_module")
HELD_OUT_PROFILE = "l1l5_module"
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
            # Road and engine vibration (per axis, rms at vibration_ref_speed; the route's
            # vibration_mult of cfg.variety scales all six). Anchor: the comma2k19 segment
            # (phone-class IMU in a windscreen cradle, 8-20 m/s, mean 17 m/s) after removing
            # a 1 s moving average: ax 0.050, ay 0.037, az 0.054 g rms; gx 0.8, gy 1.6,
            # gz 0.19 deg/s; median 1 s window az 0.035 g, physics scalar median 52.
            # Nominal = 0.75x its rms, so that with the roughness factor below the median
            # window (physics scalar ~52) matches; its heavier bump tail puts its rms at
            # ~1.3x nominal. cfg.variety.vibration_mult spans 0.3-3x around it.
            vibration_ax=0.37,  # m/s^2 (0.75 x comma2k19 0.050 g)
            vibration_ay=0.27,  # m/s^2 (0.75 x comma2k19 0.037 g)
            vibration_az=0.40,  # m/s^2 (0.75 x comma2k19 0.054 g)
            vibration_gx=0.6 * DEG,  # rad/s (0.75 x 0.8 deg/s, mostly body roll < 3 Hz)
            vibration_gy=1.15 * DEG,  # rad/s (0.75 x 1.6 deg/s, mostly body pitch < 3 Hz)
            vibration_gz=0.15 * DEG,  # rad/s (0.75 x 0.19 deg/s)
            vibration_ref_speed=17.0,  # m/s, the comma2k19 segment's mean speed
            vibration_speed_exponent=0.5,  # rms ~ v^0.5: an ISO 8608 road (displacement
            # PSD ~ n^-2) excites a fixed body frequency with a PSD ~ v (est.; the
            # comma2k19 segment alone shows no clear trend over 8-20 m/s, road-dominated)
            vibration_roughness_log_std=0.6,  # log-normal factor on the level along the
            # road (patches, joints, potholes), mean square 1: comma2k19's 1 s windows
            # have az std 0.024/0.035/0.104 g (5/50/95 %) against an rms of 0.053 g
            vibration_roughness_tau_s=0.5,  # s; comma2k19's log window std decorrelates
            # within ~1 s (lag-1 s correlation 0.25)
            vibration_idle=0.1,  # share of the reference level left at standstill: engine
            # idle, ~5 mg on az (est.)
            # Spectrum: variance shares of white noise, a mount/body resonance at
            # vibration_mount_hz and the sprung-mass mode at vibration_body_hz (each a
            # second-order band-pass of unit peak gain). comma2k19 az: ~50 % of the energy
            # in 10-17.5 Hz (peak ~11-13 Hz), ~20 % below 5 Hz, the rest broad; its gyros
            # hold ~65 % below 2.5 Hz.
            vibration_accel_white=0.35,
            vibration_accel_mount=0.5,
            vibration_accel_body=0.15,
            vibration_gyro_white=0.2,
            vibration_gyro_mount=0.15,
            vibration_gyro_body=0.65,
            vibration_mount_hz=14.0,  # Hz, nominal; per route cfg.variety.vibration_mount_hz
            # (10-20 Hz body/seat/mount modes are typical, est.; comma2k19 peak ~11-13 Hz)
            vibration_body_hz=1.5,  # Hz, sprung-mass heave/pitch/roll modes of a car are
            # 1-2 Hz (est.); per route cfg.variety.vibration_body_hz
            vibration_mount_damping=0.2,  # damping ratio: half-power band 2 zeta f0 ~ 6 Hz
            # at 14 Hz, as wide as comma2k19's 10-17.5 Hz hump (est.)
            vibration_body_damping=0.3,  # passenger-car suspensions 0.2-0.4 (est.)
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


def _variety() -> ml_collections.ConfigDict:
    """Per-route vehicle and sensor variety (splits with ``vehicle_variety``)."""
    return ml_collections.ConfigDict(
        dict(
            enabled=True,
            wheelbase_m=(2.5, 3.1),  # uniform; compact (Yaris ~2.55 m) to large SUV or
            # pickup (~3.1 m) around the RAV4 2.66 / Camry 2.82 of the vehicle group (est.)
            steering_ratio=(14.0, 19.0),  # uniform; notes: 15.7 (Prius) to 18.3
            # (Corolla), widened a little for other makes (est.)
            speed_scale=0.02,  # CAN speed scale error, uniform +-2 %: speedometer
            # calibration on top of the tyre radius errors (notes: 1-3 %; est.)
            imu_bias_mult=(0.5, 3.0),  # log-uniform factor on the IMU turn-on biases:
            # gyro 0.075-0.45 deg/s 1 sigma, from automotive parts to consumer chips
            # (notes: 0.5 deg/s ICM-42688, +-1 to +-3 deg/s BMI055)
            imu_scale_mult=(0.5, 5.0),  # log-uniform factor on the scale-factor errors:
            # gyro 0.05-0.5 %, accel 0.15-1.5 % (notes: 0.1-1 % rate grade)
            mount_pitch_rad=(-4.0 * DEG, 4.0 * DEG),  # uniform IMU mounting tilt on top
            mount_roll_rad=(-2.0 * DEG, 2.0 * DEG),  # of the misalignment: a phone or
            # module pitched a few degrees (comma2k19: pitched 3-4 deg, rolled ~1.5 deg,
            # README); vendors ask for better than 5 deg (notes)
            vibration_mult=(0.3, 3.0),  # log-uniform factor on the IMU vibration (all six
            # axes): a module bolted to the body (0.3x) to a phone in a loose cradle on a
            # rough road (3x) around the comma2k19 level (1x); physics scalar ~15-160
            # at 17 m/s against comma2k19's 38-130 (5-95 %) (est.)
            vibration_mount_hz=(10.0, 20.0),  # uniform mount/body resonance (est.: 10-20 Hz
            # body modes; comma2k19 peaks at ~11-13 Hz)
            vibration_body_hz=(1.0, 2.0),  # uniform sprung-mass mode (est.: 1-2 Hz cars)
            # Chassis channels a car lacks on its bus (est.: retrofit loggers often see
            # only the speed); derived as the readers derive them (derive_missing_chassis).
            p_no_wheels=0.15,
            p_no_steering=0.15,
            p_no_esc=0.3,  # accelerations and yaw rate
            p_no_stationary=0.3,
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
            latency_s=0.08,  # nominal fix latency, notes: the comma2k19 u-blox fixes lag
            # their truth by ~80 ms. The simulator does not use it: each route draws its
            # receiver's latency from the profile's latency_range_s (GnssEpochs.latency);
            # it is kept for models that assume one fixed delay.
            # --- Receiver conventions (the values here are rtk_dual's; profiles override).
            latency_range_s=(0.02, 0.10),  # s, drawn uniformly per route; an RTK engine
            # outputs within tens of ms, 0.08 s measured on comma2k19 (notes) inside (est.)
            heading_source="dual_antenna",  # z[3]: "dual_antenna" heading (z[2] signed
            # along the vehicle axis) or "course" over ground (z[2] unsigned ground speed,
            # z[3] the direction of travel, psi + pi when reversing, NaN when slow)
            course_min_speed=0.5,  # m/s, course receivers report no course below this
            max_solution_type=int(SolutionType.RTK_FIXED),  # best type the engine reaches
            rate_divisor=1,  # a fix on every rate_divisor-th epoch only (1 Hz phones: 5)
            reports=ml_collections.ConfigDict(
                # Fields the receiver reports; an unreported one is NaN (type: UNKNOWN).
                dict(std=True, dop=True, satellites=True, solution_type=True)
            ),
            std_scale=1.0,  # reported std convention: 1 sigma (2.0: a 95 % figure)
            dop_scale=1.0,  # 1.0: HDOP; PDOP is ~1.9 HDOP with VDOP ~1.6 HDOP (est.)
            satellites_scale=1.0,  # satellites counted, relative to the GPS+GLONASS count
            # that sets HDOP (about 18 on open roads, notes)
            nlos_scale=1.0,  # NLOS bias size relative to the environment table
            doppler_std_scale=1.0,  # Doppler noise relative to the environment table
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
            profiles=_profiles(),
            held_out=HELD_OUT_PROFILE,  # in no training split; in test (zero-shot)
        )
    )


def _profile(**overrides) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(overrides)


def _profiles() -> ml_collections.ConfigDict:
    """Receiver profiles: overrides of the receiver model above (rtk_dual's values)."""
    dgnss = int(SolutionType.DGNSS)
    rtk_float = int(SolutionType.RTK_FLOAT)
    course = "course"
    return ml_collections.ConfigDict(
        dict(
            # The paper's receiver: RTK with a dual-antenna heading; the defaults above.
            rtk_dual=_profile(),
            # Single-antenna SPP/SBAS module (u-blox NEO class): single point or SBAS
            # (DGNSS) only; metre-level open sky, tens of metres in canyons (the NLOS
            # term with full weight: notes, lateral 8-15 m, > 30 m at intersections).
            spp_sbas=_profile(
                latency_range_s=(0.04, 0.12),  # around comma2k19's 0.08 s (notes; est.)
                heading_source=course,
                course_min_speed=1.5,  # walking speed: below it the Doppler course of a
                # single antenna wanders (est.; u-blox freezes it below 0.1 m/s, notes)
                max_solution_type=dgnss,
                actual_std_m=(0.0, 2.5, 1.2, 1.2, 1.2),  # per axis; notes: single 2-5 m
                # (good module 1.5 m RMS), DGNSS 0.4-2 m; float/fixed unused
                reported_std_m=(0.0, 1.8, 0.9, 0.9, 0.9),  # its own mild optimism (PX4
                # #9549, notes); blind to NLOS like every receiver
                nlos_weight=(0.0, 1.0, 0.9, 0.9, 0.9),  # SBAS corrects the atmosphere,
                # not multipath (est.)
                base_tau_s=30.0,  # residual atmosphere and code multipath, tens of s
                # (notes: code multipath tau ~80 s open sky; est.)
                base_white_share=0.1,  # est.: a code solution is smooth between epochs
                tunnel=_profile(p_stale=0.15, p_dead_reckoning=0.25),  # est.
            ),
            # Position + speed + course logger, like comma2k19's processed u-blox M8 log
            # (shared/data/comma2k19/README.md): no std, DOP, satellites or fix type.
            logger=_profile(
                latency_range_s=(0.05, 0.15),  # comma2k19's u-blox: ~0.08 s (notes)
                heading_source=course,
                course_min_speed=0.5,  # the comma2k19 reader's MIN_COG_SPEED
                max_solution_type=dgnss,  # M8 class: single point or SBAS
                actual_std_m=(0.0, 1.5, 0.8, 0.8, 0.8),  # per axis: ~0.5-2 m horizontal;
                # comma2k19's fix is 1.47 m RMS raw, 0.46 m after its latency (README)
                reported_std_m=(0.0, 1.2, 0.6, 0.6, 0.6),  # not reported (NaN); kept for
                # the outage model's growth only
                base_tau_s=60.0,  # strongly time-correlated: a u-blox declaring 4.84 m
                # moved a median 0.087 m between fixes (fusioncore#87, generalization
                # notes); code multipath tau ~80 s (notes)
                base_white_share=0.02,  # est., from the same 0.087 m second difference
                reports=_profile(std=False, dop=False, satellites=False, solution_type=False),
                tunnel=_profile(p_stale=0.0, p_dead_reckoning=0.1),  # a logger keeps the
                # valid fixes, so mostly silent; some modules extrapolate (est.)
            ),
            # Phone-class chipset: 1 Hz, metre-level, long multipath, optimistic
            # accuracy; satellites in use but no DOP or fix type (Android's Location
            # has neither, est.).
            phone=_profile(
                latency_range_s=(0.10, 0.20),  # OS location pipeline (est.)
                heading_source=course,
                course_min_speed=1.5,  # est., as the SPP module
                rate_divisor=5,  # 1 Hz (comma2k19's phone chipset logs 1 Hz raw epochs,
                # README); at 5 Hz: every 5th epoch
                max_solution_type=dgnss,
                actual_std_m=(0.0, 4.0, 3.0, 3.0, 3.0),  # metres: a linearly polarised
                # phone antenna (est.; notes: single 2-5 m)
                reported_std_m=(0.0, 2.0, 1.5, 1.5, 1.5),  # about 2x optimistic open sky,
                # worse under multipath (notes: 2-10x in canyons, est.)
                nlos_weight=(0.0, 1.0, 1.0, 1.0, 1.0),  # est.
                nlos_scale=1.5,  # poor multipath rejection of phone antennas (est.)
                doppler_std_scale=3.0,  # est.: noisy Doppler of a small antenna
                base_tau_s=40.0,  # long multipath: tau of tens of s (notes: ~80 s code
                # multipath; est.)
                base_white_share=0.1,  # est.
                nlos=_profile(tau_s=40.0),  # NLOS biases of tens of s (notes: seconds to
                # tens of seconds; est. upper end for a smoothed phone fix)
                reports=_profile(dop=False, solution_type=False),
                tunnel=_profile(p_stale=0.1, p_dead_reckoning=0.4),  # phones often
                # extrapolate through tunnels (est.)
            ),
            # Held out of training: a dual-frequency L1/L5 single-antenna module with
            # other conventions: std as a 2-sigma (95 %) figure, PDOP, satellites over
            # four constellations (25-35 on open roads), DGNSS / RTK float at best.
            l1l5_module=_profile(
                latency_range_s=(0.03, 0.10),  # est., like other modules
                heading_source=course,
                course_min_speed=1.0,  # est.
                max_solution_type=rtk_float,
                actual_std_m=(0.0, 1.5, 0.6, 0.3, 0.3),  # dual frequency removes the
                # ionosphere: notes DGNSS 0.4-2 m, float 0.1-0.3 m (upper end, est.)
                reported_std_m=(0.0, 1.2, 0.5, 0.25, 0.25),  # 1 sigma before std_scale
                nlos_weight=(0.0, 1.0, 0.8, 0.5, 0.5),  # est.
                nlos_scale=0.7,  # L5's 10x chipping rate shortens code multipath (est.)
                std_scale=2.0,  # reported std is a 95 % figure (~2 sigma)
                dop_scale=1.9,  # PDOP instead of HDOP (est., see dop_scale above)
                satellites_scale=1.65,  # GPS, GLONASS, Galileo, BeiDou: 18 -> ~30 on
                # open roads (est.)
                tunnel=_profile(p_stale=0.2, p_dead_reckoning=0.2),  # est.
            ),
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


def _split_defaults() -> dict:
    return dict(
        tunnel_mode="",  # "": each receiver's own tunnel behaviour, drawn per route;
        # or "silent", "stale", "dead_reckoning" for every route of the split
        vehicle_variety=True,  # per-route vehicle and sensor variety (cfg.variety)
    )


# Segment counts per scale: (train_short, train_long, test, trip duration in s).
_SCALES = {
    # A handful of segments for other modules' unit tests.
    "tiny": (8, 4, 4, 120.0),
    # CPU-sized (train.py's default). 4,800 short (6.7 h) and 800 long (4.4 h)
    # segments: many routes, so every receiver profile and car variant is seen often;
    # 240 test segments (80 min, 48 per receiver profile) give per-profile errors with a
    # few percent of sampling noise; the trip is the full 30 min.
    "default": (4800, 800, 240, 1800.0),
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
    cfg.variety = _variety()
    # Receiver mixes: training mixes every profile but the held-out one; test mixes all
    # five equally (40 routes of 4 segments at the default scale: 32 segments each).
    train_mix = dict(rtk_dual=0.3, spp_sbas=0.25, logger=0.2, phone=0.25, l1l5_module=0.0)
    test_mix = dict.fromkeys(RECEIVER_PROFILES, 1.0)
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
        receiver_mix=_mix(**train_mix),
        **_split_defaults(),
    )
    cfg.train_long = _split(
        n_long, 20.0, 4, driving_mix="train", environment_mix="train",
        receiver_mix=_mix(**train_mix), **_split_defaults(),
    )
    cfg.test = _split(
        n_test, 20.0, 4, driving_mix="train", environment_mix="train",
        receiver_mix=_mix(**test_mix), **_split_defaults(),
    )
    cfg.trip = _split(
        1,
        trip_s,
        1,
        driving_mix="urban",
        environment_mix="urban",
        min_tunnels=2,  # the paper's trail trip passes tunnels; make sure ours does
        receiver_mix=_mix(rtk_dual=1.0),  # the paper's receiver and car
        tunnel_mode="stale",  # its tunnels repeat RTK-fixed-looking fixes flagged only by
        # DOP 99.99 and < 4 satellites: the trip tests that filters ignore them
        vehicle_variety=False,
    )
    return cfg
