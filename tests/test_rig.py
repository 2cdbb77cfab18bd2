"""Driver rig end to end against both targets over real sockets: the Python emulator (in this process or as
``twomass rig serve``) and the C reference target (target/, a process), the ``target_kind`` fixture.

The same plan over the link equals the in-process simulation; faults, the watchdog and divergence,
the target's limits, STOP and ABORT, the host's silence, bad input, BUSY, ping, the CLI, Ctrl-C and
the pacing of a 20 s run.  Where the two targets differ the test says why (the C target's sensor
noise comes from its own generator, it logs rather than counts in this process, its lateness is per
sample).  The C target's own tests (its build, configuration, signals, noise statistics) are in
tests/test_c_target*.py.  Every server binds 127.0.0.1 on an ephemeral port and is stopped by its
test; every wait is bounded.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.bench.link import measure_stream
from twomass.config import load_config
from twomass.drivers.rig import RigDriver
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, parse_target, ping
from twomass.drivers.rig.emulator import serve_process
from twomass.engine import execute
from twomass.errors import DriverError, InputError, RunAborted, Terminated
from twomass.experiments import disturbance_plan, open_loop_plan, tracking_plan
from twomass.status import RunStatus

from .conftest import ROOT, assert_one_line_error
from .test_c_target_harness import (
    NO_NOISE,
    SHORT,
    CTarget,
    RawHost,
    cli_env,
    error_codes,
    overrides,
    samples_of,
    sim_run,
    start_target,
    target_kind_fixture,  # noqa: F401 (the fixture target_kind)
    twomass_cli,
)

N_FAULT = 2000


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def quiet_cfg():
    """Short runs without sensor noise."""
    return load_config(overrides=overrides(SHORT, NO_NOISE))


@pytest.fixture(scope="module")
def plan(short_cfg, ctrls):
    return tracking_plan(short_cfg, ctrls["fo"], 1.0, 1, 1)


@pytest.fixture()
def emu(target_kind, short_cfg):
    """A target of ``target_kind`` on the short configuration (sensor noise on)."""
    with start_target(target_kind, short_cfg) as handle:
        yield handle


def _sim_cfg(target_kind: str, short_cfg, quiet_cfg):
    """The configuration on which a target's run is compared with ``--driver sim``'s.

    The emulator draws its sensor noise as the sim driver does (the same generator and seed), so with the noise
    on its runs equal sim's to the bit; the C target draws it from its own generator (docs/protocol.md 12), so its
    runs are compared with the noise off, to rounding (its noise's statistics: test_c_target.py)."""
    return short_cfg if target_kind == "emulator" else quiet_cfg


def _assert_sim_equal(target_kind: str, got: np.ndarray, want: np.ndarray, tol: float = 1e-12) -> None:
    """``got`` equals ``want`` to ``tol``; the emulator's to the bit (the C twin's ZOH matrices differ by an ulp)."""
    assert got.shape == want.shape and np.max(np.abs(got - want), initial=0.0) <= tol
    if target_kind == "emulator":
        assert np.array_equal(got, want)


# --------------------------------------------------------------------------
# (1) the same plan over the link equals the in-process simulation


@pytest.mark.parametrize("name,protocol", [("fo", "tracking"), ("hinf", "tracking"), ("hinf", "disturbance")])
def test_rig_run_equals_sim_run(tmp_path, target_kind, short_cfg, quiet_cfg, ctrls, name, protocol):
    cfg = _sim_cfg(target_kind, short_cfg, quiet_cfg)
    ctrl = ctrls[name]
    plan = tracking_plan(cfg, ctrl, 1.1, 2, 7) if protocol == "tracking" else disturbance_plan(cfg, ctrl, 1.0, 1, 3)
    arch = open_archive(tmp_path / "a", create=True)
    with start_target(target_kind, cfg) as t:
        s = execute(plan, RigDriver(cfg, t.target), arch, cfg)
        assert t.wait_idle() and t.runs[-1].status == "complete" and t.runs[-1].n_samples == plan.n_samples
    assert s.status == "complete"
    df, row = arch.samples(s.run_id), arch.row(s.run_id)
    assert row["driver"] == "rig" and row["status"] == "complete" and row["samples"] == plan.n_samples
    y, u, end = sim_run(cfg, plan)
    assert end.status == "complete"
    _assert_sim_equal(target_kind, df["y_m"].to_numpy(), y)
    _assert_sim_equal(target_kind, df["u_V"].to_numpy(), u)
    assert df["x1_m"].isna().all()  # a rig does not measure x1
    assert np.array_equal(df["r_m"].to_numpy(), plan.r_m) and np.array_equal(df["d_V"].to_numpy(), plan.d_V)
    assert np.ptp(y) > 1e-4
    meta = arch.metadata(s.run_id)
    assert meta["driver"] == "rig" and meta["driver_info"]["target"] == t.target
    assert meta["driver_end"]["safe_output"] is True and meta["driver_end"]["cause"] == "complete"


def test_open_loop_plan_over_the_link(target_kind, short_cfg, quiet_cfg):
    # identification runs open loop: no controller (order 0), the command is the plan's u_ff
    cfg = _sim_cfg(target_kind, short_cfg, quiet_cfg)
    n = 3000
    plan = open_loop_plan(cfg, 4.0 + 0.3 * np.sin(np.arange(n) * 2e-3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    with start_target(target_kind, cfg) as t:
        drv = RigDriver(cfg, t.target)
        drv.load(plan)
        bs = list(drv.run())
    y, u, _ = sim_run(cfg, plan)
    _assert_sim_equal(target_kind, np.concatenate([b.y_m for b in bs]), y)
    _assert_sim_equal(target_kind, np.concatenate([b.u_V for b in bs]), u)
    assert drv.end.status == "complete"


def test_the_target_runs_its_own_twin(target_kind, short_cfg, quiet_cfg, plan):
    # the target's [sim] truth differs from the host's: the "measured" run is the target twin's, not the host model's
    host_cfg = _sim_cfg(target_kind, short_cfg, quiet_cfg)
    truth = load_config(overrides=overrides(SHORT, {} if target_kind == "emulator" else NO_NOISE,
                                            {"sim": {"k_m": 1.15, "plant": {"k": 215.0}}}))
    with start_target(target_kind, truth) as other:
        drv = RigDriver(host_cfg, other.target)
        drv.load(plan)
        y = np.concatenate([b.y_m for b in drv.run()])
    y_target, _, _ = sim_run(truth, plan)
    y_host, _, _ = sim_run(host_cfg, plan)
    _assert_sim_equal(target_kind, y, y_target)
    assert np.max(np.abs(y - y_host)) > 1e-5


def test_many_plans_on_one_driver_and_batches_are_contiguous(short_cfg, ctrls, emu):
    drv = RigDriver(short_cfg, emu.target)
    for rep in (1, 2):
        p = tracking_plan(short_cfg, ctrls["fo"], 0.9, rep, rep)
        drv.load(p)
        k = 0
        for b in drv.run():
            assert b.k0 == k and len(b) > 0
            k += len(b)
        assert k == p.n_samples and drv.end.status == "complete"
        assert drv.end.info["blocks"] == -(-p.n_samples // 50)
    assert emu.wait_idle()
    assert [r.status for r in emu.runs] == ["complete", "complete"]


def test_dones_statistics_tail_reaches_the_run_end(target_kind, short_cfg):
    # the host asks for DONE's statistics tail (docs/protocol.md 8.1) and both targets send it: the emulator's
    # lateness values are per block (section 8, section 12), the C target's per sample; unpaced, there are none
    n = int(0.5 / short_cfg.rig.Ts_s)
    plan = open_loop_plan(short_cfg, np.full(n, 4.3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    for realtime in (True, False):
        with start_target(target_kind, short_cfg, realtime=realtime) as t:
            drv = RigDriver(short_cfg, t.target)
            drv.load(plan)
            assert sum(len(b) for b in drv.run()) == n and drv.end.status == "complete"
        assert drv.target_hello.flags & P.FLAG_DONE_STATS
        info = drv.end.info
        values = (info["blocks"] if target_kind == "emulator" else n) if realtime else 0
        assert info["lateness_count"] == values and info["deadline_misses"] <= info["late_samples"] <= values
        assert 0 <= info["p99_lateness_s"] <= info["max_lateness_s"] and (info["p99_lateness_s"] > 0) == realtime


# --------------------------------------------------------------------------
# (2) faults: a clear error, an aborted archived run with its partial samples, the target serves on


@pytest.mark.parametrize("kind,words,n_kept", [("drop-after", "lost the link", N_FAULT), ("stall-after", "stalled", N_FAULT),
                                               ("corrupt-after", "CRC mismatch", N_FAULT),
                                               ("bad-version", "protocol version mismatch", 0)])
def test_fault_aborts_archives_partial_run_and_the_target_serves_on(tmp_path, target_kind, quiet_cfg, ctrls, kind, words, n_kept):
    plan = tracking_plan(quiet_cfg, ctrls["fo"], 1.0, 1, 1)
    spec = kind if kind == "bad-version" else f"{kind}={N_FAULT}"
    arch = open_archive(tmp_path / "a", create=True)
    with start_target(target_kind, quiet_cfg, faults=[spec]) as t:
        t0 = time.monotonic()
        with pytest.raises(RunAborted) as ei:
            execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        assert time.monotonic() - t0 < 5.0  # bounded by [link] reply_timeout_s (0.5 s here)
        msg = str(ei.value)
        assert words in msg and "\n" not in msg and ei.value.status == "aborted"
        row = arch.runs().iloc[-1]
        assert row["status"] == "aborted" and words in row["reason"] and row["samples"] == n_kept < plan.n_samples
        if n_kept:
            df = arch.samples(row["run_id"])
            y, u, _ = sim_run(quiet_cfg, plan)
            assert np.array_equal(df["k"].to_numpy(), np.arange(n_kept))
            _assert_sim_equal(target_kind, df["y_m"].to_numpy(), y[:n_kept])
            _assert_sim_equal(target_kind, df["u_V"].to_numpy(), u[:n_kept])
        # the target made itself safe and keeps serving
        assert t.wait_idle() and t.emulator.output_V == quiet_cfg.rig.safe_output_V
        s = execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        assert s.status == "complete" and t.runs[-1].status == "complete"
        if kind == "stall-after":  # the stalled target still read the ABORT, answered DONE and went safe
            assert t.runs[0].cause == "host_abort" and t.runs[0].safe_output and t.runs[0].n_samples == N_FAULT
            assert "safe output" in msg
        if kind == "drop-after":
            assert t.runs[0].cause == "target_fault" and not t.runs[0].done_sent


def test_watchdog_and_divergence_end_the_run_as_the_sim_driver_does(tmp_path, target_kind, quiet_cfg):
    # full voltage: the load swings past the stroke watchdog.  Without sensor noise: the reason names the sample
    # and the value, which the C target's noise (its own generator) would make another
    n = int(3.0 / quiet_cfg.rig.Ts_s)
    plan = open_loop_plan(quiet_cfg, np.full(n, quiet_cfg.rig.u_max_V), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    arch = open_archive(tmp_path / "a", create=True)
    with start_target(target_kind, quiet_cfg) as t:
        with pytest.raises(RunAborted, match="stroke watchdog"):
            execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        y, _, end = sim_run(quiet_cfg, plan)
        row = arch.runs().iloc[-1]
        assert row["status"] == "aborted" and row["reason"] == end.reason and row["samples"] == y.size < n
        assert t.wait_idle() and t.runs[-1].cause == "watchdog" and t.emulator.output_V == quiet_cfg.rig.safe_output_V
        # a command that overflows: the sample is sent as computed, never applied, the run ends TARGET_FAULT
        huge = dataclasses.replace(plan, u_gain=1e308, u_ff_V=np.full(n, 1e10))
        with RawHost(t.target) as h:
            h.hello()
            h.send(load_message(huge))
            h.send(P.Start())
            got = h.messages(P.Done)
        done, (s,) = got[-1], [m for m in got if isinstance(m, P.Samples)]
        assert (done.status, done.cause, done.n_samples, done.safe_output) == (P.DoneStatus.ABORTED, P.Cause.TARGET_FAULT, 1, True)
        assert np.isinf(s.u_V[0]) and s.y_m[0] == 0.01
        _, _, end = sim_run(quiet_cfg, huge)
        assert done.reason == end.reason and done.reason.startswith("diverged: non-finite command or measurement at sample 0")


def test_target_enforces_its_own_limits(target_kind, short_cfg, plan):
    # the plan allows 0..10 V; a target whose amplifier stops at 4.4 V clamps to that
    strict = load_config(overrides=overrides(SHORT, {"rig": {"u_max_V": 4.4, "y_min_m": -0.5, "y_max_m": 0.5}}))
    with start_target(target_kind, strict) as t:
        drv = RigDriver(short_cfg, t.target)
        drv.load(plan)
        u = np.concatenate([b.u_V for b in drv.run()])
    assert drv.end.status == "complete" and u.max() == 4.4 and u.min() >= 0.0
    _, u_free, _ = sim_run(short_cfg, plan)
    assert u_free.max() > 4.4


def test_plan_for_another_sample_time_is_refused(tmp_path, short_cfg, ctrls, emu):
    slow = load_config(overrides=overrides(SHORT, {"rig": {"Ts_s": 1e-3}}))
    p = tracking_plan(slow, ctrls["fo"], 1.0, 1, 1)
    arch = open_archive(tmp_path / "a", create=True)
    # the host refuses a target of another Ts before it uploads (the target's own refusal of such a LOAD, BAD_PLAN,
    # is in test_bad_frames_are_answered_per_the_spec_and_the_target_serves_on)
    with pytest.raises(RunAborted, match=r"target 127\.0\.0\.1:\d+ runs at Ts = 0\.0002 s, this host's \[rig\] Ts_s is 0\.001 s"):
        execute(p, RigDriver(slow, emu.target), arch, slow)
    assert arch.runs().iloc[-1]["status"] == "aborted" and arch.runs().iloc[-1]["samples"] == 0
    assert emu.wait_idle() and "BAD_PLAN" not in {c for c, _ in emu.errors}


def test_unreachable_target_is_an_aborted_run(tmp_path, short_cfg, plan):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    arch = open_archive(tmp_path / "a", create=True)
    with pytest.raises(RunAborted, match=f"cannot reach target 127.0.0.1:{port}"):
        execute(plan, RigDriver(short_cfg, f"127.0.0.1:{port}"), arch, short_cfg)
    assert arch.runs().iloc[-1]["status"] == "aborted"


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_cli_unreachable_target_one_line_exit_2_nothing_archived(tmp_path, cli):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for args in (["run", "tracking", "--controller", "fo", "--reps", "1", "--delay", "1"], ["campaign"]):
        code, _out, err = cli(*args, "--driver", "rig", "--target", f"127.0.0.1:{port}", "--archive", tmp_path / "a")
        assert code == 2, err
        assert_one_line_error(err)
        assert f"127.0.0.1:{port}" in err
    assert not (tmp_path / "a").exists() or open_archive(tmp_path / "a").runs().empty


def test_stop_with_success_sends_stop(target_kind, short_cfg, plan):
    with start_target(target_kind, short_cfg, realtime=True) as t:
        drv = RigDriver(short_cfg, t.target)
        drv.load(plan)
        it = drv.run()
        got = sum(len(next(it)) for _ in range(3))
        drv.stop(success=True)
        assert drv.end.status == "aborted" and drv.end.info["cause"] == "host_stop" and drv.end.info["safe_output"]
        assert 0 < drv.end.n_samples < plan.n_samples and got <= drv.end.n_samples
        it.close()
        assert t.wait_idle()
        assert t.runs[-1].cause == "host_stop"


def test_stop_and_abort_in_and_outside_a_run(target_kind, plan):
    cfg = load_config(overrides=overrides(SHORT, {"rig": {"safe_output_V": 0.5}}))
    with start_target(target_kind, cfg, realtime=True) as t, RawHost(t.target) as h:
        h.hello()
        for msg, cause, said in ((P.Stop("enough"), P.Cause.HOST_STOP, "stopped by the host: enough"),
                                 (P.Abort("the host failed"), P.Cause.HOST_ABORT, "aborted by the host: the host failed")):
            h.send(load_message(plan))  # several LOAD/START cycles on one connection
            assert isinstance(h.messages(P.Ready)[-1], P.Ready)
            h.send(P.Start())
            got = h.messages(P.Samples)
            time.sleep(0.1)
            h.send(msg)
            got += h.messages(P.Done)
            done = got[-1]
            assert isinstance(done, P.Done) and done.cause == cause and done.status == P.DoneStatus.ABORTED
            assert done.reason == said and done.safe_output and done.output_V == 0.5 and done.realtime
            assert 0 < samples_of(got) == done.n_samples < plan.n_samples
            assert done.n_blocks == len([m for m in got if isinstance(m, P.Samples)])
        # outside a run: the plan is dropped, DONE with n = 0 confirms the safe output
        h.send(load_message(plan))
        h.messages(P.Ready)
        h.send(P.Stop(""))
        done = h.messages(P.Done)[-1]
        assert (done.cause, done.n_samples, done.safe_output, done.output_V, done.reason) == (P.Cause.HOST_STOP, 0, True, 0.5, "stopped by the host")
        h.send(P.Start())  # nothing loaded any more
        assert error_codes(h.messages(P.Error)) == [P.ErrorCode.BAD_STATE]


def test_parse_target():
    assert parse_target("127.0.0.1:7700") == ("127.0.0.1", 7700)
    assert parse_target("[::1]:80") == ("::1", 80)
    for bad in ("nonsense", "host:", ":80", "h:0", "h:70000", "h:x"):
        with pytest.raises(InputError, match="HOST:PORT"):
            parse_target(bad)


def test_done_status_is_the_archive_status_on_the_wire():
    ended = [RunStatus.COMPLETE, RunStatus.ABORTED, RunStatus.FAILED]
    assert [int(P.DoneStatus.of(s)) for s in ended] == [0, 1, 2]
    assert [P.DoneStatus.run_status(P.DoneStatus.of(s)) for s in ended] == ended
    assert P.DoneStatus.run_status(7) is RunStatus.FAILED  # a code from a newer target (the host refuses its DONE: test_rig_host_checks.py)
    with pytest.raises(ValueError, match="running"):
        P.DoneStatus.of(RunStatus.RUNNING)
    done = P.Done.decode(P.Done(1, int(P.Cause.WATCHDOG), True, False, 5, 0, 1, 0.0, 0.0, 0.1).encode())
    assert done.run_status is RunStatus.ABORTED and done.status == P.DoneStatus.ABORTED


# --------------------------------------------------------------------------
# (3) host silence: the target applies the safe output on its own and aborts


def test_silence_in_a_run_applies_the_safe_output_then_error_silence(target_kind, plan):
    cfg = load_config(overrides=overrides(SHORT, {"link": {"silence_timeout_s": 0.3}, "rig": {"safe_output_V": 1.5}}))
    with start_target(target_kind, cfg, realtime=True) as t:
        with RawHost(t.target) as h:
            h.hello()
            h.send(load_message(plan))
            assert isinstance(h.messages(P.Ready)[-1], P.Ready)
            t0 = time.monotonic()
            h.send(P.Start())  # ... and then the host says nothing more
            got = h.messages(P.Done)
            dt = time.monotonic() - t0
            got += h.messages()  # the rest, until the target hangs up
        done = next(m for m in got if isinstance(m, P.Done))
        assert error_codes(got) == [P.ErrorCode.SILENCE] and isinstance(got[-1], P.Error)
        assert got[-1].text == "no frame from the host for 0.3 s; closing"
        assert 0.3 <= dt < 1.0
        assert (done.status, done.cause, done.safe_output, done.output_V) == (P.DoneStatus.ABORTED, P.Cause.HOST_SILENCE, True, 1.5)
        assert done.reason == "host silent for more than 0.3 s: safe output applied"
        assert 0 < samples_of(got) == done.n_samples < plan.n_samples
        assert t.wait_idle() and t.emulator.output_V == 1.5 and t.runs[-1].cause == "host_silence"
        assert t.runs[-1].output_V == 1.5
        # outside a run: ERROR SILENCE and close, after the timeout
        with RawHost(t.target) as h:
            h.hello()
            t0 = time.monotonic()
            got = h.messages()
            dt = time.monotonic() - t0
        assert error_codes(got) == [P.ErrorCode.SILENCE] and 0.25 <= dt < 1.0


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_heartbeats_keep_a_paced_run_alive(target_kind, plan):
    cfg = load_config(overrides=overrides(SHORT, {"link": {"silence_timeout_s": 0.5}}))
    with start_target(target_kind, cfg, realtime=True) as t:
        drv = RigDriver(cfg, t.target)
        drv.load(plan)
        t0 = time.monotonic()
        n = sum(len(b) for b in drv.run())
        dt = time.monotonic() - t0
    assert n == plan.n_samples and drv.end.status == "complete"
    assert plan.duration_s <= dt < plan.duration_s + 1.0  # paced at Ts
    info = drv.end.info
    assert info["realtime"] and info["heartbeats"] >= int(plan.duration_s / cfg.link.heartbeat_s) - 1
    assert info["blocks"] == plan.n_samples // 50 and info["max_lateness_s"] > 0


# --------------------------------------------------------------------------
# (4) robustness of a live target: garbage, oversized headers, unknown types, wrong versions, bad plans, BUSY


def _session(target: str, *frames: bytes, hello: bool = False, timeout: float = 2.0) -> list:
    with RawHost(target, timeout=timeout) as h:
        try:
            if hello:
                h.send(P.Hello())
            for f in frames:
                h.send_raw(f)
            h.sock.shutdown(socket.SHUT_WR)
        except OSError:  # the target hung up on a bad frame before the rest was sent
            pass
        return h.messages()


def test_bad_frames_are_answered_per_the_spec_and_the_target_serves_on(short_cfg, plan, emu):
    hello = P.encode_message(P.Hello(), 0)
    cases = [
        ((b"GET / HTTP/1.1\r\n\r\n",), False, [P.ErrorCode.BAD_FRAME], "bad magic byte 0x47"),
        ((b"TM\x07" + bytes(13),), False, [P.ErrorCode.BAD_VERSION], "peer speaks protocol version 7"),
        ((b"TM\x01\x02" + bytes(4) + (2**32 - 1).to_bytes(4, "little") + bytes(4),), False, [P.ErrorCode.TOO_LARGE],
         "frame of 4294967295 bytes exceeds the limit of 33554432 bytes"),
        ((b"TM\x01\x02" + bytes(4) + (P.MAX_PAYLOAD + 1).to_bytes(4, "little") + bytes(4),), False,
         [P.ErrorCode.TOO_LARGE], "exceeds the limit"),
        ((hello[:-1] + bytes([hello[-1] ^ 1]),), False, [P.ErrorCode.BAD_FRAME], "CRC mismatch"),
        ((P.encode_frame(0x5A, 0, b"xyz"),), False, [P.ErrorCode.UNKNOWN_TYPE], "unknown message type 0x5a"),
        ((P.encode_message(P.Start(), 0),), False, [P.ErrorCode.BAD_STATE], "expected HELLO first, got START"),
        ((P.encode_frame(P.MsgType.HELLO, 0, P.Hello(version=9).encode()),), False, [P.ErrorCode.BAD_VERSION],
         "the host asked for 9"),
        ((P.encode_frame(P.MsgType.HELLO, 0, b"\x01\x00"),), False, [P.ErrorCode.BAD_MESSAGE],
         "HELLO: payload too short (2 bytes)"),
        ((P.encode_message(P.Start(), 1),), True, [P.ErrorCode.BAD_STATE], "START not allowed in state idle"),
        ((P.encode_frame(P.MsgType.START, 1, b"\0" * 5),), True, [P.ErrorCode.BAD_MESSAGE],
         "START: 1 unexpected trailing bytes"),
        ((P.encode_frame(P.MsgType.LOAD, 1, b"\x01\x02"),), True, [P.ErrorCode.BAD_MESSAGE],
         "LOAD: payload too short (2 bytes)"),
        ((P.encode_message(P.Hello(), 5),), True, [P.ErrorCode.BAD_FRAME], "frame sequence gap: expected 1, got 5"),
        ((P.encode_message(P.Hello(), 1),), True, [P.ErrorCode.BAD_STATE], "HELLO not allowed in state idle"),
        ((P.encode_message(P.Ready(1, 0, 1, 0, 0.0), 1),), True, [P.ErrorCode.BAD_STATE], "READY not allowed"),
        ((P.encode_frame(P.MsgType.SAMPLES, 1, b"\0" * 9),), True, [P.ErrorCode.BAD_MESSAGE],
         "SAMPLES: 9 bytes do not hold 0 samples"),
        ((P.encode_message(P.Error(7, "hi"), 1), P.encode_message(P.Heartbeat(3, 1.5), 2)), True, [], ""),
    ]
    for frames, with_hello, codes, words in cases:
        got = _session(emu.target, *frames, hello=with_hello)
        assert error_codes(got) == codes, (frames, got)
        if words:
            assert words in got[-1].text, (words, got[-1])
    # a frame cut short (the host hangs up mid-frame): no answer, the target serves on
    assert error_codes(_session(emu.target, hello[:9])) == []
    assert error_codes(_session(emu.target, P.encode_message(load_message(plan), 1)[:1000], hello=True)) == []
    # the heartbeat is echoed unchanged outside a run
    got = _session(emu.target, P.encode_message(P.Heartbeat(3, 1.5), 1), hello=True)
    assert [(m.counter, m.t_s) for m in got if isinstance(m, P.Heartbeat)] == [(3, 1.5)]
    # plans: non-finite, flags, Ts, limits, the protocol's bounds
    msg = load_message(plan)
    r = plan.r_m.copy()
    r[10] = np.nan
    refused = [
        (dataclasses.replace(msg, r_m=r), "plan refused: r_m has non-finite entries"),
        (dataclasses.replace(msg, u_gain=math.inf, flags=3), "plan refused: u_gain is not finite; unknown LOAD flags 0x00000003"),
        (dataclasses.replace(msg, Ts_s=1e-3), "plan refused: plan Ts = 0.001 s, this target runs at Ts = 0.0002 s"),
        (dataclasses.replace(msg, u_min_V=20.0, u_max_V=30.0), "plan refused: the plan's limits do not overlap the target's"),
        (dataclasses.replace(msg, y_min_m=1.0, y_max_m=0.0), "plan refused: y_min_m must be < y_max_m"),
        (dataclasses.replace(msg, jitter_amplitude_V=-1.0), "plan refused: jitter_amplitude_V must be >= 0"),
    ]
    for bad, words in refused:
        got = _session(emu.target, P.encode_message(bad, 1), hello=True)
        assert error_codes(got) == [P.ErrorCode.BAD_PLAN] and got[-1].text == words, got
    payload = bytearray(msg.encode())
    for offset, value, words in ((0, 0, "LOAD: n_samples = 0 outside [1, 2147483647]"),
                                 (8, 65, "LOAD: controller order 65 > 64"),
                                 (4, 2**20 + 1, "LOAD: delay of 1048577 samples > 1048576")):
        bad = bytearray(payload)
        bad[offset:offset + 4] = value.to_bytes(4, "little")
        got = _session(emu.target, P.encode_frame(P.MsgType.LOAD, 1, bytes(bad)), hello=True)
        assert error_codes(got) == [P.ErrorCode.BAD_PLAN] and got[-1].text == words, got
    got = _session(emu.target, P.encode_frame(P.MsgType.LOAD, 1, bytes(payload) + b"\0"), hello=True)
    assert error_codes(got) == [P.ErrorCode.BAD_MESSAGE] and "the layout for N = 15000, nc = " in got[-1].text
    # an unknown type on a live connection is ignored: it still loads and runs, to the end
    with RawHost(emu.target) as h:
        h.send(P.Hello())
        h.send_raw(P.encode_frame(0xEE, 1, b""))
        h.send(load_message(plan))
        h.send(P.Start())
        got = h.messages(P.Done)
    assert error_codes(got) == [P.ErrorCode.UNKNOWN_TYPE] and got[-1].cause == P.Cause.COMPLETE
    assert samples_of(got) == plan.n_samples == got[-1].n_samples
    assert emu.wait_idle()
    assert ping(emu.target, short_cfg)["protocol_version"] == 1
    assert {c for c, _ in emu.errors} >= {"BAD_FRAME", "BAD_VERSION", "TOO_LARGE", "UNKNOWN_TYPE", "BAD_STATE",
                                          "BAD_PLAN", "BAD_MESSAGE"}


def test_a_load_refused_with_bad_plan_while_decoding_leaves_no_plan_loaded(short_cfg, plan, emu):
    # docs/protocol.md, LOAD: a LOAD refused with BAD_PLAN leaves no plan loaded, also when its header's N, nc or nd
    # is out of bounds (both targets refused those while decoding the payload and kept the plan loaded before);
    # one refused with BAD_MESSAGE (a wrong size) leaves the state as it was
    payload = load_message(plan).encode()
    order_65 = bytearray(payload)
    order_65[8:12] = (P.MAX_ORDER + 1).to_bytes(4, "little")
    with RawHost(emu.target, timeout=2.0) as h:
        h.hello()
        for bad, code, then in ((payload + b"\0", P.ErrorCode.BAD_MESSAGE, P.Done), (bytes(order_65), P.ErrorCode.BAD_PLAN, P.Error)):
            h.send(load_message(plan))
            assert isinstance(h.messages(P.Ready)[-1], P.Ready)
            h.send_raw(P.encode_frame(P.MsgType.LOAD, h.seq, bad))
            assert error_codes(h.messages(P.Error)) == [code]
            h.send(P.Start())
            got = h.messages(then)
            assert isinstance(got[-1], then), (code, got[-3:])
        assert got[-1].code == P.ErrorCode.BAD_STATE and got[-1].text == "START not allowed in state idle"


def test_a_label_of_invalid_utf8_is_sized_by_its_byte_count(target_kind, plan, emu):
    # docs/protocol.md, transport: a str's count alone gives its size; invalid UTF-8 in it is shown replaced, not
    # refused (the emulator sized the label by its replaced text and refused such a LOAD as BAD_MESSAGE)
    good = load_message(plan)
    fixed = good.encode()[:P.Load.size(0, 0) - 2 - 8 * 2]  # the fixed part: the LOAD of nothing less its label, D
    raw = b"tracking/\xff/1"
    payload = fixed + len(raw).to_bytes(2, "little") + raw + good.encode()[len(fixed) + 2 + len(good.label.encode()):]
    msg = P.Load.decode(payload)
    assert msg.label == "tracking/\ufffd/1" and len(payload) == P.Load.size(plan.n_samples, msg.order, good.label) - len(good.label) + len(raw)
    assert np.array_equal(msg.r_m, plan.r_m) and msg.nc == good.nc
    for wrong in (payload[:-1], payload + b"\0"):
        with pytest.raises(P.ProtocolError) as ei:
            P.Load.decode(wrong)
        assert ei.value.code == P.ErrorCode.BAD_MESSAGE
    with RawHost(emu.target) as h:
        h.hello()
        h.send_raw(P.encode_frame(P.MsgType.LOAD, h.seq, payload))
        ready = h.messages(P.Ready)[-1]
        assert isinstance(ready, P.Ready) and ready.load_crc32 == zlib.crc32(payload)
        h.send(P.Start())
        assert h.messages(P.Done)[-1].cause == P.Cause.COMPLETE
    assert emu.wait_idle()
    shown = "?" if target_kind == "c" else "\ufffd"  # the C target's log replaces a bad byte with '?', Python with U+FFFD
    assert emu.runs[-1].label == f"tracking/{shown}/1"


@pytest.mark.slow  # 1 s per target, waiting for BUSY on 2 cores: CI runs it
def test_a_second_host_is_told_busy_and_the_first_runs_on(target_kind, short_cfg):
    n = int(1.0 / short_cfg.rig.Ts_s)  # a paced 1 s run, open loop
    plan = open_loop_plan(short_cfg, np.full(n, 4.3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    with start_target(target_kind, short_cfg, realtime=True) as t:
        drv = RigDriver(short_cfg, t.target)
        drv.load(plan)
        it = drv.run()
        first = next(it)
        with RawHost(t.target) as second:
            got = second.messages()  # one frame, then the target hangs up
        assert [(type(m), m.code, m.text) for m in got] == [(P.Error, P.ErrorCode.BUSY, "target busy: another host is connected")]
        assert second.frames[0].seq == 0
        with pytest.raises(DriverError, match="BUSY"):
            RigDriver(short_cfg, t.target).load(plan)
        n = len(first) + sum(len(b) for b in it)
        assert drv.end.status == "complete" and n >= plan.n_samples
        assert t.wait_idle() and t.emulator.refused == 2


def test_a_host_that_reconnects_at_once_is_not_told_busy(emu, short_cfg):
    # One connection per run: the host closes and connects again at once (a ping,
    # then the run).  The target must take the old host's end before the new host;
    # CI once saw BUSY here (about 2 % of back-to-back connects before the fix).
    for _ in range(300):
        assert ping(emu.target, short_cfg, count=1)["protocol_version"] == P.VERSION
    assert emu.emulator.refused == 0


def test_a_host_that_reconnects_at_once_after_a_large_upload_is_not_told_busy(short_cfg, emu):
    # docs/protocol.md, transport: before a target tells a waiting host BUSY it reads what is pending on the current
    # connection; the emulator read once (1 MB), so a host that uploaded more, closed and reconnected at once was told
    # BUSY (about half the time); the C target reads until nothing is left
    n = 200_000  # a 4.8 MB LOAD (40 s)
    big = P.Load.zeros(n, 0, Ts_s=short_cfg.rig.Ts_s, u_gain=1.0, u_min_V=0.0, u_max_V=10.0, y_min_m=-1.0, y_max_m=1.0)
    for _ in range(10):
        with RawHost(emu.target) as h:
            h.send(P.Hello())
            h.send(big)
        assert ping(emu.target, short_cfg, count=1)["protocol_version"] == P.VERSION
    assert emu.wait_idle() and emu.emulator.refused == 0


def test_a_bad_frame_or_an_out_of_state_frame_during_a_run(target_kind, short_cfg, plan):
    with start_target(target_kind, short_cfg, realtime=True) as t:
        for bad, code, closes in ((b"garbage!" * 4, P.ErrorCode.BAD_FRAME, True),
                                  ("load", P.ErrorCode.BAD_STATE, False),
                                  ("short-heartbeat", P.ErrorCode.BAD_MESSAGE, False)):
            with RawHost(t.target) as h:
                h.hello()
                h.send(load_message(plan))
                h.send(P.Start())
                got = h.messages(P.Samples)
                if bad == "load":
                    h.send(load_message(plan))
                elif bad == "short-heartbeat":
                    h.send_raw(P.encode_frame(P.MsgType.HEARTBEAT, h.seq, b"\0\0"))
                else:
                    h.send_raw(bad)
                got += h.messages(P.Error)
                done = next(m for m in got if isinstance(m, P.Done))
                assert done.cause == P.Cause.PROTOCOL and done.safe_output and error_codes(got) == [code]
                assert got.index(done) < len(got) - 1 and isinstance(got[-1], P.Error)  # DONE, then ERROR
                assert samples_of(got) == done.n_samples
                if not closes:  # the connection stays: another run (paced: stopped before the silence timeout)
                    h.send(load_message(plan))
                    h.send(P.Start())
                    assert samples_of(h.messages(P.Samples)) > 0
                    h.send(P.Stop())
                    assert h.messages(P.Done)[-1].cause == P.Cause.HOST_STOP
            assert t.wait_idle()
        assert ping(t.target, short_cfg)["protocol_version"] == 1


# --------------------------------------------------------------------------
# ping, measurement


def test_ping_and_measure(target_kind, short_cfg, emu):
    r = ping(emu.target, short_cfg, count=5)
    assert r["protocol_version"] == 1 and r["simulated"] and not r["realtime"]
    assert r["Ts_s"] == short_cfg.rig.Ts_s and len(r["rtt_s"]) == 5 and 0 < r["rtt_min_s"] < 0.1
    if target_kind == "emulator":  # in this process, of its Config: the configuration's digest
        assert r["info"]["config_digest"] == short_cfg.digest()
    else:  # a process started with --config FILE (the harness's file of short_cfg): the files it read
        assert r["info"]["config_sources"] == [emu.cmd[emu.cmd.index("--config") + 1]]
    m = measure_stream(short_cfg, target=emu.target, horizon_s=1.0)
    assert m["status"] == "complete" and m["n_samples"] == 10000
    assert m["samples_per_s"] > 10 * 5000  # well beyond real time when the target does not pace


# --------------------------------------------------------------------------
# the CLI: the target as a real process (`twomass rig serve` or target/twomass-target), `twomass run --driver rig`,
# `twomass rig ping`


@contextlib.contextmanager
def _target_process(target_kind: str, log: Path, *args: str) -> Iterator[str]:
    """The target of ``target_kind`` as a process of its own with command-line ``args`` (both take the same), its
    log in ``log`` (also after it stopped): ``twomass rig serve`` or target/twomass-target; yields its HOST:PORT."""
    if target_kind == "emulator":
        with serve_process(args=args, log=log) as target:
            yield target
        return
    t = CTarget(args=args)
    try:
        yield t.target
    finally:
        t.close()
        log.write_text(t.log())


def _wait_running(t: Any, target_kind: str, k: int, host: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until the paced run on ``t`` is ``k`` samples in.  The emulator in this process counts them (``live``); the C
    target, a process, logs the start of a run: ``k`` samples of a paced run are ``k Ts`` after that line."""
    if target_kind == "c":
        t.wait_for(r"run '.*' started \(realtime\)", timeout=timeout)
        time.sleep(k * t.cfg.rig.Ts_s)
        return
    end = time.monotonic() + timeout
    while t.emulator.live.get("k", 0) < k and time.monotonic() < end and host.poll() is None:
        time.sleep(0.02)
    assert t.emulator.live.get("k", 0) >= k, "the run never started"


def _short_toml(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text("[protocol.tracking]\nhorizon_s = 2.0\n[link]\nreply_timeout_s = 0.5\n")
    return p


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_cli_run_against_a_faulty_target_process(tmp_path, target_kind):
    toml = _short_toml(tmp_path)
    with _target_process(target_kind, tmp_path / "target.log", "--fault", "drop-after=3000") as target:
        r = twomass_cli("--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                        "--driver", "rig", "--target", target, "--archive", tmp_path / "arch", timeout=120)
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
        assert len(errors) == 1, r.stderr
        assert "did not complete" in errors[0] and "lost the link to target" in errors[0]
        # the target serves on: ping it through the CLI
        p = twomass_cli("rig", "ping", "--target", target, "--json", timeout=30)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["protocol_version"] == 1
    log = (tmp_path / "target.log").read_text()
    assert "injected fault drop-after=3000" in log and "Traceback" not in log
    runs = open_archive(tmp_path / "arch").runs()
    assert list(runs["status"]) == ["aborted"] and list(runs["driver"]) == ["rig"]
    assert runs["samples"].iloc[0] == 3000 and "connection closed by the target" in runs["reason"].iloc[0]


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_cli_ctrl_c_aborts_the_target_and_archives(tmp_path, target_kind, short_cfg):
    # a 31 s run (155 000 samples), interrupted 0.4 s in: on a loaded machine the run must not end
    # on its own before this process gets to send the signal
    toml = tmp_path / "long.toml"
    toml.write_text("[protocol.tracking]\nhorizon_s = 30.0\n[link]\nreply_timeout_s = 0.5\n")
    with start_target(target_kind, short_cfg, realtime=True) as t:
        # Ctrl-C as on a terminal: a shell's background job (how CI may run us) has SIGINT ignored, and a
        # child inherits an ignored signal; a handled one is reset to the default in the child
        old_sigint = signal.signal(signal.SIGINT, signal.default_int_handler)
        proc = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(toml), "run", "tracking", "--controller", "fo",
                                 "--delay", "1", "--reps", "1", "--driver", "rig", "--target", t.target,
                                 "--archive", str(tmp_path / "arch")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=cli_env(), cwd=ROOT)
        signal.signal(signal.SIGINT, old_sigint)
        try:
            _wait_running(t, target_kind, 2000, proc)
            assert proc.poll() is None, "the host ended before it was interrupted"
            proc.send_signal(signal.SIGINT)
            _out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 130, err
        errors = [ln for ln in err.splitlines() if ln.startswith("error")]
        assert errors == ["error: interrupted"] and "Traceback" not in err, err
        assert t.wait_idle()
        rec = t.runs[-1]
        assert rec.cause == "host_abort" and rec.reason == "aborted by the host: host interrupted (Ctrl-C)" and rec.safe_output
    runs = open_archive(tmp_path / "arch").runs()
    assert list(runs["status"]) == ["aborted"] and "interrupted" in runs["reason"].iloc[0]
    assert 0 < runs["samples"].iloc[0] < 155_000


@pytest.mark.parametrize(("exc", "said"), [(KeyboardInterrupt(), "host interrupted (Ctrl-C)"),
                                           (Terminated(), "host terminated (SIGTERM)"),
                                           (Terminated("interrupted (Ctrl-C)"), "host interrupted (Ctrl-C)")],  # a pool worker's SIGINT
                         ids=["ctrl-c", "sigterm", "worker-ctrl-c"])
def test_an_interrupted_host_tells_the_target_why(target_kind, short_cfg, plan, exc, said):
    """Ctrl-C and SIGTERM (Terminated, a KeyboardInterrupt) both ABORT the run on the target, each named as it is."""
    with start_target(target_kind, short_cfg, realtime=True) as t:  # paced: the run is still going when the host is interrupted
        drv = RigDriver(short_cfg, t.target)
        drv.load(plan)
        batches = drv.run()
        assert next(batches).k0 == 0
        with pytest.raises(type(exc)):
            batches.throw(exc)  # raised where the engine consumes the samples
        assert t.wait_idle()
        rec = t.runs[-1]
    assert rec.status == "aborted" and rec.cause == "host_abort" and rec.safe_output
    assert rec.reason == f"aborted by the host: {said}"
    assert 0 < rec.n_samples < plan.n_samples


@pytest.mark.parametrize(("exc", "said"), [(KeyboardInterrupt(), "host interrupted (Ctrl-C)"),
                                           (Terminated(), "host terminated (SIGTERM)")], ids=["ctrl-c", "sigterm"])
def test_an_interrupt_in_the_engine_between_batches_names_itself_to_the_target(tmp_path, target_kind, short_cfg, plan, exc, said):
    """Ctrl-C lands in the engine (archiving a batch) more often than in the driver's wait on a loaded machine:
    the target is still told what happened, not 'the host ended the run'."""
    calls = []

    def progress(k: int, n: int) -> None:
        calls.append(k)
        if len(calls) == 2:
            raise exc

    with start_target(target_kind, short_cfg, realtime=True) as t:
        with pytest.raises(type(exc)):
            execute(plan, RigDriver(short_cfg, t.target), open_archive(tmp_path / "a", create=True), short_cfg, progress=progress)
        assert t.wait_idle()
        rec = t.runs[-1]
    assert rec.status == "aborted" and rec.cause == "host_abort" and rec.safe_output
    assert rec.reason == f"aborted by the host: {said}"
    runs = open_archive(tmp_path / "a").runs()
    assert list(runs["status"]) == ["aborted"]


def test_cli_ping(cli, target_kind, emu):
    name = "twomass-emulator" if target_kind == "emulator" else "twomass-target"  # the name in its HELLO
    code, out, err = cli("rig", "ping", "--target", emu.target)
    assert code == 0, err
    assert f"target {emu.target}: protocol v1, {name}" in out and "round trip" in out
    code, out, err = cli("rig", "ping", "--target", emu.target, "--json", "--count", "2")
    assert code == 0 and len(json.loads(out)["rtt_s"]) == 2
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, out, err = cli("rig", "ping", "--target", f"127.0.0.1:{port}")
    assert code == 2
    assert_one_line_error(err)
    assert "cannot reach target" in err
    code, out, err = cli("rig", "ping", "--target", "nohost")
    assert code == 2 and "HOST:PORT" in err
    # a bad-input sweep found these: an undecodable host crashed in the idna codec, a huge count hung
    code, out, err = cli("rig", "ping", "--target", "\udcff:7700")
    assert code == 2 and "not a valid host name" in err
    assert_one_line_error(err)
    code, out, err = cli("rig", "ping", "--target", emu.target, "--count", "1000000000")
    assert code == 2 and "--count must be in 1..1000" in err
    assert_one_line_error(err)


def test_cli_serve_refuses_bad_options(cli):
    # `twomass rig serve`'s own command line (the C target's flags: test_c_target.py, BAD_FLAGS)
    code, _, err = cli("rig", "serve", "--block-ms", "1e12")  # a frame the host would count as a stall
    assert code == 2 and "block length must be in (0, link.silence_timeout_s" in err
    assert_one_line_error(err)
    code, _, err = cli("rig", "serve", "--fault", "explode")
    assert code == 2 and "unknown fault 'explode'" in err
    assert_one_line_error(err)
    code, _, err = cli("rig", "serve", "--fault", "drop-after=x")
    assert code == 2 and "drop-after=N" in err
    assert_one_line_error(err)
    with socket.socket() as busy:  # the port is taken
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        code, _, err = cli("rig", "serve", "--port", busy.getsockname()[1])
    assert code == 2 and "cannot listen on 127.0.0.1:" in err
    assert_one_line_error(err)


# --------------------------------------------------------------------------
# speed


@pytest.mark.slow
def test_realtime_20s_run_is_paced_and_keeps_its_deadlines(target_kind):
    # The target is its own process, as on the rig.  What this checks is that the run is paced (20 s for 20 s of
    # samples, not the 0.1 s of an unpaced run) and that the lateness statistics are complete and consistent; it
    # does not time the machine.  A broken pacer misses nearly all its deadlines, so up to half may be missed
    # here: the emulator's deadline is one 10 ms block (docs/protocol.md 8), the C target's one sample, Ts =
    # 0.2 ms (section 8.1), and every stall of a virtual machine longer than Ts makes samples late.  On this
    # shared 2-core VM a run beside CI's other tests had 12.8 % of its samples late (SCHED_FIFO granted); a quiet
    # run has a few per mille.  The figures to quote come from `twomass bench` on a quiet machine.
    cfg = load_config()
    with tempfile.TemporaryDirectory() as td, _target_process(target_kind, Path(td) / "target.log", "--realtime") as target:
        m = measure_stream(cfg, target=target, horizon_s=19.0)
    deadlines = 2000 if target_kind == "emulator" else 100000  # blocks of 10 ms, or samples
    allowed = 0.5
    assert m["status"] == "complete" and m["n_samples"] == 100000 and m["realtime"]
    assert m["blocks"] == 2000 and m["lateness_count"] == deadlines and m["deadline_misses"] <= allowed * deadlines, m
    assert m["late_samples"] >= m["deadline_misses"] and 0 < m["p99_lateness_s"] <= m["max_lateness_s"]
    assert 20.0 <= m["run_s"] < 21.0  # paced at Ts: 100000 samples take 20 s, not the 0.1 s of an unpaced run
    assert m["host_busy_fraction"] < 0.5  # the host keeps up with room to spare
