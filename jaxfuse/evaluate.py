"""Evaluation: the paper's Table II, its figures and the update-rate ablation.

    python -m jaxfuse.evaluate --checkpoint WORKDIR/best [--config configs/default.py]
        --out DIR [--ekf_params PATH] [--agrobot DIR]
        [--comma2k19 SEGMENT_DIR | --drive LOG_DIR | --logs LOG_DIR[,LOG_DIR...]]
    python -m jaxfuse.evaluate --pretrained default --ekf_params PATH --agrobot DIR --out DIR
        [...as above]

Every method (GNSS, EKF (paper), EKF (tuned), Agrobot and the learned filter at 5, 2.5 and
1 Hz, the last two running the model trained at 5 Hz) runs on the 20 s test set and on the
long trip, each initialised from the truth one step before its first frame and seeing the
same inputs; the learned filter never sees the truth after that. The report folder gets:

* ``table.md`` and ``metrics.json``: Table II (position, speed, heading RMSE on both
  sets), then median / p95 / max position error, longitudinal and lateral RMSE and a
  per-environment breakdown for each method. ``metrics.json`` is
  ``{"test": {METHOD: {"position_rmse_m": .., "speed_rmse_mps": .., "heading_rmse_rad":
  .., "position_p95_m": .., ...}}, "trip": {...}}`` with ``null`` where a method has no
  value (Agrobot's heading);
* ``error_distribution.png``: stacked columns of the position and heading error
  distribution per method on the test set (the paper's Fig. 6);
* ``trip.png``: the trip's trajectory (truth, GNSS, EKF (tuned), ours) with zoomed panels
  on its hardest stretches (Fig. 8), and ``trip_error.png``: position error over time
  with the environments shaded.

With ``--comma2k19`` (a comma2k19 segment folder) or ``--drive`` (a log in the open format
of :mod:`jaxfuse.io.logformat`) the same methods run on that real drive instead, as one
whole drive (split ``comma2k19`` or ``drive``) and cut into 20 s windows each initialised
from the truth (``comma2k19_20s`` / ``drive_20s``). Each fix carries its latency
(``gnss.latency``: from the log's meta, or estimated by the reader), which the learned
filter and the tuned EKF compensate. The simulator-trained model runs as it is, without
fine-tuning. A ``--drive`` whose GNSS rate is not the model's is brought to the model's R
first, exactly or not at all (:func:`jaxfuse.io.segments.conform`: every k-th fix of a
faster receiver; a slower one's fixes with empty cycles between). With ``--logs`` (log
folders, comma2k19 segments or folders of them, as ``train.py --logs`` takes) every
drive is cut into 20 s windows, evaluated together as split ``logs``. A ``--drive`` without
a truth gets each method's estimates instead of errors (:func:`estimate_without_truth`:
``estimates.csv``, ``trajectories.png`` and ``table.md``), every method started from the
drive's first fix that gives a heading.

On the simulator's test split, which mixes receiver profiles, ``table.md`` and
``metrics.json`` (``test_by_receiver``) also break the errors down by profile; the profile
held out of training (``config.data.gnss.held_out``) is marked zero-shot.

All numbers come from :func:`jaxfuse.metrics.compute_metrics` (RMSE over all frames of all
segments). The model is built from the config saved with the checkpoint (an explicit
``--config`` that disagrees is refused); restoring only reads. Tuned-EKF parameters and
Agrobot weights are read from ``--ekf_params`` and ``--agrobot``, by default from
``WORKDIR/baselines`` next to the checkpoint, where the main job fitted them
(:mod:`jaxfuse.baselines.prepare`). ``--pretrained`` evaluates shipped weights
(:mod:`jaxfuse.pretrained`) instead; they come without fitted baselines, so both flags are
then required, and the simulated splits and log windows are cached in the current folder
(``data_cache``, ``log_cache``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np
from absl import flags

from jaxfuse import cli, metrics, schema
from jaxfuse import filter as jf
from jaxfuse.baselines import Method, agrobot, ekf, gnss, run_method
from jaxfuse.baselines.prepare import AGROBOT_DIR, EKF_FILE

METHOD_LABELS = {
    "gnss": "GNSS",
    "ekf_paper": "EKF (paper)",
    "ekf_tuned": "EKF (tuned)",
    "agrobot": "Agrobot",
    "ours_5hz": "Ours @ 5 Hz",
    "ours_2.5hz": "Ours @ 2.5 Hz",
    "ours_1hz": "Ours @ 1 Hz",
    "ours_free": "Ours @ 5 Hz, no EKF ceiling",
}
# Update-rate ablation: GNSS decimation factor of each learned-filter row (5 Hz data).
RATE_FACTORS = {"ours_5hz": 1, "ours_2.5hz": 2, "ours_1hz": 5}
TRIP_METHODS = ("gnss", "ekf_tuned", "ours_5hz")


def learned_method(model, params, unaided_s: float = 0.0,
                   gain_ceiling: ekf.EkfParams | None = None) -> Method:
    """The learned filter behind the baselines' interface; ``unaided_s``: how long its
    initial state has been dead-reckoned (0: the truth, see :func:`jaxfuse.filter.init_carry`);
    ``gain_ceiling``: the tuned EKF whose position gains, run from the same start, cap the
    learned filter's (:func:`jaxfuse.filter.run`), or None for FusionNet's gain alone."""

    def run(p, carry, cycles):
        ceiling = None if gain_ceiling is None else ekf.position_gains(
            gain_ceiling, carry.state, cycles)
        return jf.run(model, p, carry, cycles, gain_ceiling=ceiling)

    return Method(
        name="ours",
        params=params,
        init_carry=lambda p, state: jf.init_carry(model, state, unaided_s=unaided_s),
        run=run,
    )


def learned_methods(model, params, tuned_ekf: Method, unaided_s: float = 0.0):
    """(the learned filter capped by the tuned EKF ``tuned_ekf``'s position gains, the
    same without the cap): the rows ``ours_*`` and ``ours_free``."""
    return (learned_method(model, params, unaided_s, tuned_ekf.params),
            learned_method(model, params, unaided_s))


def baseline_methods(ekf_params_path: Path, agrobot_dir: Path):
    """The baselines; the tuned EKF compensates each fix's latency as the learned filter
    does, the paper's EKF does not."""
    return {
        "gnss": gnss.method(),
        "ekf_paper": ekf.paper_method(),
        "ekf_tuned": ekf.tuned_method(ekf.load_params(str(ekf_params_path))),
        "agrobot": agrobot.method(agrobot.load(str(agrobot_dir))),
    }


def run_all(methods: dict[str, Method], learned: tuple[Method, Method], drive: schema.Drive):
    """Every method on ``drive``: ``{key: (Estimates, the drive it ran on, method)}``;
    ``learned``: :func:`learned_methods`' pair."""
    results = {key: (run_method(m, drive), drive, m) for key, m in methods.items()}
    capped, free = learned
    for key, factor in RATE_FACTORS.items():
        decimated = schema.decimate_gnss(drive, factor)
        results[key] = (run_method(capped, decimated), decimated, capped)
    results["ours_free"] = (run_method(free, drive), drive, free)
    return results


def metrics_of(results) -> dict[str, metrics.Metrics]:
    return {
        key: metrics.compute_metrics(est, drive, method.has_heading)
        for key, (est, drive, method) in results.items()
    }


def metrics_by_group(results, groups: np.ndarray) -> dict[str, dict[str, metrics.Metrics]]:
    """``{group: {method: Metrics}}`` over the segments of each group (``groups``: one
    label per segment of the batched drive, e.g. the receiver profile)."""
    out = {}
    for group in dict.fromkeys(groups.tolist()):
        rows = np.flatnonzero(groups == group)
        pick = lambda tree, rows=rows: jax.tree.map(lambda a: np.asarray(a)[rows], tree)
        out[group] = {
            key: metrics.compute_metrics(pick(est), pick(drive), method.has_heading)
            for key, (est, drive, method) in results.items()
        }
    return out


def format_groups(by_group: dict[str, dict[str, metrics.Metrics]], title: str,
                  held_out: str | None = None) -> str:
    """Markdown: position / speed / heading RMSE per method (rows) and group (columns)."""
    groups = list(by_group)
    keys = [k for k in METHOD_LABELS if all(k in by_group[g] for g in groups)]
    named = [f"{g} (zero-shot)" if g == held_out else g for g in groups]
    lines = [f"## {title}", "", "| Method | " + " | ".join(named) + " |",
             "|---" * (1 + len(groups)) + "|"]
    for k in keys:
        cells = []
        for g in groups:
            m = by_group[g][k]
            cells.append(f"{_cell(m.position_rmse, 3)} / {_cell(m.speed_rmse, 3)} / "
                         f"{_cell(m.heading_rmse, 3)}")
        lines.append(f"| {METHOD_LABELS[k]} | " + " | ".join(cells) + " |")
    lines += ["", "Each cell: position (m) / speed (m/s) / heading (rad) RMSE."]
    return "\n".join(lines) + "\n"


def metrics_dict(m: metrics.Metrics) -> dict:
    """The JSON form of :class:`jaxfuse.metrics.Metrics`, with units in the keys."""
    out = {
        "position_rmse_m": m.position_rmse,
        "speed_rmse_mps": m.speed_rmse,
        "heading_rmse_rad": m.heading_rmse,
        "position_median_m": m.position_median,
        "position_p95_m": m.position_p95,
        "position_max_m": m.position_max,
        "longitudinal_rmse_m": m.longitudinal_rmse,
        "lateral_rmse_m": m.lateral_rmse,
        "frames": m.num_frames,
    }
    if m.per_environment:
        out["per_environment"] = {env: metrics_dict(e) for env, e in m.per_environment.items()}
    return out


def _cell(value: float | None, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def format_report(all_metrics: dict[str, dict[str, metrics.Metrics]]) -> str:
    """Markdown: Table II over the data sets side by side, then details per data set."""
    sets = list(all_metrics)
    keys = [k for k in METHOD_LABELS if all(k in all_metrics[s] for s in sets)]
    header = "| Method | " + " | ".join(
        f"{s} position (m) | {s} speed (m/s) | {s} heading (rad)" for s in sets
    ) + " |"
    lines = ["## Table II: RMSE", "", header, "|---" * (1 + 3 * len(sets)) + "|"]
    for k in keys:
        cells = []
        for s in sets:
            m = all_metrics[s][k]
            cells += [_cell(m.position_rmse), _cell(m.speed_rmse), _cell(m.heading_rmse)]
        lines.append(f"| {METHOD_LABELS[k]} | " + " | ".join(cells) + " |")
    for s in sets:
        lines += ["", f"## {s}: position error statistics (m)", "",
                  "| Method | median | p95 | max | longitudinal RMSE | lateral RMSE |",
                  "|---|---|---|---|---|---|"]
        for k in keys:
            m = all_metrics[s][k]
            lines.append(f"| {METHOD_LABELS[k]} | " + " | ".join(_cell(v, 3) for v in (
                m.position_median, m.position_p95, m.position_max, m.longitudinal_rmse,
                m.lateral_rmse)) + " |")
        environments = list(all_metrics[s][keys[0]].per_environment)
        lines += ["", f"## {s}: position RMSE per environment (m)", "",
                  "| Method | " + " | ".join(environments) + " |",
                  "|---" * (1 + len(environments)) + "|"]
        for k in keys:
            per = all_metrics[s][k].per_environment
            lines.append(f"| {METHOD_LABELS[k]} | " + " | ".join(
                _cell(per[e].position_rmse if e in per else None, 3) for e in environments
            ) + " |")
    return "\n".join(lines) + "\n"


def evaluate(model, params, ekf_params_path: Path, agrobot_dir: Path,
             datasets_: dict[str, schema.Drive]):
    """Run every method on each named drive; returns (metrics, raw results)."""
    methods = baseline_methods(ekf_params_path, agrobot_dir)
    learned = learned_methods(model, params, methods["ekf_tuned"])
    all_metrics, all_results = {}, {}
    for name, drive in datasets_.items():
        results = run_all(methods, learned, drive)
        all_results[name] = results
        all_metrics[name] = metrics_of(results)
    return all_metrics, all_results


def write_report(all_metrics, all_results, out_dir: Path, trip_name: str | None = "trip",
                 by_receiver: dict | None = None, held_out: str | None = None,
                 preface: str = ""):
    """table.md, metrics.json and the figures into ``out_dir``; returns the table.

    ``by_receiver`` (``{profile: {method: Metrics}}`` on the test split) adds a table and
    ``metrics.json``'s ``test_by_receiver``; ``held_out`` names the zero-shot profile;
    ``preface`` is a paragraph put before the tables."""
    from jaxfuse import plots  # matplotlib only when writing a report

    out_dir.mkdir(parents=True, exist_ok=True)
    table = preface + format_report(all_metrics)
    as_json = {s: {k: metrics_dict(m) for k, m in ms.items()} for s, ms in all_metrics.items()}
    if by_receiver:
        table += "\n" + format_groups(
            by_receiver, "test: RMSE per receiver profile", held_out)
        as_json["test_by_receiver"] = {
            g: {k: metrics_dict(m) for k, m in ms.items()} for g, ms in by_receiver.items()}
        as_json["held_out_receiver"] = held_out
    (out_dir / "table.md").write_text(table)
    (out_dir / "metrics.json").write_text(json.dumps(as_json, indent=1))
    first = next(iter(all_results))
    first_results = all_results[first]
    plots.error_distribution(
        {k: r[:2] for k, r in first_results.items()}, METHOD_LABELS,
        out_dir / "error_distribution.png",
        no_heading=tuple(k for k, (_, _, method) in first_results.items()
                         if not method.has_heading),
    )
    if trip_name in all_results:
        results = {k: all_results[trip_name][k][:2] for k in TRIP_METHODS}
        plots.trip(results, METHOD_LABELS, out_dir / "trip.png", title=trip_name)
        plots.error_over_time(results, METHOD_LABELS, out_dir / "trip_error.png",
                              title=trip_name)
    return table


def evaluate_and_report(config, model, params, out_dir: Path, cache_dir: Path,
                        ekf_params_path: Path, agrobot_dir: Path,
                        logs: schema.Drive | None = None):
    """The simulator's test set and trip: Table II, the per-receiver table, metrics.json
    and the figures. The baselines are read from ``ekf_params_path`` and ``agrobot_dir``
    (fitted by :func:`jaxfuse.baselines.prepare.prepare_baselines`). ``logs`` (held-out
    recorded drives cut into segments, :func:`jaxfuse.training_data.test_windows`) is
    evaluated beside them as split ``logs``."""
    from jaxfuse.sim import datasets

    start = time.perf_counter()
    data = {split: datasets.load_or_generate(config.data, split, str(cache_dir))
            for split in ("test", "trip")}
    if logs is not None:
        data["logs"] = logs
    all_metrics, all_results = evaluate(model, params, ekf_params_path, agrobot_dir, data)
    by_receiver = metrics_by_group(all_results["test"],
                                   datasets.segment_receivers(config.data, "test"))
    table = write_report(all_metrics, all_results, Path(out_dir), by_receiver=by_receiver,
                         held_out=config.data.gnss.held_out)
    print(table)
    print(f"Report written to {out_dir} in {time.perf_counter() - start:.0f} s.")
    return all_metrics


WINDOW_S = 20.0


def evaluate_real_drive(config, model, params, drive: schema.Drive, name: str, out_dir: Path,
                        ekf_params_path: Path, agrobot_dir: Path):
    """A real drive (no batch axis), whole and in 20 s windows: the report of
    :func:`evaluate_and_report` under the split names ``name`` and ``name + "_20s"``."""
    start = time.perf_counter()
    drive = schema.from_first_truth(drive)
    drive = schema.trim_epochs(drive, int(np.lcm.reduce(list(RATE_FACTORS.values()))))
    whole = jax.tree.map(lambda a: np.asarray(a)[None], drive)
    dt = float(np.median(drive.frames.dt))
    window = round(WINDOW_S / dt)
    r = schema.predictions_per_update(drive)
    windows = schema.split_windows(drive, window - window % r)
    # A window that would start inside a truth gap has no start to give the filters.
    started = np.isfinite(windows.initial_state).all(axis=-1)
    data = {name: whole, f"{name}_20s": jax.tree.map(lambda a: a[started], windows)}
    all_metrics, all_results = evaluate(model, params, ekf_params_path, agrobot_dir, data)
    table = write_report(all_metrics, all_results, Path(out_dir), trip_name=name,
                         preface=cycle_note(drive))
    print(table)
    print(f"Report written to {out_dir} in {time.perf_counter() - start:.0f} s.")
    return all_metrics


def estimate_without_truth(config, model, params, drive: schema.Drive, t_initial: float,
                           out_dir: Path, ekf_params_path: Path, agrobot_dir: Path,
                           position_offset: tuple[float, float] = (0.0, 0.0)) -> Path:
    """A drive with no truth (no batch axis): every method from the drive's first fix that
    gives a heading (:func:`jaxfuse.schema.start_from_fixes`), each told that its start
    is a fix's as training's perturbed starts are (``config.augment``: the learned filter
    dead-reckoned for ``perturbed_start_age_s``, the EKFs with the initial std
    ``initial_error_std``). Writes ``estimates.csv`` (each method's updated state at each
    epoch, on the log's clock and in its frame: ``position_offset``, the reader's
    :attr:`jaxfuse.io.logformat.LogInfo.position_offset`, added back), ``trajectories.png``
    and ``table.md`` (which says why there are no errors); returns the CSV's path."""
    from jaxfuse import plots  # matplotlib only when writing a report

    r = schema.predictions_per_update(drive)
    epoch_times = t_initial + np.cumsum(np.asarray(drive.frames.dt, np.float64))[r - 1 :: r]
    drive, first = schema.start_from_fixes(drive)
    drive = schema.trim_epochs(drive, int(np.lcm.reduce(list(RATE_FACTORS.values()))))
    epoch_times = epoch_times[first + 1 :][: drive.gnss.available.shape[0]]
    log_std = np.log(np.asarray(config.augment.initial_error_std, np.float32))
    methods = {key: m._replace(params=m.params._replace(log_initial_std=log_std))
               if key.startswith("ekf") else m
               for key, m in baseline_methods(ekf_params_path, agrobot_dir).items()}
    learned = learned_methods(model, params, methods["ekf_tuned"],
                              config.augment.perturbed_start_age_s)
    results = run_all(methods, learned, jax.tree.map(lambda a: np.asarray(a)[None], drive))
    out_dir.mkdir(parents=True, exist_ok=True)
    columns, header = [epoch_times], ["t"]
    for key, (est, _, method) in results.items():
        # At every epoch of the drive's own R, also for the rows run on fewer fixes.
        state = metrics.frame_estimates(est.predicted, est.updated)[0][r - 1 :: r]
        if not method.has_heading:
            state[:, 3] = np.nan
        state = state.astype(np.float64)
        state[:, :2] += position_offset
        columns += list(state.T)
        header += [f"{key}_{name}" for name in ("x", "y", "v", "psi")]
    csv = out_dir / "estimates.csv"
    np.savetxt(csv, np.column_stack(columns), delimiter=",", header=",".join(header),
               comments="", fmt="%.6f")
    x, y, v, psi = np.asarray(drive.initial_state, np.float64)
    x, y = x + position_offset[0], y + position_offset[1]
    table = (
        f"{cycle_note(drive)}The log has no truth, so no error is computed. Every method "
        f"starts at t = {epoch_times[0] - float(np.sum(drive.frames.dt[:r])):.3f} s, at the "
        f"fix of epoch {first} (x {x:.2f} m, y {y:.2f} m, v {v:.2f} m/s, psi {psi:.4f} rad), "
        f"told that the start is a fix's: the learned filter as "
        f"{config.augment.perturbed_start_age_s:g} s of dead reckoning, the EKFs with an "
        f"initial std of {', '.join(f'{s:g}' for s in config.augment.initial_error_std)} "
        f"(m, m, m/s, rad). Each method's state after each epoch's update is in "
        f"{csv.name} (columns METHOD_x, _y, _v, _psi; t on the log's clock, s; Agrobot "
        f"estimates no heading).\n")
    (out_dir / "table.md").write_text(table)
    plots.trajectories({k: results[k][:2] for k in TRIP_METHODS}, METHOD_LABELS,
                       out_dir / "trajectories.png", "drive without truth: trajectories")
    print(table)
    return csv


def cycle_note(drive: schema.Drive) -> str:
    """What the rows' rates mean on ``drive`` (no batch axis): "@ 5 Hz" is the model's
    every cycle, and a drive read from another receiver rate has cycles of its own
    (:func:`read_drive_at_model_rate`)."""
    r = schema.predictions_per_update(drive)
    cycle_s = schema.median_cycle_s(drive)
    fix_hz = np.sum(drive.gnss.available) / max(float(np.sum(drive.frames.dt)), 1e-9)
    rows = ", ".join(f"{METHOD_LABELS[k]} every {f * cycle_s:.3g} s"
                     for k, f in RATE_FACTORS.items())
    return (f"Drive: cycles of {cycle_s:.4g} s (R = {r} steps), {fix_hz:.3g} fixes per "
            f"second available. The learned filter's rows, named for 0.2 s cycles, take "
            f"a fix every {', '.join(map(str, RATE_FACTORS.values()))} cycles: here "
            f"{rows}.\n\n")


def evaluate_logs(model, params, segments: schema.Drive, out_dir: Path,
                  ekf_params_path: Path, agrobot_dir: Path):
    """Held-out recorded drives cut into 20 s windows
    (:func:`jaxfuse.training_data.test_windows`): Table II's split ``logs`` alone."""
    start = time.perf_counter()
    all_metrics, all_results = evaluate(model, params, ekf_params_path, agrobot_dir,
                                        {"logs": segments})
    table = write_report(all_metrics, all_results, Path(out_dir), trip_name=None)
    print(table)
    print(f"Report written to {out_dir} in {time.perf_counter() - start:.0f} s.")
    return all_metrics


def _workdir_of(checkpoint: Path) -> Path:
    return checkpoint.parent if checkpoint.name in ("best", "checkpoints") else checkpoint


def read_log_at_model_rate(config, path):
    """An open-format log (:func:`jaxfuse.io.read_log`) brought to the model's R as
    training on logs reads it (:func:`jaxfuse.io.segments.conform`): a 10 Hz receiver's
    every other fix, a 1 Hz one's fixes with four empty cycles between, a 4 Hz one's fixes
    each ending a cycle of R steps; with the reader's
    :class:`jaxfuse.io.logformat.LogInfo` (the initial state's time on the log's clock,
    the offset taken off its positions)."""
    from jaxfuse import io, training_data
    from jaxfuse.io import segments

    rate_hz, r = training_data.rates(config)
    log = io.read_log(path, (r, r / rate_hz))
    return segments.conform(log.drive, str(path), rate_hz, r), log.info


def read_drive_at_model_rate(config, path) -> schema.Drive:
    """:func:`read_log_at_model_rate`'s drive."""
    return read_log_at_model_rate(config, path)[0]


_COMMA2K19 = flags.DEFINE_string("comma2k19", None, "a comma2k19 segment folder to evaluate on")
_DRIVE = flags.DEFINE_string("drive", None, "a log folder in the open format to evaluate on")
cli.uses(cli.CONFIG, cli.CHECKPOINT, cli.PRETRAINED, cli.OUT, cli.EKF_PARAMS, cli.AGROBOT,
         cli.LOGS, cli.FEATURE_DTYPE)


def _model_of(config):
    """(model, params, workdir) of ``--checkpoint`` or ``--pretrained``; the model is built
    from the config the weights were trained with, and an explicit ``--config`` must
    agree with it."""
    from absl import app

    from jaxfuse import pretrained, training

    if (cli.CHECKPOINT.value is None) == (cli.PRETRAINED.value is None):
        raise app.UsageError("--checkpoint or --pretrained: give exactly one")
    if cli.CHECKPOINT.value is not None:
        checkpoint = Path(cli.CHECKPOINT.value).absolute()
        model, params = training.restore_params(checkpoint, cli.CONFIG.value, set_aside=False)
        return model, params, _workdir_of(checkpoint)
    if cli.EKF_PARAMS.value is None or cli.AGROBOT.value is None:
        raise app.UsageError("--pretrained: shipped weights come without fitted baselines; "
                             "pass --ekf_params and --agrobot (a main job's WORKDIR/baselines)")
    name = cli.PRETRAINED.value
    if cli.CONFIG.value is not None:
        differing = training.config_differences(pretrained.model_config(name).to_dict(),
                                                config.model.to_dict())
        if differing:
            raise ValueError(f"--pretrained {name}: trained with another model config; "
                             f"differing: {', '.join(differing)}")
    model, params = pretrained.load(name)
    return model, params, Path(".")


def main(argv):
    """Evaluate ``--checkpoint`` (or ``--pretrained``) into ``--out`` (see the module doc)."""
    del argv
    from configs import default
    from jaxfuse import training

    cli.require(cli.OUT)
    config = cli.config_or("default")
    training.check_config(config, default.get_config())
    model, params, workdir = _model_of(config)
    model = model.clone(feature_dtype=cli.value_or(cli.FEATURE_DTYPE, model.feature_dtype))
    baselines_dir = workdir / "baselines"
    ekf_path = Path(cli.value_or(cli.EKF_PARAMS, baselines_dir / EKF_FILE))
    agrobot_dir = Path(cli.value_or(cli.AGROBOT, baselines_dir / AGROBOT_DIR))
    for path in (ekf_path, agrobot_dir):
        if not path.exists():
            raise FileNotFoundError(
                f"{path}: no fitted baseline; the main job (train.py) fits them into "
                f"WORKDIR/baselines, or pass --ekf_params and --agrobot")
    out = Path(cli.OUT.value)
    if cli.LOGS.value:
        from jaxfuse import training_data  # the log readers, only when logs are asked for

        config.logs.test = tuple(cli.LOGS.value)
        segments, _ = training_data.test_windows(config, workdir / "log_cache")
        evaluate_logs(model, params, segments, out, ekf_path, agrobot_dir)
        return
    if _COMMA2K19.value or _DRIVE.value:
        from jaxfuse import io  # the readers, only when a real log is asked for

        if _COMMA2K19.value:
            drive, name = io.read_comma2k19_segment(_COMMA2K19.value, gnss_rate=5.0).drive, (
                "comma2k19")
        else:
            drive, info = read_log_at_model_rate(config, _DRIVE.value)
            name = "drive"
            if not np.isfinite(drive.truth).any():
                estimate_without_truth(config, model, params, drive, info.t_initial, out,
                                       ekf_path, agrobot_dir, info.position_offset)
                return
        evaluate_real_drive(config, model, params, drive, name, out, ekf_path, agrobot_dir)
        return
    evaluate_and_report(config, model, params, out, workdir / "data_cache", ekf_path,
                        agrobot_dir)


if __name__ == "__main__":
    cli.run(main)
