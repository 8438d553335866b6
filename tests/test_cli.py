"""The commands' one style (:mod:`jaxfuse.cli`): every command imports in one process, a
``main`` runs in-process after parsing flags, and ``--help`` works from any directory."""

import importlib
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from absl import app, flags

from jaxfuse import cli

REPO = Path(__file__).resolve().parents[1]
COMMANDS = ("train", "jaxfuse.evaluate", "jaxfuse.simulate", "jaxfuse.baselines.fit_ekf",
            "jaxfuse.baselines.agrobot", "jaxfuse.baselines.table")
BENCHMARKS = ("long_drive", "simulate_speed", "latency", "throughput", "log_training",
              "fault_oracle", "ekf_known_start", "city_drives", "cold_starts")
TORCH = importlib.util.find_spec("torch") is not None


@pytest.fixture
def parse():
    """``parse(*args)`` parses a command line into absl's global FLAGS; every flag is reset
    before and after, so no test sees another's."""

    def parse_(*args):
        flags.FLAGS.unparse_flags()
        flags.FLAGS(["prog", *args])

    yield parse_
    flags.FLAGS.unparse_flags()


def test_every_command_imports_in_one_process_with_one_spelling_per_flag():
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        torch_cli = ("torch_reference.__main__",) if TORCH else ()
        for name in (*COMMANDS, *BENCHMARKS, *torch_cli):
            importlib.import_module(name)  # a DuplicateFlagError would raise here
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    names = set(flags.FLAGS)
    assert {"summary_json", "comma2k19", "gate_softness", "max_windows", "hours",
            "evaluate", "ekf_params", "logs"} <= names
    assert not [n for n in names if "-" in n]


def test_shared_defaults_resolve_in_main(parse):
    parse()
    assert cli.CONFIG.value is None and cli.config_or("tiny").train.batch_size == 4
    assert cli.value_or(cli.SEGMENTS, 400) == 400 and cli.config_args() == []
    parse(f"--config={REPO / 'configs' / 'tiny.py'}", "--segments=3", "--logs=a,b")
    assert cli.config_or("paper").train.batch_size == 4
    assert cli.value_or(cli.SEGMENTS, 400) == 3 and cli.LOGS.value == ["a", "b"]
    assert cli.config_args() == [f"--config={REPO / 'configs' / 'tiny.py'}"]


def test_a_missing_required_flag_is_a_usage_error(parse):
    from jaxfuse import simulate

    parse()
    with pytest.raises(app.UsageError, match="--split"):
        simulate.main([])


def test_evaluate_takes_a_checkpoint_or_shipped_weights_with_their_baselines(parse, tmp_path):
    from jaxfuse import evaluate

    parse(f"--out={tmp_path}")
    with pytest.raises(app.UsageError, match="--checkpoint or --pretrained"):
        evaluate.main([])
    parse(f"--out={tmp_path}", "--pretrained=default", f"--checkpoint={tmp_path}")
    with pytest.raises(app.UsageError, match="--checkpoint or --pretrained"):
        evaluate.main([])
    parse(f"--out={tmp_path}", "--pretrained=default", f"--ekf_params={tmp_path / 'e.json'}")
    with pytest.raises(app.UsageError, match=r"--pretrained: .*--ekf_params and --agrobot"):
        evaluate.main([])
    parse(f"--out={tmp_path}", "--pretrained=default", f"--ekf_params={tmp_path / 'e.json'}",
          f"--agrobot={tmp_path}", f"--config={REPO / 'configs' / 'tiny.py'}")
    with pytest.raises(ValueError, match="--pretrained default: trained with another model"):
        evaluate.main([])


def test_city_drives_names_a_missing_ekf_before_writing_any_drive(parse, tmp_path):
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        city_drives = importlib.import_module("city_drives")
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    parse(f"--out={tmp_path / 'drives'}", f"--ekf_params={tmp_path / 'none.json'}")
    with pytest.raises(FileNotFoundError, match=r"--ekf_params: no tuned EKF at .*none\.json"):
        city_drives.main([])
    assert not (tmp_path / "drives").exists()


def test_simulate_main_in_process_writes_summary_and_plot(parse, tmp_path, capsys):
    from jaxfuse import simulate

    cfg_file = tmp_path / "cfg.py"
    cfg_file.write_text(
        "import ml_collections\n"
        "from jaxfuse.sim.config import get_data_config\n"
        "def get_config():\n"
        "    c = ml_collections.ConfigDict()\n"
        "    c.data = get_data_config('tiny')\n"
        "    return c\n"
    )
    out_json, png = tmp_path / "s.json", tmp_path / "d.png"
    parse(f"--config={cfg_file}", "--split=test", f"--summary_json={out_json}",
          f"--plot={png}", f"--out={tmp_path / 'cache'}")
    simulate.main([])
    result = json.loads(out_json.read_text())
    assert result["segments"] == 4 and result["hours"] > 0 and result["km"] > 0
    keys = ("position_rmse_m", "position_p95_m", "reported_std_median_m", "share_of_time")
    envs = result["environments"]
    assert set(envs) >= {"open_sky", "urban_canyon", "dense_canopy", "tunnel", "overpass"}
    assert all(set(keys) <= set(stats) for stats in envs.values())
    assert sum(s["share_of_time"] for s in envs.values()) == pytest.approx(1.0)
    assert any(s["position_rmse_m"] for s in envs.values())
    assert png.read_bytes()[:4] == b"\x89PNG" and (tmp_path / "cache" / "test.npz").exists()
    assert "urban_canyon" in capsys.readouterr().out


@pytest.mark.parametrize("module, flag", [("jaxfuse.evaluate", "--checkpoint"),
                                          ("jaxfuse.simulate", "--summary_json")])
def test_help_exits_zero_from_an_empty_directory(tmp_path, module, flag):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert flag in out.stdout and "--config" in out.stdout  # shared flags listed too


GLIBC_LINUX = sys.platform == "linux" and __import__("platform").libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC_LINUX, reason="huge pages are asked of glibc on Linux only")
@pytest.mark.parametrize("tunables, opt_out, expected, execs", [
    (None, None, "glibc.malloc.hugetlb=1", 1),
    ("glibc.malloc.arena_max=2", None, "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1", 1),
    ("glibc.malloc.hugetlb=0", None, "glibc.malloc.hugetlb=0", 0),  # the caller's choice
    (None, "0", None, 0),
])
def test_with_huge_pages_execs_once_with_the_tunable(tmp_path, tunables, opt_out, expected,
                                                     execs):
    script = tmp_path / "probe.py"
    script.write_text(
        "import os, sys\n"
        "from jaxfuse import cli\n"
        "print('start', os.getpid(), flush=True)\n"
        "cli.with_huge_pages()\n"
        "print('end', os.getpid(), os.environ.get('GLIBC_TUNABLES'), sys.argv[1:])\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", cli.HUGE_PAGES_OPT_OUT)}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    if tunables is not None:
        env["GLIBC_TUNABLES"] = tunables
    if opt_out is not None:
        env[cli.HUGE_PAGES_OPT_OUT] = opt_out
    out = subprocess.run([sys.executable, str(script), "--x=1", "y"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    starts = [line.split()[1] for line in lines if line.startswith("start")]
    assert len(starts) == 1 + execs and len(set(starts)) == 1  # exec keeps the process id
    assert lines[-1] == f"end {starts[0]} {expected} ['--x=1', 'y']"


@pytest.mark.skipif(not GLIBC_LINUX, reason="huge pages are asked of glibc on Linux only")
def test_with_huge_pages_leaves_a_program_read_from_stdin_alone():
    probe = ("import os\nfrom jaxfuse import cli\nprint('start', flush=True)\n"
             "cli.with_huge_pages()\nprint('end', os.environ.get('GLIBC_TUNABLES'))\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", cli.HUGE_PAGES_OPT_OUT)}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    out = subprocess.run([sys.executable, "-"], input=probe, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines() == ["start", "end None"]
