"""The learned filter and the tuned EKF on city drives that jaxfuse's simulator did not make.

Usage: ``python benchmarks/city_drives.py [--drives 9] [--minutes 6] [--gnss_hz 5]
[--gga] [--seed 1] [--checkpoint CKPT] [--ekf_params EKF.json] [--out DIR] [--json PATH]``

Each drive is made here with numpy alone, by models of its own (none of
:mod:`jaxfuse.sim`), and written by hand as CSV in the open log format, so the reader's
resampling is exercised too. A block grid: straight blocks of 60 to 220 m at 7 to 15 m/s,
then a stop of 3 to 40 s (35 % of intersections), a right-angle turn of 7 to 14 m radius
at 3.5 to 5.5 m/s (50 %) or straight on; about 30 % of the time stopped. Sensors: a 200 Hz
IMU tilted by up to 3 degrees, with biases and white noise; 50 Hz wheel speeds (1 % scale
error, 0.01 m/s steps, exactly 0 when stopped) and steering, with no acceleration or
yaw-rate channel; a single-point receiver 60 ms late, its error Gauss-Markov (20 s, 0.8
to 1.8 m in open sky, 4 to 9 m in canyon stretches) plus 0.25 m white and rare jumps,
reporting an optimistic std, satellites, DOP and a Doppler speed and course (none below
0.8 m/s) with the std of a 0.1 m/s Doppler noise. With ``--gga`` the same receiver reports
what an NMEA GGA sentence holds: position, satellites, DOP and fix type, with no speed,
course or std (the same drives otherwise).

Each drive is read as ``python -m jaxfuse.evaluate --drive`` reads it (at the model's R).
Whole-drive RMSE against the truth, every 100 Hz step, of the learned filter
(``--checkpoint``, default the shipped model) capped by the tuned EKF's weight on each fix
as evaluation runs it (``ours``), the same uncapped (``ours_free``) and the tuned EKF
(``--ekf_params``, default the main job's), overall and while stopped, and the position's
in the canyon stretches and in open sky apart.
"""

from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path

import common
import jax
import numpy as np
from absl import flags

from configs import default
from jaxfuse import cli, evaluate, metrics, pretrained, schema, training
from jaxfuse.baselines import ekf, run_method

_MINUTES = flags.DEFINE_float("minutes", 6.0, "length of each drive, min")
_GNSS_HZ = flags.DEFINE_float("gnss_hz", 5.0, "the receiver's rate, Hz")
_GGA = flags.DEFINE_bool("gga", False, "the receiver reports position, satellites, DOP and "
                         "fix type only (NMEA GGA): no speed, course or std")
cli.uses(cli.CHECKPOINT, cli.EKF_PARAMS, cli.OUT, cli.JSON, cli.SEED, cli.DRIVES)

DT = 0.001  # s, the generator's integration step
LATENCY_S = 0.06
G = 9.81


def _smooth(x: np.ndarray, seconds: float) -> np.ndarray:
    k = int(seconds / DT)
    padded = np.pad(x, (k // 2, k - 1 - k // 2), mode="edge")
    return np.convolve(padded, np.ones(k) / k, mode="valid")


def city_route(rng: np.random.Generator, duration_s: float):
    """Speed (m/s) and curvature (1/m) every ``DT`` over ``duration_s``, ``[n]`` each."""
    n = int(duration_s / DT)
    v, kappa = np.zeros(n), np.zeros(n)
    i, speed = 0, 0.0
    while i < n:
        cruise, block = rng.uniform(7, 15), rng.uniform(60, 220)
        action = rng.choice(["stop", "left", "right", "straight"], p=[0.35, 0.25, 0.25, 0.15])
        end_speed = {"stop": 0.0, "straight": cruise}.get(action, rng.uniform(3.5, 5.5))
        accel, brake = rng.uniform(1.2, 2.5), rng.uniform(1.5, 3.0)
        done = 0.0
        while done < block and i < n:
            remaining = block - done
            if remaining <= max(speed**2 - end_speed**2, 0.0) / (2 * brake) + 0.5:
                speed = max(speed - brake * DT, end_speed)
            elif speed < cruise:
                speed = min(speed + accel * DT, cruise)
            if action == "stop" and remaining < 0.3:
                speed = 0.0
            v[i], done, i = speed, done + speed * DT, i + 1
            if action == "stop" and speed == 0.0:
                break
        if action == "stop":
            wait = int(rng.uniform(3, 40) / DT)
            v[i:i + wait], i, speed = 0.0, i + wait, 0.0
        elif action in ("left", "right"):
            radius = rng.uniform(7, 14)
            turned = 0.0
            while turned < radius * np.pi / 2 and i < n:
                v[i], kappa[i] = speed, (1 if action == "left" else -1) / radius
                turned, i = turned + speed * DT, i + 1
    return _smooth(v[:n], 0.6), _smooth(kappa[:n], 1.0)


def _write(folder: Path, name: str, columns, values) -> None:
    np.savetxt(folder / name, values, delimiter=",", header=",".join(columns), comments="",
               fmt="%.10g")


def _sample_times(rng, t, rate_hz, jitter):
    times = np.arange(t[0] + 0.05, t[-1] - 0.05, 1.0 / rate_hz)
    return np.sort(times + rng.uniform(-jitter, jitter, times.size) / rate_hz)


def write_city_drive(folder: Path, rng: np.random.Generator, duration_s: float,
                     gnss_hz: float, gga: bool = False) -> None:
    """One drive (see the module doc) as an open-format log in ``folder``; ``gga``: its
    receiver reports no speed, course or std."""
    folder.mkdir(parents=True, exist_ok=True)
    v, kappa = city_route(rng, duration_s)
    omega = v * kappa
    psi = rng.uniform(-np.pi, np.pi) + np.cumsum(omega) * DT
    x, y = np.cumsum(v * np.cos(psi)) * DT, np.cumsum(v * np.sin(psi)) * DT
    t = 1000.0 + np.arange(v.size) * DT

    ti = _sample_times(rng, t, 200.0, 0.05)
    specific_force = np.stack([np.interp(ti, t, np.gradient(v, DT)),
                               np.interp(ti, t, v * omega), np.full(ti.size, G)], axis=1)
    pitch, roll = np.deg2rad(rng.uniform(-3, 3)), np.deg2rad(rng.uniform(-2, 2))
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    mount = np.array([[1, 0, 0], [0, cr, sr], [0, -sr, cr]]) @ np.array(
        [[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])
    accel = specific_force @ mount.T + rng.normal(0, 0.05, 3) + rng.normal(0, 0.08, (ti.size, 3))
    gyro = rng.normal(0, 0.004, 3) + rng.normal(0, 0.003, (ti.size, 3))
    gyro[:, 2] += np.interp(ti, t, omega) * (1 + rng.normal(0, 0.01))
    _write(folder, "imu.csv", ("t", "ax", "ay", "az", "gx", "gy", "gz"),
           np.column_stack([ti, accel, gyro]))

    tc = _sample_times(rng, t, 50.0, 0.1)
    vc = np.interp(tc, t, v) * (1 + rng.normal(0, 0.01))
    kc = np.interp(tc, t, kappa)
    half_track = 0.8
    wheels = np.stack([vc * (1 - kc * half_track), vc * (1 + kc * half_track)] * 2, axis=1)
    wheels += rng.normal(0, 0.02, wheels.shape) * (vc[:, None] > 0.05)
    wheels = np.round(np.abs(wheels) / 0.01) * 0.01
    absent = np.full(tc.size, np.nan)
    _write(folder, "chassis.csv",
           ("t", "speed", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr",
            "steering_wheel_angle", "stationary", "accel_forward", "accel_lateral", "yaw_rate"),
           np.column_stack([tc, wheels.mean(axis=1), wheels,
                            15.0 * np.arctan(2.7 * kc) + rng.normal(0, 0.005, tc.size),
                            (vc < 0.05).astype(float), absent, absent, absent]))

    tg = np.arange(t[0] + 1.0, t[-1] - 0.5, 1.0 / gnss_hz)
    measured = tg - LATENCY_S
    m = tg.size
    canyon = np.zeros(m, bool)
    k = 0
    while k < m:
        if rng.random() < 0.5 / (gnss_hz * 60):
            length = int(rng.uniform(15, 60) * gnss_hz)
            canyon[k:k + length] = True
            k += length
        k += 1
    sigma = np.where(canyon, rng.uniform(4, 9), rng.uniform(0.8, 1.8))
    phi = np.exp(-1.0 / (gnss_hz * 20.0))
    error = np.zeros((m, 2))
    for k in range(1, m):
        error[k] = phi * error[k - 1] + np.sqrt(1 - phi**2) * sigma[k] * rng.normal(size=2)
    error += rng.normal(0, 0.25, (m, 2))
    jumps = rng.random(m) < np.where(canyon, 0.01, 0.0005)
    error[jumps] += rng.normal(0, 20, (int(jumps.sum()), 2))
    speed_at, heading_at = np.interp(measured, t, v), np.interp(measured, t, psi)
    doppler = rng.normal(0, 0.06, (m, 2)) * np.where(canyon, 3, 1)[:, None]
    east = speed_at * np.cos(heading_at) + doppler[:, 0]
    north = speed_at * np.sin(heading_at) + doppler[:, 1]
    speed = np.hypot(east, north)
    course = np.where(speed < 0.8, np.nan, np.arctan2(north, east))
    std_h = sigma * rng.uniform(0.4, 0.8) + 0.3
    std_v = 0.1 * np.where(canyon, 3, 1)
    std_psi = np.minimum(std_v / np.maximum(speed, 0.1), 3.0)
    if gga:  # drawn all the same, so that the drives are the same ones
        speed = course = std_h = std_v = std_psi = np.full(m, np.nan)
    _write(folder, "gnss.csv",
           ("t", "x", "y", "v", "psi", "std_x", "std_y", "std_v", "std_psi",
            "num_satellites", "dop", "solution_type"),
           np.column_stack([tg, np.interp(measured, t, x) + error[:, 0],
                            np.interp(measured, t, y) + error[:, 1], speed, course, std_h,
                            std_h, std_v, std_psi,
                            np.where(canyon, rng.integers(5, 10, m), rng.integers(12, 24, m)),
                            np.where(canyon, rng.uniform(1.8, 4.0, m), rng.uniform(0.6, 1.3, m)),
                            np.full(m, int(schema.SolutionType.SINGLE))]))
    tt = np.arange(t[0], t[-1], 0.01)
    _write(folder, "truth.csv", ("t", "x", "y", "v", "psi"),
           np.column_stack([tt, np.interp(tt, t, x), np.interp(tt, t, y), np.interp(tt, t, v),
                            np.angle(np.exp(1j * np.interp(tt, t, psi)))]))
    (folder / "meta.json").write_text(json.dumps(
        {"format": "jaxfuse-log", "version": 1, "origin": None, "gnss_latency_s": LATENCY_S}))


def canyon_steps(drive: schema.Drive) -> np.ndarray:
    """``[T]`` bool: the steps since a fix from a canyon stretch, which this script's
    receiver reports with a DOP of 1.8 to 4.0 (0.6 to 1.3 in open sky)."""
    r = schema.predictions_per_update(drive)
    dop = np.where(np.asarray(drive.gnss.available), np.asarray(drive.gnss.dop), np.nan)
    last = np.flatnonzero(np.isfinite(dop))
    held = dop[last[np.maximum(np.searchsorted(last, np.arange(dop.size), "right") - 1, 0)]]
    return np.repeat(held > 1.5, r)


def drive_errors(methods, drive: schema.Drive) -> dict:
    """Whole-drive position / speed / heading RMSE of each method, heading while stopped
    (true speed below 0.1 m/s), and position in the canyon stretches and in open sky."""
    batch = jax.tree.map(lambda a: np.asarray(a)[None], drive)
    stopped = drive.truth[:, 2] < 0.1
    canyon = canyon_steps(drive)
    rows = {}
    for name, method in methods.items():
        estimates = run_method(method, batch)
        m = metrics.compute_metrics(estimates, batch, method.has_heading)
        frames = np.asarray(metrics.frame_estimates(estimates.predicted, estimates.updated))[0]
        heading_error = np.angle(np.exp(1j * (frames[:, 3] - drive.truth[:, 3])))
        squared = np.sum((frames[:, :2] - drive.truth[:, :2]) ** 2, axis=1)
        rows[name] = {"position": m.position_rmse, "speed": m.speed_rmse,
                      "heading": m.heading_rmse,
                      "heading_stopped": float(np.sqrt(np.mean(heading_error[stopped] ** 2))),
                      "position_canyon": _rms(squared[canyon]),
                      "position_open_sky": _rms(squared[~canyon])}
    return rows


def _rms(squared: np.ndarray) -> float:
    return float(np.sqrt(np.mean(squared))) if squared.size else float("nan")


def main(argv):
    del argv
    if cli.CHECKPOINT.value:
        model, params = training.restore_params(cli.CHECKPOINT.value, set_aside=False)
    else:
        model, params = pretrained.load()
    ekf_path = Path(cli.value_or(cli.EKF_PARAMS, "workdir/default/baselines/ekf_tuned.json"))
    if not ekf_path.exists():  # also when only writing drives: each is scored as it is made
        raise FileNotFoundError(
            f"--ekf_params: no tuned EKF at {ekf_path}; the main job (train.py) fits it into "
            f"WORKDIR/baselines, or fit one with `python -m jaxfuse.baselines.fit_ekf "
            f"--config configs/default.py --out EKF.json`")
    tuned = ekf.tuned_method(ekf.load_params(ekf_path))
    capped, free = evaluate.learned_methods(model, params, tuned)
    methods = {"ours": capped, "ours_free": free, "ekf_tuned": tuned}
    rng = np.random.default_rng(cli.value_or(cli.SEED, 1))
    scratch = tempfile.TemporaryDirectory()
    out = Path(cli.value_or(cli.OUT, scratch.name))
    results = {}
    print("| drive | ours position / speed / heading (stopped) | ours, no EKF ceiling | tuned EKF |"
          "\n|---|---|---|---|")
    for d in range(cli.value_or(cli.DRIVES, 9)):
        folder = out / f"city_{d:03d}"
        write_city_drive(folder, rng, _MINUTES.value * 60.0, _GNSS_HZ.value, _GGA.value)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", schema.InputWarning)  # the derived channels
            drive = evaluate.read_drive_at_model_rate(default.get_config(), folder)
        results[folder.name] = rows = drive_errors(methods, drive)
        cells = [f"{r['position']:.3f} / {r['speed']:.3f} / {r['heading']:.4f} "
                 f"({r['heading_stopped']:.4f})" for r in rows.values()]
        print(f"| {folder.name} | {' | '.join(cells)} |", flush=True)
    mean = {name: {k: float(np.nanmean([r[name][k] for r in results.values()]))
                   for k in next(iter(results.values()))[name]}
            for name in methods}
    cells = [f"{r['position']:.3f} / {r['speed']:.3f} / {r['heading']:.4f} "
             f"({r['heading_stopped']:.4f})" for r in mean.values()]
    print(f"| mean of drives | {' | '.join(cells)} |")
    cells = [f"{r['position_canyon']:.3f} / {r['position_open_sky']:.3f}" for r in mean.values()]
    print(f"| position, canyon / open sky (mean of drives with each) | {' | '.join(cells)} |")
    common.write_json(cli.JSON.value, {**common.environment(), "drives": results, "mean": mean})
    scratch.cleanup()


if __name__ == "__main__":
    cli.run(main)
