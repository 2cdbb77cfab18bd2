"""CLI and interop conventions ("House in order"), tried as a new user would: real processes, real files.

1. results on stdout, progress on stderr (also with a live bar on a terminal);
2. ``archive list`` never cuts a run id (piped: tab-separated; 80-column terminal: wrapped);
3. no ANSI escape inside run ids or numbers on a terminal;
5. ``design`` shows units in its table;
6. controller files, identified parameters and exports are mode 0644 whatever the umask;
7. the ``.mat`` controller file has the zpk form, the input order and the sign convention; round-off is written as 0;
8. CSV export writes exact shortest floats and reads back through ``archive import``; parquet is zstd with the run's metadata.

(4 and 9 show in ``--help`` and in the report's figure.)
"""

from __future__ import annotations

import csv
import fcntl
import json
import os
import pty
import re
import stat
import struct
import subprocess
import sys
import termios
import threading
from pathlib import Path

import numpy as np
import pytest

from twomass.archive import open_archive

from .conftest import SMALL_TOML

GAIN_TOML = """
[identify]
gain_transition_s = 0.3
gain_hold_s = 0.2
gain_record_s = 1.5
"""

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
RUN_ID = re.compile(r"\d{8}T\d{12}Z-[a-z0-9.-]+?-[0-9a-f]{6}(?![0-9a-z])")


def _env(**extra: str) -> dict[str, str]:
    """The environment of a user's shell: no colour or width overrides unless given."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("COLUMNS", "LINES", "FORCE_COLOR", "NO_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "TWOMASS_ARCHIVE")}
    env["TERM"] = "xterm-256color"
    env.update(extra)
    return env


def twomass(*args: object, env: dict[str, str] | None = None, umask: int = -1, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``python -m twomass ARGS`` with stdout and stderr as pipes."""
    return subprocess.run([sys.executable, "-m", "twomass", *map(str, args)], capture_output=True, text=True,
                          env=env or _env(), umask=umask, cwd=cwd, timeout=600, stdin=subprocess.DEVNULL)


def _pty(cols: int) -> tuple[int, int]:
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, cols, 0, 0))
    return master, slave


def _drain(fd: int, sink: list[bytes]) -> None:
    while True:
        try:
            data = os.read(fd, 65536)
        except OSError:  # EIO: the other side is closed
            return
        if not data:
            return
        sink.append(data)


def on_terminal(*args: object, stdout_tty: bool = True, stderr_tty: bool = True, cols: int = 80, umask: int = -1,
                env: dict[str, str] | None = None) -> tuple[int, str, str]:
    """``python -m twomass ARGS`` with stdout and/or stderr on pseudo-terminals of ``cols`` columns (each its own).

    Returns (exit code, stdout text, stderr text), line ends as ``\\n``.
    """
    ptys = {}
    streams = {}
    for name, tty in (("stdout", stdout_tty), ("stderr", stderr_tty)):
        if tty:
            ptys[name] = _pty(cols)
            streams[name] = ptys[name][1]
        else:
            streams[name] = subprocess.PIPE
    proc = subprocess.Popen([sys.executable, "-m", "twomass", *map(str, args)], stdin=subprocess.DEVNULL,
                            stdout=streams["stdout"], stderr=streams["stderr"], env=env or _env(), umask=umask)
    sinks: dict[str, list[bytes]] = {name: [] for name in ptys}
    threads = []
    for name, (master, slave) in ptys.items():
        os.close(slave)
        th = threading.Thread(target=_drain, args=(master, sinks[name]), daemon=True)
        th.start()
        threads.append(th)
    out, err = proc.communicate(timeout=600)
    for th in threads:
        th.join(timeout=10)
    for master, _ in ptys.values():
        os.close(master)
    text = {name: b"".join(chunks).decode("utf-8", "replace").replace("\r\n", "\n") for name, chunks in sinks.items()}
    return proc.returncode, text.get("stdout", out.decode() if out else ""), text.get("stderr", err.decode() if err else "")


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """One archive with three short runs: two made with stdout/stderr piped, one with both on terminals."""
    root = tmp_path_factory.mktemp("conventions")
    small = root / "small.toml"
    small.write_text(SMALL_TOML)
    archive = root / "archive"
    piped = twomass("--config", small, "run", "tracking", "--controller", "fo", "--delay", "0.9,1.1", "--reps", "1",
                    "--archive", archive)
    assert piped.returncode == 0, piped.stderr
    tty = on_terminal("--config", small, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                      "--archive", archive, cols=200)
    assert tty[0] == 0, tty
    return {"root": root, "small": small, "archive": archive, "piped": piped, "tty": tty}


@pytest.fixture(scope="module")
def runs(work):
    """The archive's runs as ``archive list --json`` gives them."""
    res = twomass("archive", "list", "--archive", work["archive"], "--json")
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)["runs"]
    assert len(rows) == 3
    return rows


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    """``twomass design`` on a terminal of 80 columns, under umask 077."""
    out = tmp_path_factory.mktemp("design") / "ctrl"
    code, stdout, stderr = on_terminal("design", "--out", out, umask=0o077, stderr_tty=False)
    assert code == 0, stderr
    return {"out": out, "stdout": stdout}


# ------------------------------------------------------------------------------- 1. results on stdout, progress on stderr
@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_run_prints_one_result_line_per_run_on_stdout_and_none_on_stderr(work):
    res = work["piped"]
    lines = res.stdout.splitlines()
    assert len(lines) == 2
    ids = [RUN_ID.match(line).group(0) for line in lines]
    assert [i.split("-")[3] for i in ids] == ["d0.900", "d1.100"]
    assert all("e_RMS" in line and line.endswith("complete") for line in lines)
    assert res.stderr == ""  # no bar off a terminal, no result lines


def test_run_on_terminals_puts_the_bar_on_stderr_and_the_results_on_stdout(work, runs):
    _, stdout, stderr = work["tty"]
    (line,) = stdout.splitlines()
    (rid,) = [r["run_id"] for r in runs if r["delay_factor"] == 1.0]
    assert line.startswith(rid + "  tracking") and line.endswith("complete")
    assert "tracking runs" in stderr and "1/1" in stderr  # the live progress bar
    assert "e_RMS" not in stderr and rid not in stderr
    assert ANSI.search(stdout) is None  # 3. plain text on a terminal too


# ------------------------------------------------------------------------------- 2. archive list never cuts a run id
def test_list_piped_is_tab_separated_with_full_ids(work, runs):
    res = twomass("archive", "list", "--archive", work["archive"], env=_env(COLUMNS="250"))
    assert res.returncode == 0, res.stderr
    header, *rows = res.stdout.splitlines()
    assert header.split("\t") == ["run_id", "protocol", "controller", "delay", "rep", "seed", "driver", "status", "samples"]
    fields = [row.split("\t") for row in rows]
    assert [f[0] for f in fields] == [r["run_id"] for r in runs]
    assert all(len(f) == 9 and f[1] == "tracking" and f[7] == "complete" for f in fields)
    assert "…" not in res.stdout and ANSI.search(res.stdout) is None


def test_list_on_an_80_column_terminal_wraps_the_other_columns(work, runs):
    code, out, err = on_terminal("archive", "list", "--archive", work["archive"], cols=80)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("3 runs in ")
    assert all(len(line) <= 80 for line in lines[1:])
    for r in runs:  # each id whole on a line of its own, its columns below it
        i = lines.index(r["run_id"])
        assert lines[i + 1].split() == ["tracking", "fo", f"{r['delay_factor']:g}", "1", str(r["seed"]), "sim", "complete",
                                        str(r["samples"])]
    assert "…" not in out and ANSI.search(out) is None


def test_list_on_a_wide_forced_terminal_is_one_aligned_line_per_run(work, runs):
    res = twomass("archive", "list", "--archive", work["archive"], env=_env(TTY_COMPATIBLE="1", COLUMNS="160"))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].startswith("3 runs in ")
    assert lines[1].split() == ["run_id", "protocol", "controller", "delay", "rep", "seed", "driver", "status", "samples"]
    assert [line.split()[0] for line in lines[2:]] == [r["run_id"] for r in runs]
    assert "\t" not in res.stdout


# ------------------------------------------------------------------------------- 3. no colours inside ids and numbers
def test_show_on_a_terminal_prints_the_id_and_numbers_without_escapes(work, runs):
    rid = runs[0]["run_id"]
    code, out, err = on_terminal("archive", "show", rid, "--archive", work["archive"], cols=120)
    assert code == 0, err
    assert f"run_id: {rid}" in out
    assert f"samples: {runs[0]['samples']}" in out
    assert ANSI.search(out) is None


def test_design_table_on_a_terminal_has_no_escapes_in_numbers(designed):
    text = designed["stdout"]
    assert "\x1b[" in text  # a terminal: the table's header is styled ...
    assert re.search(r"\x1b\[[0-9;]*m[-+.\d]", text) is None  # ... but no number is coloured
    assert re.search(r"\d\x1b\[", text) is None


# ------------------------------------------------------------------------------- 5. units in the design table
def test_design_table_shows_the_units(designed):
    text = ANSI.sub("", designed["stdout"])
    for header in ("crossover ωc [rad/s]", "phase margin PM [°]", "gain margin GM [-]", "delay margin DM [s]",
                   "‖S_yd‖∞ [m/V]", "‖S_yd‖∞ at ω [rad/s]", "quantity [unit]"):
        assert text.count(header) == 2, header  # one table per controller
    assert "plant: ω0 = 16.3456 rad/s" in text


# ------------------------------------------------------------------------------- 6. every file 0644
def test_controller_files_are_0644_under_umask_077(designed):
    files = sorted(designed["out"].iterdir())
    assert [f.name for f in files] == ["fo.json", "fo.mat", "hinf.json", "hinf.mat"]
    assert all(_mode(f) == 0o644 for f in files), {f.name: oct(_mode(f)) for f in files}


@pytest.mark.slow  # one identification run (~5 s on an idle machine)
def test_identified_parameters_file_is_0644_under_umask_077(tmp_path):
    cfg = tmp_path / "gain.toml"
    cfg.write_text(GAIN_TOML)
    res = twomass("--config", cfg, "identify", "gain", "--archive", tmp_path / "a", "--out", tmp_path / "id.toml", umask=0o077)
    assert res.returncode == 0, res.stderr
    assert "k_m = " in (tmp_path / "id.toml").read_text()
    assert _mode(tmp_path / "id.toml") == 0o644


# ------------------------------------------------------------------------------- 7. the .mat controller file
def _zpk_response(z: np.ndarray, p: np.ndarray, k: float, s: np.ndarray) -> np.ndarray:
    return k * np.prod(s[:, None] - z.ravel()[None, :], axis=1) / np.prod(s[:, None] - p.ravel()[None, :], axis=1)


@pytest.mark.parametrize("name", ["fo", "hinf"])
def test_mat_controller_file_rebuilds_tf_ss_and_zpk_as_the_json_says(designed, name):
    import scipy.io

    doc = json.loads((designed["out"] / f"{name}.json").read_text())
    mat = scipy.io.loadmat(designed["out"] / f"{name}.mat")
    assert [str(np.asarray(c).item()) for c in mat["inputs"].ravel()] == doc["inputs"] == ["r_m", "y_m"]
    assert str(mat["sign_convention"].item()) == doc["convention"] == "u = C_r r + C_y y; loop L = -C_y G"
    assert "[r; y]" in str(mat["description"].item())
    s = 1j * np.array([0.1, 1.0, 5.0, 30.0, 300.0])
    ss = np.array([mat["C"] @ np.linalg.solve(si * np.eye(len(mat["A"])) - mat["A"], mat["B"]) + mat["D"] for si in s])[:, 0, :]
    for j, ch in enumerate(("r", "y")):
        js = doc["continuous"][f"C_{ch}"]
        z, p, k = mat[f"z_{ch}"], mat[f"p_{ch}"], mat[f"k_{ch}"].item()
        assert z.shape[1] == 1 and p.shape[1] == 1  # column vectors
        # the zpk form is the JSON's, value for value
        assert np.array_equal(z.ravel(), np.array([complex(*v) for v in js["zeros"]]).reshape(-1))
        assert np.array_equal(p.ravel(), np.array([complex(*v) for v in js["poles"]]))
        assert k == js["gain"]
        assert np.array_equal(mat[f"num_{ch}"].ravel(), js["num"]) and np.array_equal(mat[f"den_{ch}"].ravel(), js["den"])
        # zpk, tf and ss (input column j) are the same controller channel
        tf = np.polyval(js["num"], s) / np.polyval(js["den"], s)
        assert _zpk_response(z, p, k, s) == pytest.approx(tf, rel=1e-8)
        assert ss[:, j] == pytest.approx(tf, rel=1e-8)


@pytest.mark.parametrize("name", ["fo", "hinf"])
def test_round_off_is_written_as_zero_and_nothing_else_changes(designed, ctrls, name):
    doc = json.loads((designed["out"] / f"{name}.json").read_text())
    c = ctrls[name]
    cont = doc["continuous"]
    raw = {k: np.asarray(getattr(c.ss, k), dtype=float) for k in "ABCD"}
    scale = max(np.max(np.abs(a)) for a in raw.values())  # of the whole realization, for D
    for key, a in raw.items():
        written = np.array(cont["ss"][key])
        kept = written != 0
        assert np.array_equal(written[kept], a[kept]), key  # every value written is the computed one, bit for bit
        assert np.all(np.abs(a[~kept]) < 1e-12 * (scale if key == "D" else np.max(np.abs(a)))), key
        assert not np.any(np.signbit(written[~kept])), key  # no -0.0
    for ch, G in (("C_r", c.C_r), ("C_y", c.C_y)):
        for key, coeffs in (("num", G.num[0][0]), ("den", G.den[0][0])):
            written, a = np.array(cont[ch][key]), np.asarray(coeffs, dtype=float)
            assert np.array_equal(written[written != 0], a[written != 0]), (ch, key)
            assert np.all(np.abs(a[written == 0]) < 1e-12 * np.max(np.abs(a))), (ch, key)
        parts = np.array(cont[ch]["zeros"] + cont[ch]["poles"])
        big = np.max(np.abs(parts))
        assert not np.any((parts != 0) & (np.abs(parts) < 1e-12 * big)), ch  # no round-off left in zeros or poles
    if name == "hinf":
        # the printed examples of the issue: an exact integrator and a strictly proper C_inf,1
        assert [0.0, 0.0] in cont["C_r"]["poles"] and [0.0, 0.0] in cont["C_y"]["poles"]
        assert cont["C_r"]["num"][0] == 0.0 and cont["C_r"]["den"][-1] == 0.0 and cont["ss"]["D"][0][0] == 0.0
        assert cont["C_r"]["num"][1] == pytest.approx(0.016, rel=0.1)  # small but real: kept
    # the discrete controller is written exactly as it runs
    disc = c.discretize(doc["discrete"]["Ts_s"])
    assert np.array_equal(np.array(doc["discrete"]["A"]), disc.A)


# ------------------------------------------------------------------------------- 8. exports
@pytest.fixture(scope="module")
def exported(work, runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    rid = runs[0]["run_id"]
    files = {}
    for fmt in ("csv", "parquet", "mat"):
        res = twomass("archive", "export", rid, "--format", fmt, "--out", out / f"run.{fmt}", "--archive", work["archive"],
                      "--json", umask=0o077)
        assert res.returncode == 0, res.stderr
        files[fmt] = [Path(f) for f in json.loads(res.stdout)["files"]]
    return {"rid": rid, "files": files, "samples": open_archive(work["archive"]).samples(rid)}


def test_csv_export_writes_exact_shortest_floats(exported):
    csv_file, meta_file = exported["files"]["csv"]
    df = exported["samples"]
    with open(csv_file, newline="") as f:
        header, *rows = list(csv.reader(f))
    assert header == list(df.columns) and len(rows) == len(df)
    cols = {c: df[c].to_numpy() for c in header}
    for i, row in enumerate(rows):
        for c, text in zip(header, row, strict=True):
            v = cols[c][i]
            if text == "":
                assert np.isnan(v), (i, c)
            else:
                assert float(text) == v, (i, c, text)
                assert text == repr(float(v)) or c == "k", (i, c, text)  # the shortest text that reads back exactly
    seventeen = df.to_csv(index=False, float_format="%.17g").encode()
    assert csv_file.stat().st_size < 0.97 * len(seventeen)  # noisy y and u need 16-17 digits: exact floats are ~5 % smaller
    meta = json.loads(meta_file.read_text())
    assert meta_file.name == "run.csv.meta.json"
    assert meta["run"]["run_id"] == exported["rid"] and meta["metadata"]["protocol"] == "tracking"


def test_csv_export_imports_back_unchanged(work, exported, tmp_path):
    csv_file, _ = exported["files"]["csv"]
    res = twomass("--config", work["small"], "archive", "import", csv_file, "--protocol", "tracking", "--controller", "fo",
                  "--delay", "0.9", "--archive", tmp_path / "imp", "--json")
    assert res.returncode == 0, res.stderr
    rid = json.loads(res.stdout)["run_id"]
    back = open_archive(tmp_path / "imp").samples(rid)
    for c in ("t_s", "r_m", "y_m", "u_V", "u_ff_V", "d_V"):
        assert np.array_equal(back[c].to_numpy(), exported["samples"][c].to_numpy()), c


def test_parquet_export_is_zstd_and_carries_the_run_metadata(exported, runs):
    import pyarrow.parquet as pq

    (path,) = exported["files"]["parquet"]
    pf = pq.ParquetFile(path)
    md = pf.metadata
    assert {md.row_group(g).column(c).compression for g in range(md.num_row_groups) for c in range(md.num_columns)} == {"ZSTD"}
    meta = pf.schema_arrow.metadata
    run = next(r for r in runs if r["run_id"] == exported["rid"])
    assert meta[b"run_id"].decode() == exported["rid"]
    assert meta[b"protocol"] == b"tracking" and meta[b"controller"] == b"fo" and meta[b"driver"] == b"sim"
    assert float(meta[b"delay_factor"]) == run["delay_factor"] and int(meta[b"seed"]) == run["seed"]
    assert len(meta[b"config_digest"]) == 16
    doc = json.loads(meta[b"twomass"])
    assert doc["run"]["run_id"] == exported["rid"] and doc["metadata"]["plan"]["n_samples"] == run["samples"]
    df = pf.read().to_pandas()
    assert df.equals(exported["samples"])


def test_exports_are_0644_under_umask_077(exported):
    files = [f for fs in exported["files"].values() for f in fs]
    assert len(files) == 4
    assert all(_mode(f) == 0o644 for f in files), {f.name: oct(_mode(f)) for f in files}
    assert sorted(p.name for p in files[0].parent.iterdir()) == sorted(f.name for f in files)  # no temporary files left


def test_a_command_imports_only_its_own_module_and_help_lists_every_command(work, runs):
    """``archive list`` builds the app with its group only (start-up time); ``--help`` still shows all commands."""
    code = (f"import sys; from twomass.cli.main import main; rc = main(['archive', 'list', '--json', '--archive', {str(work['archive'])!r}]); "
            "print(rc, sorted(m for m in sys.modules if m.startswith('twomass.cli.') and m.endswith('_cmd')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=_env())
    assert r.stdout.splitlines()[-1] == "0 ['twomass.cli.archive_cmd']"
    from twomass.cli.main import COMMANDS, command_name

    assert command_name(["-c", "x.toml", "archive", "list"]) == "archive"
    assert command_name(["--config", "run", "design"]) == "design"  # "run" is the value of --config here
    assert command_name(["--help"]) is None and command_name(["archiv", "list"]) is None
    assert command_name(["--help", "archive"]) is None and command_name(["-c", "x", "--version", "run"]) is None
    assert command_name(["archive", "--help"]) == "archive"
    for args in (["--help"], ["--help", "run"]):  # the root's help lists every command
        h = twomass(*args, env=_env(COLUMNS="120"))
        listed = [line.split()[0] for line in h.stdout.split("Commands:")[1].splitlines() if line.strip()]
        assert listed == list(COMMANDS), args


def test_json_is_one_line_when_piped_and_indented_on_a_terminal(work, runs):
    """Programs read the one-line form (its encoder is C: 1000 runs in ms); a person at a terminal gets it indented."""
    piped = twomass("archive", "list", "--json", "--archive", work["archive"]).stdout
    assert piped.count("\n") == 1 and json.loads(piped)["runs"] == runs
    rc, out, _ = on_terminal("archive", "list", "--json", "--archive", work["archive"], cols=100)
    assert rc == 0 and out.count("\n") > 3 * len(runs) and json.loads(out)["runs"] == runs


@pytest.mark.parametrize("thread", [False, True], ids=["quick-exit", "a-thread-still-running"])
def test_the_console_script_runs_atexit_handlers_and_waits_for_threads_before_it_leaves(tmp_path, thread):
    """``run()`` ends the process with os._exit (no native teardown), but only after what an ordinary exit
    does for Python code: atexit handlers, flushed output; with a non-daemon thread running, the ordinary exit."""
    code = (
        "import atexit, sys, threading, time\n"
        f"atexit.register(lambda: open({str(tmp_path / 'atexit')!r}, 'w').write('ran'))\n"
        f"if {thread}:\n"
        f"    threading.Thread(target=lambda: (time.sleep(0.5), open({str(tmp_path / 'thread')!r}, 'w').write('done'))).start()\n"
        "sys.argv = ['twomass', '--version']\n"
        "from twomass.cli.main import run\n"
        "run()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=_env())
    assert r.returncode == 0 and r.stdout.startswith("twomass "), r.stderr
    assert (tmp_path / "atexit").read_text() == "ran"
    assert (tmp_path / "thread").exists() == thread
    bad = subprocess.run([sys.executable, "-m", "twomass", "archive", "list", "--archive", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=60, env=_env())
    assert bad.returncode == 2 and bad.stderr.startswith("error: ")
