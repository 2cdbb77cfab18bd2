"""A corpus of bad inputs: every one ends with exit 2 and one ``error:`` line, never a traceback,
and nothing is written into the archive it names."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from twomass.cli.main import main

from .conftest import SMALL_TOML, run_twomass, tree_digest

# ---------------------------------------------------------------------------- configuration files
# (name, TOML text): each must be refused by `twomass --config FILE ...` before anything runs
BAD_CONFIGS: list[tuple[str, str]] = [
    ("unknown key", "[plant]\nspring = 200.0\n"),
    ("unknown table", "[plantt]\nk = 200.0\n"),
    ("string for a float", '[plant]\nk = "200"\n'),
    ("bool for a float", "[plant]\nk = true\n"),
    ("array for a float", "[plant]\nk = [200.0]\n"),
    ("table for a float", "[plant.k]\nv = 1\n"),
    ("negative spring", "[plant]\nk = -200.0\n"),
    ("zero spring", "[plant]\nk = 0.0\n"),
    ("nan spring", "[plant]\nk = nan\n"),
    ("inf spring", "[plant]\nk = inf\n"),
    ("negative mass", "[plant]\nm = -0.6\n"),
    ("tiny mass", "[plant]\nm = 1e-9\n"),
    ("huge mass", "[plant]\nM = 1e9\n"),
    ("tiny twin mass", "[sim.plant]\nm = 1e-6\n"),
    ("huge twin spring", "[sim.plant]\nk = 1e12\n"),
    ("spring under-resolved by Ts", "[plant]\nk = 1e7\nm = 0.001\n"),
    ("zero gravity", "[plant]\ng = 0.0\n"),
    ("negative damping", "[plant]\neta = -1.0\n"),
    ("zero u_ss polynomial", "[actuator]\nu_ss_coeffs = [0.0, 0.0, 0.0]\n"),
    ("u_ss negative in the stroke", "[actuator]\nu_ss_coeffs = [1.0, -1000.0, 0.0]\n"),
    ("twin u_ss zero", "[sim]\nu_ss_coeffs = [0.0, 0.0, 0.0]\n"),
    ("u_ss too short", "[actuator]\nu_ss_coeffs = [4.2, 0.0]\n"),
    ("u_ss strings", '[actuator]\nu_ss_coeffs = ["a", "b", "c"]\n'),
    ("zero k_m", "[actuator]\nk_m = 0.0\n"),
    ("zero Ts", "[rig]\nTs_s = 0.0\n"),
    ("negative Ts", "[rig]\nTs_s = -2e-4\n"),
    ("Ts too long", "[rig]\nTs_s = 1.0\n"),
    ("nan Ts", "[rig]\nTs_s = nan\n"),
    ("empty delay list", "[protocol]\ndelay_factors = []\n"),
    ("negative delay", "[protocol]\ndelay_factors = [-1.0]\n"),
    ("delay longer than the run", "[protocol]\ndelay_factors = [1000.0]\n"),
    ("zero repetitions", "[protocol]\nrepetitions = 0\n"),
    ("too many repetitions", "[protocol]\nrepetitions = 100000\n"),
    ("float repetitions", "[protocol]\nrepetitions = 2.5\n"),
    ("negative seed", "[protocol]\nseed = -1\n"),
    ("zero horizon", "[protocol.tracking]\nhorizon_s = 0.0\n"),
    ("run too long", "[protocol.tracking]\nhorizon_s = 1e9\n"),
    ("reference outside the stroke", "[protocol.tracking]\nr1_m = 1.0\n"),
    ("negative noise", "[sim]\nsensor_noise_std_m = -1e-6\n"),
    ("negative friction", "[sim]\nstatic_friction_N = -1.0\n"),
    ("zero stick velocity", "[sim]\nstick_velocity_m_s = 0.0\n"),
    ("sim.plant unknown key", "[sim.plant]\nspring = 1.0\n"),
    ("sim.plant not a table", "[sim]\nplant = 3\n"),
    ("pade order too high", "[design.hinf]\npade_order = 1000\n"),
    ("oustaloup order too high", "[design.fo]\noustaloup_N = 1000\n"),
    ("zero heartbeat", "[link]\nheartbeat_s = 0.0\n"),
    ("ku grid of two entries", "[identify]\nku_grid_mm = [2.0, 18.0]\n"),
    ("fit std above one", "[identify]\nfit_max_rel_std = 2.0\n"),
    # round 2 (issue 21): values that validated one by one and broke a run later
    ("huge k_m", "[actuator]\nk_m = 1e308\n"),
    ("tiny k_m", "[actuator]\nk_m = 1e-6\n"),
    ("huge twin k_m", "[sim]\nk_m = 1e6\n"),
    ("zero damping", "[plant]\neta = 0\n"),
    ("zero twin damping", "[sim.plant]\neta = 0.0\n"),
    ("huge damping", "[plant]\neta = 1e12\n"),
    ("zero spring damping", "[plant]\nzeta = 0.0\n"),
    ("huge EMF constant", "[plant]\nPsi = 1e9\n"),
    ("tiny resistance", "[plant]\nR = 1e-9\n"),
    ("huge gravity", "[plant]\ng = 1e5\n"),
    ("transition longer than the run", "[protocol.tracking]\ntransition_s = 100\n"),
    ("transition longer than the horizon", "[protocol.tracking]\ntransition_s = 5.0\nhorizon_s = 4.0\n"),
    ("negative start", "[protocol.tracking]\nstart_s = -1.0\n"),
    ("band above Nyquist", "[protocol.disturbance]\nband_high_rad_s = 1e5\n"),
    ("band inverted", "[protocol.disturbance]\nband_low_rad_s = 30.0\n"),
    ("disturbance larger than the input range", "[protocol.disturbance]\namplitude_V = 50.0\n"),
    ("initial active mass outside the stroke", "[protocol.disturbance]\nx0 = [0.5, 0.0, 0.01, 0.0]\n"),
    ("initial state of three entries", "[protocol.disturbance]\nx0 = [0.01, 0.0, 0.01]\n"),
    ("huge sensor noise", "[sim]\nsensor_noise_std_m = 1.0\n"),
    ("huge stiction", "[sim]\nstatic_friction_N = 1e6\n"),
    ("sliding friction above stiction", "[sim]\nstatic_friction_N = 0.2\ncoulomb_friction_N = 0.5\n"),
    ("huge stick velocity", "[sim]\nstick_velocity_m_s = 100.0\n"),
    ("u_ss above u_max in the stroke", "[actuator]\nu_ss_coeffs = [4.3, 0.0, 20000.0]\n"),
    ("twin u_ss above u_max", "[sim]\nu_ss_coeffs = [12.0, 0.0, 0.0]\n"),
    ("u_max of a power line", "[rig]\nu_max_V = 1e6\n"),
    ("stroke of a kilometre", "[rig]\nx1_max_m = 1000.0\n"),
    ("inverted input range", "[rig]\nu_min_V = 10.0\nu_max_V = 0.0\n"),
    ("jitter as large as the input range", "[rig]\njitter_amplitude_V = 10.0\n"),
    ("safe output outside the input range", "[rig]\nsafe_output_V = -5.0\n"),
    ("inverted watchdog", "[rig]\ny_min_m = 0.03\ny_max_m = 0.0\n"),
    ("crossover out of band", "[design.fo]\ncrossover_rad_s = 1e6\n"),
    ("crossover a word", '[design.fo]\ncrossover_rad_s = "fast"\n'),
    ("gain and crossover both", "[design.fo]\nkpil_gain = 213.0\ncrossover_rad_s = 1.49\n"),
    ("phase margin above 90", "[design]\nmin_phase_margin_deg = 120.0\n"),
    ("gain margin below 1", "[design]\nmin_gain_margin = 0.5\n"),
    ("zero W1 gain", "[design.hinf]\nw1_gain = 0.0\n"),
    ("zero noise weight", "[design.hinf]\nmeasurement_noise_weight = 0.0\n"),
    ("Oustaloup band inverted", "[design.fo]\noustaloup_low_rad_s = 100.0\n"),
    ("negative loop delay", "[identify]\nloop_delay_factor = -1.0\n"),
    ("zero reply timeout", "[link]\nreply_timeout_s = 0.0\n"),
    ("malformed TOML", "[plant\nk = 1\n"),
    ("duplicate key", "[plant]\nk = 1.0\nk = 2.0\n"),
    ("bare text", "this is not toml\n"),
    ("deep nesting", "a = " + "[" * 5000 + "]" * 5000 + "\n"),
]


@pytest.fixture
def archive_dir(tmp_path: Path) -> Path:
    """An archive with one small run in it, whose files must not change."""
    from twomass.archive import open_archive

    a = open_archive(tmp_path / "arch", create=True)
    import numpy as np

    with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 1, "Ts_s": 2e-4}) as w:
        w.append({"k": np.arange(20), "t_s": np.arange(20) * 2e-4})
    return a.root


def _refused(capsys: pytest.CaptureFixture[str], args: list[str]) -> str:
    """Run the CLI in this process; it must exit 2 with exactly one line on stderr, starting ``error:``."""
    code = main([str(a) for a in args])
    _out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (args, code, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, err)
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


@pytest.mark.parametrize(("name", "text"), BAD_CONFIGS, ids=[n for n, _ in BAD_CONFIGS])
def test_bad_config_file(tmp_path, capsys, archive_dir, name, text):
    before = tree_digest(archive_dir)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    _refused(capsys, ["--config", p, "run", "tracking", "--archive", archive_dir])
    assert tree_digest(archive_dir) == before


def _special_files(tmp_path: Path) -> list[tuple[str, Path]]:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    big = tmp_path / "big.toml"
    big.write_text("# padding\n" * 200_000)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00k = 1\n")
    unreadable = tmp_path / "unreadable.toml"
    unreadable.write_text("[plant]\n")
    unreadable.chmod(0)
    return [("fifo", fifo), ("/dev/zero", Path("/dev/zero")), ("larger than 1 MB", big), ("not UTF-8", binary),
            ("a directory", tmp_path), ("missing", tmp_path / "missing.toml"), ("unreadable", unreadable),
            ("a name too long", tmp_path / ("x" * 300 + ".toml"))]


def test_bad_config_paths(tmp_path, capsys):
    """Special files are refused without reading them: a FIFO would block, /dev/zero never ends."""
    for _name, path in _special_files(tmp_path):
        if _name == "unreadable" and os.geteuid() == 0:
            continue  # root reads any file
        _refused(capsys, ["--config", path, "design"])


# ---------------------------------------------------------------------------- command lines
def _bad_args(tmp: Path, arch: Path) -> list[list[object]]:
    toml = tmp / "ok.toml"
    toml.write_text("[protocol.tracking]\nhorizon_s = 2.0\n")
    afile = tmp / "a-file"
    afile.write_text("x")
    return [
        ["no-such-command"],
        ["run"],
        ["run", "walking"],
        ["run", "tracking", "--controller", "pid"],
        ["run", "tracking", "--controller", ""],
        ["run", "tracking", "--delay", "abc"],
        ["run", "tracking", "--delay", "-1"],
        ["run", "tracking", "--delay", "nan"],
        ["run", "tracking", "--delay", "inf"],
        ["run", "tracking", "--delay", "0"],
        ["run", "tracking", "--delay", "500"],
        ["run", "tracking", "--delay", ","],
        ["run", "tracking", "--reps", "0"],
        ["run", "tracking", "--reps", "-3"],
        ["run", "tracking", "--reps", "100000"],
        ["run", "tracking", "--reps", "two"],
        ["run", "tracking", "--seed", "-1"],
        ["run", "tracking", "--seed", str(2**70)],
        ["run", "tracking", "--seed", "1.5"],
        ["run", "tracking", "--workers", "0"],
        ["run", "tracking", "--workers", "-2"],
        ["run", "disturbance", "--amplitude", "-1"],
        ["run", "disturbance", "--amplitude", "nan"],
        ["run", "disturbance", "--amplitude", "1000"],
        ["run", "tracking", "--driver", "plc"],
        ["run", "tracking", "--driver", "rig"],
        ["run", "tracking", "--driver", "rig", "--target", "nohost"],
        ["run", "tracking", "--driver", "rig", "--target", "127.0.0.1:99999"],
        ["run", "tracking", "--driver", "rig", "--target", "127.0.0.1:abc"],
        ["run", "tracking", "--archive", afile],
        ["run", "tracking", "--archive", arch / "runs"],
        ["run", "tracking", "--archive", arch / "index"],
        ["run", "tracking", "--archive", arch / "samples"],
        ["run", "tracking", "--no-such-option"],
        ["campaign", "--workers", "0"],
        ["campaign", "--archive", afile],
        ["campaign", "--driver", "plc"],
        ["campaign", "--out", arch / "index", "--archive", arch],
        ["campaign", "--out", arch / "runs" / "x", "--archive", arch],
        ["design", "--plots", afile / "sub"],
        ["design", "--controller", "pid"],
        ["archive", "list", "--archive", tmp / "nothing-here"],
        ["archive", "list", "--archive", afile],
        ["archive", "list", "--archive", tmp / ("a" * 300)],
        ["run", "tracking", "--archive", tmp / ("a" * 300)],
        ["archive", "show", "../../etc/passwd", "--archive", arch],
        ["archive", "show", "20990101T000000000000Z-tracking-fo-d1.000-r1-000000", "--archive", arch],
        ["archive", "show", "", "--archive", arch],
        ["archive", "export", "nope", "--archive", arch],
        ["archive", "export", "x", "--format", "xls", "--archive", arch],
        ["archive", "import", tmp / "missing.csv", "--archive", arch],
        ["archive", "import", afile, "--archive", arch],
        ["archive", "verify", "--archive", tmp / "nothing-here"],
        ["archive", "gc", "--archive", afile],
        ["report", "--archive", tmp / "nothing-here"],
        ["report", "--out", arch / "index", "--archive", arch],
        ["report", "--out", arch / "samples", "--archive", arch],
        ["report", "--compare-archive", tmp / "nothing-here", "--archive", arch],
        ["identify", "ku", "--grid", "1:2", "--archive", arch],
        ["identify", "ku", "--grid", "a:b:c", "--archive", arch],
        ["identify", "ku", "--grid", "18:2:4", "--archive", arch],
        ["identify", "ku", "--grid", "2:18:0", "--archive", arch],
        ["identify", "ku", "--grid", "2:18:-4", "--archive", arch],
        ["identify", "ku", "--out", arch / "index" / "x.toml", "--archive", arch],
        ["identify", "all", "--out", arch / "index" / "x.toml", "--archive", arch],
        ["identify", "walk"],
        ["sweep", tmp / "missing.toml"],
        ["sweep", afile],
        ["sweep", toml],
        ["bench", "--calibration", "--rig", "Z"],
        ["rig", "ping", "--target", "nohost:1"],
        ["--config", toml, "run", "tracking", "--delay", "9"],
    ]


def _bad_args_round_2(tmp: Path, arch: Path) -> list[list[object]]:
    """Issue 21: numbers parsed strictly, empty list items and paths refused, every option checked before any write."""
    spec = tmp / "sweep.toml"
    if tmp.is_dir():
        spec.write_text('[sweep]\nname = "s1"\ncontrollers = ["fo"]\nprotocols = ["tracking"]\ndelay_factors = [1.0]\ndraws = 1\n')
    afile = tmp / "a-file"
    return [
        ["run", "tracking", "--delay", "1_0"],
        ["run", "tracking", "--delay", "1,,2"],
        ["run", "tracking", "--delay", "1,"],
        ["run", "tracking", "--delay", " "],
        ["run", "tracking", "--delay", "0x10"],
        ["run", "tracking", "--delay", "1e400"],
        ["run", "tracking", "--reps", "1_0"],
        ["run", "tracking", "--reps", "0x3"],
        ["run", "tracking", "--reps", "3.0"],
        ["run", "tracking", "--seed", "1_000"],
        ["run", "tracking", "--workers", "2_0"],
        ["run", "disturbance", "--amplitude", "0_5"],
        ["run", "disturbance", "--amplitude", "infinity"],
        ["run", "tracking", "--controller", "fo,,hinf"],
        ["run", "tracking", "--archive", ""],
        ["campaign", "--archive", ""],
        ["campaign", "--out", ""],
        ["campaign", "--out", "/dev/full", "--archive", tmp / "new-archive"],
        ["campaign", "--out", afile / "sub", "--archive", tmp / "new-archive"],
        ["report", "--archive", ""],
        ["report", "--driver", "bad", "--archive", arch],
        ["report", "--driver", "bad", "--run-missing", "--archive", tmp / "new-archive"],
        ["report", "--out", afile, "--archive", arch],
        ["report", "--compare-archive", tmp / "nothing-here", "--run-missing", "--archive", tmp / "new-archive"],
        ["archive", "list", "--archive", ""],
        ["archive", "list", "--delay", "1_0", "--archive", arch],
        ["archive", "list", "--delay", "nan", "--archive", arch],
        ["archive", "export", "x", "--out", "", "--archive", arch],
        ["archive", "import", afile, "--protocol", "tracking", "--controller", "fo", "--delay", "1_0", "--archive", arch],
        ["archive", "import", afile, "--protocol", "tracking", "--controller", "fo", "--delay", "1", "--rep", "1.5",
         "--archive", arch],
        ["design", "--out", ""],
        ["design", "--out", afile],
        ["design", "--controller", "pid", "--out", tmp / "new-design"],
        ["identify", "ku", "--grid", "2:1_8:2", "--archive", arch],
        ["identify", "ku", "--grid", "2:18:", "--archive", arch],
        ["identify", "ku", "--controller", "pid", "--archive", tmp / "new-archive"],
        ["identify", "gain", "--controller", "pid", "--archive", tmp / "new-archive"],
        ["identify", "all", "--controller", "pid", "--archive", tmp / "new-archive"],
        ["identify", "all", "--workers", "1_0", "--archive", arch],
        ["identify", "all", "--out", afile / "x.toml", "--archive", tmp / "new-archive"],
        ["identify", "eigen", "--plots", afile, "--archive", tmp / "new-archive"],
        ["sweep", spec, "--scheduler", "http://x", "--archive", tmp / "new-archive"],
        ["sweep", spec, "--scheduler", "tcp://127.0.0.1:1", "--archive", tmp / "new-archive"],
        ["sweep", spec, "--scheduler", "tcp://127.0.0.1:1", "--workers", "2", "--archive", arch],
        ["sweep", spec, "--workers", "1_0", "--archive", arch],
        ["sweep", spec, "--keep-samples", "-1", "--archive", arch],
        ["rig", "serve", "--port", "0x10"],
        ["rig", "serve", "--block-ms", "1_0"],
        ["rig", "ping", "--target", "127.0.0.1:1", "--count", "1_0"],
        ["--config", "", "design"],
    ]


def _tree(root: Path) -> dict[str, str]:
    """Every file (sha256) and directory under ``root``: a refused command must change none and add none."""
    files = tree_digest(root)
    return files | {str(p.relative_to(root)) + "/": "dir" for p in root.rglob("*") if p.is_dir()}


def test_bad_command_lines(tmp_path, capsys, archive_dir, monkeypatch):
    """Each refused command leaves the whole tree as it was: the archive it names byte-identical, no new archive,
    report or design directory anywhere (the working directory and $TWOMASS_ARCHIVE's default included)."""
    cases = _bad_args(tmp_path, archive_dir) + _bad_args_round_2(tmp_path, archive_dir)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TWOMASS_ARCHIVE", raising=False)
    before = _tree(tmp_path)
    for args in cases:
        _refused(capsys, args)
        after = _tree(tmp_path)
        assert after == before, (args, set(after) ^ set(before))


def test_the_corpus_is_large():
    """The issues ask for at least 100 bad inputs, and 50 more in round 2 (issue 21)."""
    n = len(BAD_CONFIGS) + 8 + len(_bad_args(Path("/tmp"), Path("/tmp/a"))) + len(_bad_args_round_2(Path("/tmp/c"), Path("/tmp/a")))
    assert n >= 100 + 50 + 6


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_an_out_that_is_a_fifo_or_a_device_is_refused_untouched(tmp_path, capsys, archive_dir, kind):
    """``archive export --out`` and every ``--out`` file: a FIFO or a device node is refused, never replaced (as root,
    ``--out /dev/full`` replaced the device node with a regular file)."""
    import stat

    from twomass.archive import open_archive

    arch = archive_dir
    run_id = open_archive(arch).index_table().column("run_id")[0].as_py()
    if kind == "fifo":
        target = tmp_path / "out.parquet"
        os.mkfifo(target)
    else:
        target = Path("/dev/full")
    mode = target.stat().st_mode
    for args in (["archive", "export", run_id, "--format", "parquet", "--out", target, "--archive", arch],
                 ["identify", "eigen", "--out", target, "--archive", arch]):
        line = _refused(capsys, args)
        assert "not a regular file" in line, line
        assert target.stat().st_mode == mode and not stat.S_ISREG(target.stat().st_mode)


@pytest.mark.parametrize("args", [["--config", "/dev/zero", "design"], ["run", "tracking", "--reps", "0"], ["archive", "list", "--archive", "/nonexistent"]])
def test_bad_input_in_a_real_process(args):
    """The same, through the installed console entry point in its own process."""
    res = run_twomass(*args)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow  # 2 s: waits for the bound on 2 cores: CI runs it
def test_hinf_synthesis_is_bounded_in_time(monkeypatch):
    """Weights decades apart made slycot's gamma iteration run for minutes: it is killed and named."""
    import time

    import twomass.design.hinf as hinf
    from twomass.config import load_config
    from twomass.errors import DesignError

    monkeypatch.setattr(hinf, "HINFSYN_TIMEOUT_S", 2.0)
    cfg = load_config(overrides={"design": {"hinf": {"w1_gain": 1e10}}})
    t0 = time.monotonic()
    with pytest.raises(DesignError, match=r"did not finish within 2 s.*w1_gain = 1e\+10"):
        hinf.design_hinf(cfg)
    assert time.monotonic() - t0 < 30
    monkeypatch.setattr(hinf, "HINFSYN_TIMEOUT_S", 120.0)  # a loaded machine may need more than 2 s for the defaults
    assert hinf.design_hinf(load_config()).gamma > 0  # the defaults still synthesise through the same path


@pytest.mark.slow  # three CLI processes that run and report (about 15 s); CI runs it
def test_a_file_size_limit_is_one_line_and_loses_nothing(tmp_path):
    """EFBIG (``ulimit -f``) while a run and a report write: exit 2 with one line, the archived run intact."""
    import resource
    import subprocess
    import sys

    arch = tmp_path / "A"
    ok = run_twomass("run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--archive", arch, timeout=300)
    assert ok.returncode == 0, ok.stderr
    before = tree_digest(arch)

    def limit(nbytes: int):
        return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    # 1 MB: less than one run's MCAP; 30 kB: less than a report's figures
    for args, nbytes in ((["run", "tracking", "--controller", "fo", "--delay", "0.9", "--reps", "1", "--archive", arch], 1_000_000),
                         (["report", "--archive", arch, "--out", tmp_path / "rep"], 30_000)):
        res = subprocess.run([sys.executable, "-m", "twomass", *map(str, args)], capture_output=True, text=True, timeout=300,
                             preexec_fn=limit(nbytes), check=False)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and lines[-1].startswith("error: ") and "File too large" in lines[-1], res.stderr
        assert "Traceback" not in res.stderr and "internal error" not in res.stderr
    after = tree_digest(arch)
    assert {k: v for k, v in after.items() if k in before and not k.startswith("index/")} == {k: v for k, v in before.items() if not k.startswith("index/")}
    from twomass.archive import open_archive

    rep = open_archive(arch).verify(deep=True)
    assert rep.ok and rep.checked == 1, rep.problems


# ---------------------------------------------------------------------------- a full disk, a file-size limit
@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> tuple[Path, Path]:
    """``(config, archive)``: the tests' short protocol (SMALL_TOML) and an archive with one 3 s run of it
    (about 1.2 MB), made once; tests work on copies."""
    base = tmp_path_factory.mktemp("small")
    toml = base / "small.toml"
    toml.write_text(SMALL_TOML)
    arch = base / "A"
    ok = run_twomass("--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--archive", arch, timeout=300)
    assert ok.returncode == 0, ok.stderr
    return toml, arch


def _run_files(root: Path) -> dict[str, str]:
    """The finished runs' files (MCAP and samples) by path: what must never change."""
    return {k: v for k, v in tree_digest(root).items() if k.startswith(("runs/", "samples/")) and not Path(k).name.startswith(".")}


def _verify_json(root: Path) -> dict:
    import json

    res = run_twomass("archive", "verify", "--deep", "--archive", root, "--json", timeout=120)
    assert res.returncode == 0 and res.stderr == "", res.stdout + res.stderr
    return json.loads(res.stdout)


@pytest.mark.slow  # two CLI processes (campaign, evaluate) and a verify: measured 4.7 s, plus 3 s for small_run; CI runs it
def test_a_file_size_limit_during_campaign_and_evaluate_is_one_line_and_loses_nothing(tmp_path, small_run):
    """EFBIG (``ulimit -f``) while a campaign and an evaluation write: exit 2 with one line, the archived run intact."""
    import resource
    import shutil
    import subprocess
    import sys

    toml, src = small_run
    arch = tmp_path / "A"
    shutil.copytree(src, arch)
    before = _run_files(arch)

    def limit(nbytes: int):
        return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    # 300 kB: less than one short run's MCAP (~770 kB), so every new campaign run fails while it writes;
    # 4 kB: less than the metrics table an evaluation writes (~11 kB), more than anything written before it
    for args, nbytes in ((["campaign", "--workers", "2", "--archive", arch], 300_000), (["evaluate", "--all", "--archive", arch], 4_000)):
        res = subprocess.run([sys.executable, "-m", "twomass", "--config", str(toml), *map(str, args)], capture_output=True, text=True,
                             timeout=300, preexec_fn=limit(nbytes), check=False)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and lines == ["error: File too large"], (args, res.stderr)
        assert "Traceback" not in res.stdout + res.stderr and "internal error" not in res.stderr
    assert not (arch / "index" / "metrics.parquet").exists()  # the evaluation's table was never put in place
    assert _run_files(arch) == before
    doc = _verify_json(arch)
    assert doc["ok"] and doc["checked"] == 1 and doc["problems"] == [], doc
    partial = [x for x in doc["leftovers"] if x["file"].endswith(".mcap.partial")]
    assert 1 <= len(partial) <= 3, partial  # the 2 runs in flight and the 1 queued: no other plan started after the error
    assert doc["leftovers"] and all(x["removable"] for x in doc["leftovers"]), doc  # the campaign's half-written runs: gc's


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 6 MB tmpfs mounted at ``tmp_path / "disk"`` (unmounted after the test); skips where mounting is refused."""
    import shutil
    import subprocess

    mnt = tmp_path / "disk"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command: ENOSPC is not simulated here")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m,mode=0755", "tmpfs", str(mnt)], capture_output=True, text=True, timeout=30)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (not root, or in a container that forbids it): {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True, timeout=30).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def _fill(disk: Path, room: int) -> int:
    """Grow or shrink ``disk/filler`` so that ``room`` bytes are left free on ``disk``; returns the room left."""
    filler = disk / "filler"
    filler.unlink(missing_ok=True)
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    if free > room:
        with filler.open("wb") as f:
            os.posix_fallocate(f.fileno(), 0, free - room)
    st = os.statvfs(disk)
    return st.f_bavail * st.f_frsize


@pytest.mark.slow  # four commands in this process, two verifies and a gc in others: measured 5.4 s, plus 3 s for small_run; CI runs it
def test_a_full_disk_is_one_line_and_loses_nothing(small_disk, small_run, capsys):
    """ENOSPC while run, campaign, report and evaluate write: exit 2 with one line naming it, no traceback;
    the archived run intact and no half-written run counted; gc then removes what the failed writes left."""
    import shutil

    toml, src = small_run
    arch = small_disk / "A"
    shutil.copytree(src, arch)
    before = _run_files(arch)
    # the room left for each: run and campaign fail in their first MCAP (~770 kB), evaluate in its metrics table
    # (~11 kB), report after its own evaluation (which now fits) while it draws
    for args, room in ((["run", "tracking", "--controller", "fo", "--delay", "0.9", "--reps", "1"], 400_000),
                       (["campaign"], 400_000), (["evaluate", "--all"], 4_096), (["report"], 100_000)):
        assert _fill(small_disk, room) <= room
        line = _refused(capsys, ["--config", toml, *args, "--archive", arch])
        assert "No space left on device" in line, (args, line)
    assert (arch / "index" / "metrics.parquet").exists()  # the report's evaluation got written, then the disk was full
    assert not [p.name for p in (arch / "report").iterdir() if p.name.endswith(".tmp")]  # its files whole or not there
    doc = _verify_json(arch)  # verify writes nothing: on the full disk still
    assert doc["ok"] and doc["checked"] == 1 and doc["problems"] == [], doc
    assert _run_files(arch) == before
    from twomass.archive import open_archive

    assert list(open_archive(arch).runs()["run_id"]) == [Path(k).stem for k in before if k.startswith("runs/")]  # no stray run
    assert doc["leftovers"] and all(x["removable"] for x in doc["leftovers"]), doc
    (small_disk / "filler").unlink()
    gc = run_twomass("archive", "gc", "--archive", arch, "--json", timeout=120)
    assert gc.returncode == 0, gc.stderr
    import json

    assert sorted(json.loads(gc.stdout)["removed"]) == sorted(x["file"] for x in doc["leftovers"])
    after = _verify_json(arch)
    assert after["ok"] and after["checked"] == 1 and after["leftovers"] == [], after
    assert _run_files(arch) == before
