"""The C reference target (target/twomass-target) end to end: the real binary through real sockets.

Its build; through the project's own host (RigDriver, ``twomass run --driver rig``): what its HELLO says,
whole runs equal to ``--driver sim`` with the sensor noise off, its noise statistically right with it on;
its configuration against twomass's, its command line; pacing and per-sample lateness, archived; a whole
campaign.  Every target listens on 127.0.0.1, port 0, and is stopped by its test; every wait is bounded.

Its protocol behaviour, the same as the emulator's (bad input, BUSY, the silence timeout, STOP/ABORT, faults,
the watchdog, its limits), is tested on both targets (``target_kind``) in tests/test_rig.py and
tests/test_rig_fuzz.py; its safety as a process (a SIGKILLed host, SIGTERM) in tests/test_c_target_protocol.py.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.bench import ctarget
from twomass.bench.link import measure_stream
from twomass.config import load_config
from twomass.drivers.rig import RigDriver
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, ping
from twomass.drivers.sim import SimDriver, twin_from_config
from twomass.engine import execute
from twomass.experiments import disturbance_plan, open_loop_plan, tracking_plan

from .test_c_target_harness import (
    BINARY,
    NO_NOISE,
    SHORT,
    TARGET_DIR,
    CTarget,
    RawHost,
    build,
    c_compiler,
    cli_env,
    overrides,
    rig_run,
    samples_of,
    sim_run,
    twomass_cli,
)

REL_TOL = 1e-6  # e_RMS, |e_max|, |u_max| of a C-target run against --driver sim, sensor noise off
_sim, _rig, _overrides = sim_run, rig_run, overrides


# fixtures (each module defines its own: fixtures imported from another module would shadow their names)


@pytest.fixture(scope="session")
def c_target_binary():
    return build()


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def quiet_cfg():
    """Short runs, no sensor noise: the C target equals --driver sim to rounding."""
    return load_config(overrides=overrides(SHORT, NO_NOISE))


@pytest.fixture(scope="module")
def plan(short_cfg, ctrls):
    return tracking_plan(short_cfg, ctrls["fo"], 1.0, 1, 1)


@pytest.fixture()
def ctgt(c_target_binary, short_cfg):
    with CTarget(short_cfg) as t:
        yield t


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


_env, _twomass = cli_env, twomass_cli


# --------------------------------------------------------------------------
# building


@pytest.mark.slow  # both builds from scratch: ~15 s on 2 cores; CI runs it
def test_the_target_builds_from_a_clean_tree_without_warnings(tmp_path):
    """``make`` and ``make sanitize`` on a fresh copy of target/: no warning under -Wall -Wextra -Wpedantic
    -Wshadow -Wconversion (the Makefile's flags), the two binaries where the issue says."""
    if c_compiler() is None or shutil.which("make") is None:
        pytest.skip("no C compiler (cc/gcc/clang) or make on this machine")
    src = tmp_path / "target"
    src.mkdir()
    for p in TARGET_DIR.iterdir():
        if p.suffix in (".c", ".h") or p.name == "Makefile":
            shutil.copy(p, src / p.name)
    r = subprocess.run(["make", "-C", str(src), "all", "sanitize"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout + r.stderr
    assert "warning:" not in out and "-Wall -Wextra" in out, out
    assert (src / "twomass-target").is_file() and (src / "twomass-target-sanitize").is_file()
    assert "-fsanitize=address,undefined" in out


# --------------------------------------------------------------------------
# through the project's host: HELLO, LOAD, START, SAMPLES, DONE


def test_rig_driver_runs_a_plan_on_the_c_target(ctgt, short_cfg, plan):
    y, u, end = _rig(short_cfg, ctgt.target, plan)
    assert y.size == u.size == plan.n_samples and end.status == "complete"
    info = end.info
    assert info["cause"] == "complete" and info["safe_output"] and info["output_V"] == short_cfg.rig.safe_output_V
    assert info["blocks"] == -(-plan.n_samples // 50) and not info["realtime"] and info["deadline_misses"] == 0
    ti = info["target_info"]
    assert ti["name"] == "twomass-target" and ti["hal"] == "twin" and ti["simulated"] and ti["block_samples"] == 50
    assert ti["twin"]["k_m"] == short_cfg.sim.k_m and ti["Ts_s"] == short_cfg.rig.Ts_s
    assert np.all((u >= short_cfg.rig.u_min_V) & (u <= short_cfg.rig.u_max_V)) and np.ptp(y) > 1e-3
    rec = ctgt.runs[-1]
    assert (rec.status, rec.cause, rec.n_samples, rec.done_sent) == ("complete", "complete", plan.n_samples, True)


@pytest.mark.parametrize("name,protocol", [("fo", "tracking"), ("hinf", "tracking"), ("fo", "disturbance"),
                                           ("hinf", "disturbance")])
def test_c_target_equals_sim_without_sensor_noise(tmp_path, c_target_binary, ctrls, name, protocol):
    """The paper's metrics of a C-target run equal --driver sim's to 1e-6 (in fact to rounding) on whole runs."""
    cfg = load_config(overrides=NO_NOISE)
    ctrl = ctrls[name]
    plan = tracking_plan(cfg, ctrl, 1.1, 2, 7) if protocol == "tracking" else disturbance_plan(cfg, ctrl, 0.9, 1, 3)
    arch = open_archive(tmp_path / "a", create=True)
    with CTarget(cfg) as t:
        rig = execute(plan, RigDriver(cfg, t.target), arch, cfg)
    sim = execute(plan, SimDriver(cfg), arch, cfg)
    assert rig.status == sim.status == "complete"
    for m in ("e_rms_mm", "e_max_mm", "u_max_V"):
        assert _rel(getattr(rig, m), getattr(sim, m)) <= REL_TOL, (m, getattr(rig, m), getattr(sim, m))
    assert 0.01 < rig.e_rms_mm < 5 and 0 < rig.u_max_V <= cfg.rig.u_max_V  # real runs, not empty ones
    a, b = arch.samples(rig.run_id), arch.samples(sim.run_id)
    assert np.max(np.abs(a["y_m"].to_numpy() - b["y_m"].to_numpy())) <= 1e-12
    assert np.max(np.abs(a["u_V"].to_numpy() - b["u_V"].to_numpy())) <= 1e-11
    assert a["x1_m"].isna().all()  # a rig does not measure x1


@pytest.mark.slow  # two twomass processes that design a controller: ~7 s; CI runs it
def test_cli_run_driver_rig_on_the_c_target_equals_driver_sim(tmp_path, c_target_binary):
    toml = tmp_path / "quiet.toml"
    toml.write_text("[sim]\nsensor_noise_std_m = 0.0\n[protocol.tracking]\nhorizon_s = 4.0\n")
    with CTarget(config_paths=[toml]) as t:
        rig = _twomass("--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--json",
                       "--driver", "rig", "--target", t.target, "--archive", tmp_path / "rig")
    sim = _twomass("--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--json",
                   "--archive", tmp_path / "sim")
    assert rig.returncode == 0 and sim.returncode == 0, rig.stderr + sim.stderr
    (r,), (s,) = json.loads(rig.stdout)["runs"], json.loads(sim.stdout)["runs"]
    assert r["status"] == s["status"] == "complete"
    for m in ("e_rms_mm", "e_max_mm", "u_max_V"):
        assert _rel(r[m], s[m]) <= REL_TOL, (m, r[m], s[m])
    assert open_archive(tmp_path / "rig").runs()["driver"].tolist() == ["rig"]


def test_sensor_noise_has_the_configured_statistics(c_target_binary, short_cfg, plan):
    """With noise on the runs differ from sim's (another generator): y - y_clean is white, zero-mean, of std sigma;
    a seed gives the same noise again, another seed other noise; the metrics are sim's to well within 1 %."""
    sigma = short_cfg.sim.sensor_noise_std_m
    quiet = load_config(overrides=_overrides(SHORT, NO_NOISE))
    with CTarget(short_cfg) as noisy, CTarget(quiet) as clean:
        y1, _, _ = _rig(short_cfg, noisy.target, plan)
        y1_again, _, _ = _rig(short_cfg, noisy.target, plan)
        y2, _, _ = _rig(short_cfg, noisy.target, dataclasses.replace(plan, seed=plan.seed + 1))
        y0, _, _ = _rig(short_cfg, clean.target, plan)
    res = y1 - y0
    n = res.size
    assert abs(res.std() / sigma - 1) < 0.03  # sampling error of the std: 1/sqrt(2n) = 0.6 % here
    assert abs(res.mean()) < 0.05 * sigma and abs(np.corrcoef(res[:-1], res[1:])[0, 1]) < 0.05
    assert 0.66 < np.mean(np.abs(res) < sigma) < 0.71  # a normal distribution: 68.3 % within one std
    assert np.array_equal(y1, y1_again) and np.abs(y2 - y1).max() > sigma
    y_sim, _, _ = _sim(short_cfg, plan)
    res_sim = y_sim - _sim(quiet, plan)[0]
    assert abs(res.std() / res_sim.std() - 1) < 0.05
    e_c, e_s = np.sqrt(np.mean((plan.r_m - y1) ** 2)), np.sqrt(np.mean((plan.r_m - y_sim) ** 2))
    assert _rel(e_c, e_s) < 0.01 and n == plan.n_samples


# --------------------------------------------------------------------------
# configuration: the same tables, keys and defaults as twomass's


def _print_config(*paths: Path) -> dict:
    args = [a for p in paths for a in ("--config", str(p))]
    r = subprocess.run([str(BINARY), *args, "--print-config"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_print_config_equals_twomass_config(tmp_path, c_target_binary):
    custom = tmp_path / "custom.toml"
    custom.write_text("# a lab's target\n[rig]\nTs_s = 1e-4\nsafe_output_V = 1.5\n[sim]\nk_m = 1.15\n"
                      "sensor_noise_std_m = 0\nstatic_friction_N = 0.2\n[sim.plant]\nk = 215.0\neta = 1_50\n"
                      "[link]\nsilence_timeout_s = 0.5\n[design.fo]\nnu = 1.5\n[protocol.tracking]\nhorizon_s = 3.0\n")
    later = tmp_path / "later.toml"
    later.write_text("[actuator]\nu_ss_coeffs = [\n  4.0,  # V\n  -9.0,\n  90.0,\n]\nk_m = 1.2\n")
    full = tmp_path / "full.toml"
    full.write_text(load_config(overrides={"plant": {"M": 0.8}, "sim": {"plant": {"m": 0.65}}}).to_toml())
    for paths in ((), (custom,), (custom, later), (full,)):
        got = _print_config(*paths)
        cfg = load_config(paths)
        want = cfg.to_dict()
        for table in ("plant", "rig", "actuator", "sim", "link"):
            assert got["config"][table] == want[table], (paths, table)
        assert got["config"]["sim_plant"] == dataclasses.asdict(cfg.sim_plant)
        assert got["config"]["sources"] == [str(p) for p in paths]
        assert got["block_samples"] == round(0.01 / cfg.rig.Ts_s)
        Ad, Bd, Ed = twin_from_config(cfg).discretize(cfg.rig.Ts_s)
        for mine, ref in ((got["twin"]["Ad"], Ad.ravel()), (got["twin"]["Bd"], Bd), (got["twin"]["Ed"], Ed)):
            assert np.allclose(mine, ref, rtol=1e-13, atol=1e-18), (mine, ref)


BAD_CONFIGS = [
    ("[rig]\nfoo = 1\n", "config: unknown key 'rig.foo'"),
    ("[nonsense]\n", "config: unknown key 'nonsense'"),
    ("[sim.plant]\nkk = 1.0\n", "config: unknown key 'sim.plant.kk'"),
    ("[rig]\nTs_s = 'fast'\n", "config: 'rig.Ts_s' must be a number"),
    ("[rig]\nTs_s = 0.5\n", "config: 'rig.Ts_s' must lie in 1e-06..0.01, got 0.5"),
    ("[plant]\nk = -1\n", "config: 'plant.k' must be > 0, got -1"),
    ("[sim]\nsensor_noise_std_m = nan\n", "config: 'sim.sensor_noise_std_m' must be finite, got nan"),
    ("[actuator]\nu_ss_coeffs = [1.0, 2.0]\n", "config: 'actuator.u_ss_coeffs' must have 3 entries, got [1.0, 2.0]"),
    ("[rig]\nu_min_V = 5.0\nu_max_V = 1.0\n", "config: rig.u_min_V must be < rig.u_max_V"),
    ("[rig]\nsafe_output_V = 11.0\n", "config: rig.safe_output_V must lie in [u_min_V, u_max_V]"),
    ("[sim]\nu_ss_coeffs = [-1.0, 0.0, 0.0]\n", "config: 'sim.u_ss_coeffs' gives u_ss(x1) = -1 V inside the stroke"),
    ("[sim.plant]\nk = 1e9\n", "config: 'sim.plant.k' = 1e+09 is not a plausible rig"),
    ("rig = 5\n", "config: 'rig' must be a table"),
    ("[rig]\nTs_s = 2e-4\nTs_s = 2e-4\n", "malformed TOML in"),
    ("[rig\n", "malformed TOML in"),
    ("[rig]\nTs_s = 1979-05-27\n", "dates and times are not supported"),
]


@pytest.mark.parametrize("text,words", BAD_CONFIGS)
def test_a_bad_config_is_one_line_and_exit_2(tmp_path, c_target_binary, text, words):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    r = subprocess.run([str(BINARY), "--config", str(p), "--port", "0"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.stderr
    if "must" in words and "TOML" not in words:  # twomass refuses it too, for the same key
        with pytest.raises(Exception, match=words.split(" got")[0].split("config: ")[1].split(" must")[0].strip("'")):
            load_config([p])


BAD_FLAGS = [
    (["--port", "70000"], "--port must be in 0..65535, got 70000"),
    (["--port", "x"], "--port must be an integer, got 'x'"),
    (["--rt-priority", "100"], "--rt-priority must be in 0..99, got 100"),
    (["--block-ms", "0"], "--block-ms must be > 0, got 0"),
    (["--block-ms", "1e12"], "block length must be in (0, link.silence_timeout_s = 1] s"),
    (["--fault", "explode"], "unknown fault 'explode'"),
    (["--fault", "drop-after=x"], "drop-after=N needs a whole number of samples N >= 1"),
    (["--max-sessions", "0"], "--max-sessions must be >= 1, got 0"),
    (["--idle-exit", "-1"], "--idle-exit must be > 0 s, got -1"),
    (["--frobnicate"], "no such option: --frobnicate"),
    (["--config"], "option --config requires a value"),
    (["--config", "/nonexistent/x.toml"], "config: file not found: /nonexistent/x.toml"),
    (["--config", "/"], "config: / is a directory, not a TOML file"),
    (["--hal", "daq9"], "unknown --hal 'daq9' (choose from twin, template)"),
    (["--hal", "template"], "hal template: this is the skeleton of a DAQ HAL"),
]


@pytest.mark.parametrize("args,words", BAD_FLAGS)
def test_a_bad_flag_is_one_line_and_exit_2(c_target_binary, args, words):
    r = subprocess.run([str(BINARY), "--port", "0", *args], capture_output=True, text=True, timeout=30)
    lines = r.stderr.splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.stderr


def test_a_taken_port_is_one_line_and_exit_2(c_target_binary):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        r = subprocess.run([str(BINARY), "--port", str(port)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.splitlines() == [f"error: cannot listen on 127.0.0.1:{port}: Address already in use"]


def test_max_sessions_and_idle_exit_end_the_target_by_itself(c_target_binary, short_cfg):
    t = CTarget(short_cfg, args=["--max-sessions", "2"])
    try:
        for _ in range(2):
            assert ping(t.target, short_cfg, count=1)["protocol_version"] == 1
        assert t.proc.wait(5) == 0 and t.log_lines()[-1].endswith("disconnected; output at the safe 0 V")
    finally:
        t.close()
    t = CTarget(short_cfg, args=["--idle-exit", "0.3"])
    try:
        t0 = time.monotonic()
        assert t.proc.wait(5) == 0 and 0.1 <= time.monotonic() - t0 < 2.0  # (the idle clock started before t0)
        assert t.log_lines()[-1] == "no host for 0.3 s, exiting"
    finally:
        t.close()


# --------------------------------------------------------------------------
# pacing and lateness


@pytest.mark.slow  # a paced run of 3 s on 2 cores: CI runs it
def test_a_paced_run_reports_its_per_sample_lateness(c_target_binary, plan):
    cfg = load_config(overrides=_overrides(SHORT, {"link": {"silence_timeout_s": 1.0}}))  # a 3 s run
    with CTarget(cfg, realtime=True) as t:
        with RawHost(t.target, flags=P.HOST_FLAG_DONE_STATS) as h:
            hello = h.hello()
            assert hello.flags & P.FLAG_REALTIME and hello.flags & P.FLAG_DONE_STATS
            h.send(load_message(plan))
            h.messages(P.Ready)
            t0 = time.monotonic()
            h.send(P.Start())
            got, hb = [], 0
            while not any(isinstance(m, P.Done) for m in got):  # heartbeats keep it alive past the silence timeout
                got += h.messages(P.Done, timeout=0.1)
                h.send(P.Heartbeat(hb, time.monotonic()))
                hb += 1
            dt = time.monotonic() - t0
        done = next(m for m in got if isinstance(m, P.Done))  # (the echo of a heartbeat that came after it may follow)
        assert done.cause == P.Cause.COMPLETE and done.realtime and samples_of(got) == plan.n_samples
        assert plan.duration_s <= dt < plan.duration_s + 1.0 and abs(done.elapsed_s - plan.duration_s) < 0.1
        assert done.has_stats and done.lateness_count == plan.n_samples
        assert 0 < done.p99_lateness_s <= done.max_lateness_s < 1.0
        assert done.deadline_misses <= done.late_samples <= plan.n_samples
        assert json.loads(hello.info)["scheduling"].startswith(("SCHED_FIFO", "normal"))
        # a host that does not ask gets DONE as in section 3 (the emulator's layout)
        with RawHost(t.target) as h:
            h.hello()
            h.send(load_message(plan))
            h.send(P.Stop("x"))
            done = h.messages(P.Done)[-1]
            assert isinstance(done, P.Done) and not done.has_stats and done.p99_lateness_s is None


def test_the_lateness_statistics_of_a_paced_run_are_archived(tmp_path, c_target_binary, quiet_cfg, cli):
    """The project's host asks for DONE's statistics tail (docs/protocol.md 8.1); the run's end info, archived as
    its ``driver_end``, holds them: ``twomass archive show RUN --json`` shows what the target's log says."""
    n = int(1.0 / quiet_cfg.rig.Ts_s)  # a paced 1 s run, open loop
    plan = open_loop_plan(quiet_cfg, np.full(n, 4.3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    with CTarget(quiet_cfg, realtime=True) as t:
        s = execute(plan, RigDriver(quiet_cfg, t.target), open_archive(tmp_path / "a", create=True), quiet_cfg)
        assert t.wait_idle()
        line = t.runs[-1].lateness
    assert s.status == "complete"
    m = re.search(r"lateness max (?P<max>[\d.]+) us, p99 (?P<p99>\d+) us, (?P<late>\d+) of (?P<count>\d+) samples over Ts/2", line)
    assert m, line
    code, out, err = cli("archive", "show", s.run_id, "--archive", tmp_path / "a", "--json")
    assert code == 0, err
    end = json.loads(out)["metadata"]["driver_end"]
    assert end["lateness_count"] == int(m["count"]) == n and end["late_samples"] == int(m["late"])
    assert end["p99_lateness_s"] * 1e6 == pytest.approx(float(m["p99"]), abs=0.5)  # the log prints whole microseconds
    assert 0 < end["p99_lateness_s"] <= end["max_lateness_s"] and end["deadline_misses"] <= end["late_samples"]


def test_unpaced_runs_go_as_fast_as_the_host_reads(c_target_binary):
    cfg = load_config()
    with CTarget(cfg) as t:
        m = measure_stream(cfg, target=t.target, horizon_s=4.0)
    assert m["status"] == "complete" and m["n_samples"] == 25000 and not m["realtime"]
    assert m["deadline_misses"] == 0 and m["max_lateness_s"] == 0.0
    assert m["samples_per_s"] > 10 * 5000  # well beyond real time


def test_the_bench_measures_the_c_target_or_says_why_not(tmp_path, c_target_binary, monkeypatch):
    """``twomass bench`` (twomass.bench.ctarget): the C target's stream rate (``--quick``: not its paced run); on a
    machine where it cannot be built, the reason and nothing else, never a failed bench."""
    cfg = load_config()
    nums = ctarget.c_target_numbers(cfg, quick=True, horizon_s=1.0)
    assert nums.keys() == {"c_target_stream_samples_per_s"} and nums["c_target_stream_samples_per_s"] > 10 * 5000
    with pytest.raises(ctarget.CTargetUnavailable, match=r"no C target sources at .* \(not a source checkout of twomass\)"):
        ctarget.build(target_dir=tmp_path)
    monkeypatch.setattr(ctarget, "c_compiler", lambda: None)
    assert ctarget.c_target_numbers(cfg) == {"c_target_error": "no C compiler (cc, gcc or clang) on this machine: the C target cannot be built"}


# --------------------------------------------------------------------------
# the whole campaign


@pytest.mark.slow
def test_a_campaign_through_the_c_target_matches_the_emulator_s_table_2(tmp_path, c_target_binary):
    """36 of 36 runs through the C target; Table 2 within 1 % of the same campaign through the emulator."""
    from twomass.drivers.rig.emulator import serve_process

    tables = {}
    with CTarget() as t:
        tables["c"] = _campaign(tmp_path / "c", t.target)
    with serve_process() as target:
        tables["emulator"] = _campaign(tmp_path / "emulator", target)
    assert tables["c"].keys() == tables["emulator"].keys() and len(tables["c"]) == 36  # 2 x 2 x 3 cells x 3 metrics
    worst = max(tables["c"], key=lambda cell: _rel(tables["c"][cell], tables["emulator"][cell]))
    for cell, v in tables["c"].items():
        assert _rel(v, tables["emulator"][cell]) < 0.01, (cell, v, tables["emulator"][cell])
    print(f"Table 2, C target vs emulator: largest relative difference {_rel(tables['c'][worst], tables['emulator'][worst]):.2e} at {worst}")


def _campaign(root: Path, target: str) -> dict:
    r = _twomass("campaign", "--driver", "rig", "--target", target, "--archive", root / "arch", "--out", root / "report",
                 "--json", timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    runs = open_archive(root / "arch").runs()
    assert len(runs) == 36 and (runs["status"] == "complete").all() and (runs["driver"] == "rig").all()
    out = json.loads(r.stdout)
    return _table_cells(out)


def _table_cells(out: dict) -> dict:
    """{(experiment, controller, metric, delay): value} of Table 2 as ``twomass campaign --json`` prints it."""
    cells = {}
    for c in out["report"]["cells"]:
        assert c["n"] == 3 and c["mean"] is not None, c
        cells[(c["experiment"], c["controller"], c["metric"], c["delay_factor"])] = c["mean"]
    return cells
