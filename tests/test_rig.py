"""Driver rig end to end: real sockets to the target emulator (threads and processes), faults, safety, the CLI.

Every server binds 127.0.0.1 on an ephemeral port and is stopped by its test;
every wait is bounded.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Self

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.bench.link import measure_stream
from twomass.config import load_config
from twomass.drivers.rig import RigDriver, start_emulator
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, parse_target, ping
from twomass.drivers.sim import SimDriver
from twomass.engine import execute
from twomass.errors import DriverError, InputError, RunAborted, Terminated
from twomass.experiments import disturbance_plan, open_loop_plan, tracking_plan
from twomass.status import RunStatus

from .conftest import ROOT, assert_one_line_error
from .test_c_target_harness import RawHost as SpecHost
from .test_c_target_harness import (
    error_codes,
    start_target,
    target_kind_fixture,  # noqa: F401 (the fixture target_kind)
)

SHORT = {"protocol": {"tracking": {"horizon_s": 2.0}, "disturbance": {"start_s": 0.5, "horizon_s": 1.5}},
         "link": {"reply_timeout_s": 0.5}}
N_FAULT = 2000


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def plan(short_cfg, ctrls):
    return tracking_plan(short_cfg, ctrls["fo"], 1.0, 1, 1)


@pytest.fixture()
def emu(short_cfg):
    with start_emulator(short_cfg) as handle:
        yield handle


def _sim(cfg, plan):
    drv = SimDriver(cfg)
    drv.load(plan)
    bs = list(drv.run())
    return np.concatenate([b.y_m for b in bs]), np.concatenate([b.u_V for b in bs]), drv.end


def _archived(arch, run_id):
    return arch.samples(run_id), arch.row(run_id)


# --------------------------------------------------------------------------
# (1) the same plan over the link equals the in-process simulation


@pytest.mark.parametrize("name,protocol", [("fo", "tracking"), ("hinf", "tracking"), ("hinf", "disturbance")])
def test_rig_run_equals_sim_run(tmp_path, short_cfg, ctrls, emu, name, protocol):
    ctrl = ctrls[name]
    plan = tracking_plan(short_cfg, ctrl, 1.1, 2, 7) if protocol == "tracking" else disturbance_plan(short_cfg, ctrl, 1.0, 1, 3)
    arch = open_archive(tmp_path / "a", create=True)
    s = execute(plan, RigDriver(short_cfg, emu.target), arch, short_cfg)
    assert s.status == "complete"
    df, row = _archived(arch, s.run_id)
    assert row["driver"] == "rig" and row["status"] == "complete" and row["samples"] == plan.n_samples
    y, u, end = _sim(short_cfg, plan)
    assert end.status == "complete"
    assert np.max(np.abs(df["y_m"].to_numpy() - y)) <= 1e-12
    assert np.max(np.abs(df["u_V"].to_numpy() - u)) <= 1e-12
    assert np.array_equal(df["y_m"].to_numpy(), y)  # in fact to the bit
    assert df["x1_m"].isna().all()  # a rig does not measure x1
    assert np.array_equal(df["r_m"].to_numpy(), plan.r_m) and np.array_equal(df["d_V"].to_numpy(), plan.d_V)
    assert np.ptp(y) > 1e-4
    meta = arch.metadata(s.run_id)
    assert meta["driver"] == "rig" and meta["driver_info"]["target"] == emu.target
    assert meta["driver_end"]["safe_output"] is True and meta["driver_end"]["cause"] == "complete"
    assert emu.runs[-1].status == "complete" and emu.runs[-1].n_samples == plan.n_samples


def test_open_loop_plan_over_the_link(short_cfg, emu):
    # identification runs open loop: no controller (order 0), the command is the plan's u_ff
    n = 3000
    plan = open_loop_plan(short_cfg, 4.0 + 0.3 * np.sin(np.arange(n) * 2e-3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    drv = RigDriver(short_cfg, emu.target)
    drv.load(plan)
    bs = list(drv.run())
    y, u, _ = _sim(short_cfg, plan)
    assert np.array_equal(np.concatenate([b.y_m for b in bs]), y)
    assert np.array_equal(np.concatenate([b.u_V for b in bs]), u)
    assert drv.end.status == "complete"


def test_the_target_runs_its_own_twin(short_cfg, plan):
    # the emulator's [sim] truth differs from the host's: the "measured" run is the target twin's, not the host model's
    truth = load_config(overrides={**SHORT, "sim": {"k_m": 1.15, "plant": {"k": 215.0}}})
    with start_emulator(truth) as other:
        drv = RigDriver(short_cfg, other.target)
        drv.load(plan)
        y = np.concatenate([b.y_m for b in drv.run()])
    y_target, _, _ = _sim(truth, plan)
    y_host, _, _ = _sim(short_cfg, plan)
    assert np.array_equal(y, y_target)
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
    assert [r.status for r in emu.runs] == ["complete", "complete"]


# --------------------------------------------------------------------------
# (2) faults: a clear error, an aborted archived run with its partial samples, the emulator serves on


FAULTS = [
    ("drop-after", "lost the link", N_FAULT),
    ("stall-after", "stalled", N_FAULT),
    ("corrupt-after", "CRC mismatch", N_FAULT),
    ("bad-version", "protocol version mismatch", 0),
]


@pytest.mark.parametrize("kind,words,n_kept", FAULTS)
def test_fault_aborts_archives_partial_run_and_emulator_serves_on(tmp_path, short_cfg, plan, kind, words, n_kept):
    spec = kind if kind == "bad-version" else f"{kind}={N_FAULT}"
    arch = open_archive(tmp_path / "a", create=True)
    with start_emulator(short_cfg, faults=[spec]) as emu:
        t0 = time.monotonic()
        with pytest.raises(RunAborted) as ei:
            execute(plan, RigDriver(short_cfg, emu.target), arch, short_cfg)
        assert time.monotonic() - t0 < 5.0  # bounded by [link] reply_timeout_s (0.5 s here)
        msg = str(ei.value)
        assert words in msg and "\n" not in msg and ei.value.status == "aborted"
        row = arch.runs().iloc[-1]
        assert row["status"] == "aborted" and words in row["reason"]
        assert row["samples"] == n_kept and row["samples"] < plan.n_samples
        if n_kept:
            df = arch.samples(row["run_id"])
            y, u, _ = _sim(short_cfg, plan)
            assert np.array_equal(df["k"].to_numpy(), np.arange(n_kept))
            assert np.array_equal(df["y_m"].to_numpy(), y[:n_kept]) and np.array_equal(df["u_V"].to_numpy(), u[:n_kept])
        # the target made itself safe and keeps serving
        assert emu.emulator.output_V == short_cfg.rig.safe_output_V
        assert emu.wait_idle()
        s = execute(plan, RigDriver(short_cfg, emu.target), arch, short_cfg)
        assert s.status == "complete" and emu.runs[-1].status == "complete"
    if kind == "stall-after":  # the stalled target still read the ABORT, answered DONE and went safe
        assert emu.runs[0].cause == "host_abort" and emu.runs[0].safe_output and emu.runs[0].n_samples == N_FAULT
        assert "safe output" in msg
    if kind == "drop-after":
        assert emu.runs[0].cause == "target_fault" and not emu.runs[0].done_sent


def test_watchdog_over_the_link_matches_sim(tmp_path, cfg, emu):
    # full voltage: the load swings past the stroke watchdog; the target aborts, as the sim driver does
    n = int(3.0 / cfg.rig.Ts_s)
    plan = open_loop_plan(cfg, np.full(n, cfg.rig.u_max_V), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    arch = open_archive(tmp_path / "a", create=True)
    with pytest.raises(RunAborted, match="stroke watchdog"):
        execute(plan, RigDriver(cfg, emu.target), arch, cfg)
    y, _, end = _sim(cfg, plan)
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and row["reason"] == end.reason and row["samples"] == y.size < n
    assert emu.runs[-1].cause == "watchdog" and emu.runs[-1].output_V == cfg.rig.safe_output_V


def test_target_enforces_its_own_limits(short_cfg, plan):
    # the plan allows 0..10 V; a target whose amplifier stops at 4.4 V clamps to that
    strict = load_config(overrides={**SHORT, "rig": {"u_max_V": 4.4, "y_min_m": -0.5, "y_max_m": 0.5}})
    with start_emulator(strict) as emu:
        drv = RigDriver(short_cfg, emu.target)
        drv.load(plan)
        u = np.concatenate([b.u_V for b in drv.run()])
    assert u.max() == 4.4 and u.min() >= 0.0
    _, u_free, _ = _sim(short_cfg, plan)
    assert u_free.max() > 4.4


def test_plan_for_another_sample_time_is_refused(tmp_path, short_cfg, ctrls, emu):
    slow = load_config(overrides={**SHORT, "rig": {"Ts_s": 1e-3}})
    p = tracking_plan(slow, ctrls["fo"], 1.0, 1, 1)
    arch = open_archive(tmp_path / "a", create=True)
    # the host refuses a target of another Ts before it uploads (the target's own refusal of such a LOAD, BAD_PLAN,
    # is in test_c_target_protocol.py's bad frames)
    with pytest.raises(RunAborted, match=r"target 127\.0\.0\.1:\d+ runs at Ts = 0\.0002 s, this host's \[rig\] Ts_s is 0\.001 s"):
        execute(p, RigDriver(slow, emu.target), arch, slow)
    assert arch.runs().iloc[-1]["status"] == "aborted" and arch.runs().iloc[-1]["samples"] == 0
    assert "BAD_PLAN" not in {c for c, _ in emu.errors}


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


def test_stop_with_success_sends_stop(short_cfg, plan):
    with start_emulator(short_cfg, realtime=True) as emu:
        drv = RigDriver(short_cfg, emu.target)
        drv.load(plan)
        it = drv.run()
        got = sum(len(next(it)) for _ in range(3))
        drv.stop(success=True)
        assert drv.end.status == "aborted" and drv.end.info["cause"] == "host_stop" and drv.end.info["safe_output"]
        assert 0 < drv.end.n_samples < plan.n_samples and got <= drv.end.n_samples
        it.close()
        assert emu.wait_idle()
    assert emu.runs[-1].cause == "host_stop"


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
    assert P.DoneStatus.run_status(7) is RunStatus.FAILED  # a code from a newer target
    with pytest.raises(ValueError, match="running"):
        P.DoneStatus.of(RunStatus.RUNNING)
    done = P.Done.decode(P.Done(1, int(P.Cause.WATCHDOG), True, False, 5, 0, 1, 0.0, 0.0, 0.1).encode())
    assert done.run_status is RunStatus.ABORTED and done.status == P.DoneStatus.ABORTED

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
# (4) host silence: the target applies the safe output on its own and aborts


class RawHost:
    """A hand-written host on a plain socket (to misbehave on purpose)."""

    def __init__(self, target: str, timeout: float = 5.0) -> None:
        host, port = parse_target(target)
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.dec = P.FrameDecoder()
        self.seq = 0
        self.timeout = timeout

    def send(self, msg) -> None:
        self.send_raw(P.encode_message(msg, self.seq))

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)
        self.seq += 1

    def messages(self, until=None, timeout: float | None = None) -> list:
        """Messages until one of type ``until`` (or EOF / the timeout)."""
        end = time.monotonic() + (timeout or self.timeout)
        got = []
        while time.monotonic() < end:
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                data = self.sock.recv(1 << 16)
            except (TimeoutError, ConnectionResetError):
                break
            if not data:
                break
            got += [P.decode_message(f) for f in self.dec.feed(data)]
            if until is not None and any(isinstance(m, until) for m in got):
                break
        return got

    def close(self) -> None:
        self.sock.close()


def test_host_silence_applies_the_safe_output_and_aborts(short_cfg, plan):
    cfg = load_config(overrides={**SHORT, "link": {"silence_timeout_s": 0.3}, "rig": {"safe_output_V": 1.5}})
    with start_emulator(cfg, realtime=True) as emu:
        h = RawHost(emu.target)
        h.send(P.Hello())
        assert isinstance(h.messages(P.Hello)[-1], P.Hello)
        h.send(load_message(plan))
        assert isinstance(h.messages(P.Ready)[-1], P.Ready)
        t0 = time.monotonic()
        h.send(P.Start())  # ... and then the host says nothing more
        got = h.messages(P.Done)
        dt = time.monotonic() - t0
        got += h.messages()  # the rest, until the target hangs up
        h.close()
        done = next(m for m in got if isinstance(m, P.Done))
        assert _error_codes(got) == [P.ErrorCode.SILENCE]  # and then the target hangs up
        assert 0.3 <= dt < 1.0
        assert done.status == P.DoneStatus.ABORTED and done.cause == P.Cause.HOST_SILENCE
        assert done.safe_output and done.output_V == 1.5
        n = sum(len(m) for m in got if isinstance(m, P.Samples))
        assert 0 < n == done.n_samples < plan.n_samples
        rec = emu.runs[-1]
        assert rec.cause == "host_silence" and rec.output_V == 1.5 and "silent" in rec.reason
        assert emu.wait_idle()
        assert emu.emulator.output_V == 1.5


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_heartbeats_keep_a_paced_run_alive(short_cfg, plan):
    cfg = load_config(overrides={**SHORT, "link": {"silence_timeout_s": 0.5}})
    with start_emulator(cfg, realtime=True) as emu:
        drv = RigDriver(cfg, emu.target)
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
# (3) robustness of a live emulator: garbage, oversized headers, unknown types, wrong versions, bad plans


def _error_codes(msgs) -> list[int]:
    return [m.code for m in msgs if isinstance(m, P.Error)]


def test_live_emulator_refuses_bad_input_and_keeps_serving(short_cfg, plan, emu):
    def session(*frames: bytes, hello: bool = False) -> list:
        h = RawHost(emu.target, timeout=2.0)
        try:
            if hello:
                h.send(P.Hello())
            for f in frames:
                h.send_raw(f)
            h.sock.shutdown(socket.SHUT_WR)
            return h.messages()
        finally:
            h.close()

    assert _error_codes(session(b"GET / HTTP/1.1\r\n\r\n")) == [P.ErrorCode.BAD_FRAME]
    assert _error_codes(session(b"TM\x07" + bytes(13))) == [P.ErrorCode.BAD_VERSION]
    oversized = b"TM\x01\x02\x00\x00\x00\x00" + (2**32 - 1).to_bytes(4, "little") + bytes(4)
    assert _error_codes(session(oversized)) == [P.ErrorCode.TOO_LARGE]
    bad_crc = bytearray(P.encode_message(P.Hello(), 0))
    bad_crc[-1] ^= 1
    assert _error_codes(session(bytes(bad_crc))) == [P.ErrorCode.BAD_FRAME]
    assert _error_codes(session(P.encode_frame(0x5A, 0, b"xyz"))) == [P.ErrorCode.UNKNOWN_TYPE]
    assert _error_codes(session(P.encode_message(P.Start(), 0))) == [P.ErrorCode.BAD_STATE]  # before HELLO
    assert _error_codes(session(P.encode_frame(P.MsgType.HELLO, 0, P.Hello(version=9).encode()))) == [P.ErrorCode.BAD_VERSION]
    assert _error_codes(session(P.encode_message(P.Start(), 1), hello=True)) == [P.ErrorCode.BAD_STATE]
    assert _error_codes(session(P.encode_frame(P.MsgType.LOAD, 1, b"\x01\x02"), hello=True)) == [P.ErrorCode.BAD_MESSAGE]
    assert _error_codes(session(P.encode_message(P.Hello(), 5), hello=True)) == [P.ErrorCode.BAD_FRAME]  # seq gap
    r = plan.r_m.copy()
    r[10] = np.nan
    nan_plan = dataclasses.replace(load_message(plan), r_m=r)
    got = session(P.encode_message(nan_plan, 1), hello=True)
    assert _error_codes(got) == [P.ErrorCode.BAD_PLAN] and "r_m has non-finite entries" in got[-1].text
    # unknown types are ignored on a live connection: it still loads and runs
    h = RawHost(emu.target)
    h.send(P.Hello())
    h.send_raw(P.encode_frame(0xEE, 1, b""))
    h.send(load_message(plan))
    h.send(P.Start())
    got = h.messages(P.Done)
    h.close()
    assert _error_codes(got) == [P.ErrorCode.UNKNOWN_TYPE] and got[-1].cause == P.Cause.COMPLETE
    assert emu.wait_idle()
    assert ping(emu.target, short_cfg)["protocol_version"] == 1
    assert {c for c, _ in emu.errors} >= {"BAD_FRAME", "BAD_VERSION", "TOO_LARGE", "UNKNOWN_TYPE", "BAD_STATE", "BAD_PLAN", "BAD_MESSAGE"}


def test_a_load_refused_with_bad_plan_while_decoding_leaves_no_plan_loaded(target_kind, short_cfg, plan):
    # docs/protocol.md, LOAD: a LOAD refused with BAD_PLAN leaves no plan loaded, also when its header's N, nc or nd
    # is out of bounds (the emulator refused those while decoding the payload and kept the plan loaded before);
    # one refused with BAD_MESSAGE (a wrong size) leaves the state as it was
    payload = load_message(plan).encode()
    order_65 = bytearray(payload)
    order_65[8:12] = (P.MAX_ORDER + 1).to_bytes(4, "little")
    with start_target(target_kind, short_cfg) as t, SpecHost(t.target, timeout=2.0) as h:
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


def test_a_label_of_invalid_utf8_is_sized_by_its_byte_count(target_kind, short_cfg, plan):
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
    with start_target(target_kind, short_cfg) as t, SpecHost(t.target) as h:
        h.hello()
        h.send_raw(P.encode_frame(P.MsgType.LOAD, h.seq, payload))
        ready = h.messages(P.Ready)[-1]
        assert isinstance(ready, P.Ready) and ready.load_crc32 == zlib.crc32(payload)
        h.send(P.Start())
        assert h.messages(P.Done)[-1].cause == P.Cause.COMPLETE
        assert t.wait_idle()
        shown = "?" if target_kind == "c" else "\ufffd"  # the C target's log replaces a bad byte with '?', Python with U+FFFD
        assert t.runs[-1].label == f"tracking/{shown}/1"


def test_a_host_that_reconnects_at_once_after_a_large_upload_is_not_told_busy(target_kind, short_cfg):
    # docs/protocol.md, transport: before a target tells a waiting host BUSY it reads what is pending on the current
    # connection; the emulator read once (1 MB), so a host that uploaded more, closed and reconnected at once was told
    # BUSY (about half the time); the C target reads until nothing is left
    n = 200_000  # a 4.8 MB LOAD (40 s)
    big = P.Load.zeros(n, 0, Ts_s=short_cfg.rig.Ts_s, u_gain=1.0, u_min_V=0.0, u_max_V=10.0, y_min_m=-1.0, y_max_m=1.0)
    with start_target(target_kind, short_cfg) as t:
        for _ in range(10):
            with SpecHost(t.target) as h:
                h.send(P.Hello())
                h.send(big)
            assert ping(t.target, short_cfg, count=1)["protocol_version"] == P.VERSION
        assert t.wait_idle() and t.emulator.refused == 0


def test_a_second_host_is_told_busy(short_cfg, plan):
    with start_emulator(short_cfg, realtime=True) as emu:
        drv = RigDriver(short_cfg, emu.target)
        drv.load(plan)
        it = drv.run()
        next(it)
        with pytest.raises(DriverError, match="BUSY"):
            RigDriver(short_cfg, emu.target).load(plan)
        drv.stop()
        it.close()
        assert emu.wait_idle()
        assert emu.emulator.refused == 1 and emu.runs[-1].cause == "host_abort"


def test_a_host_that_reconnects_at_once_is_not_told_busy(emu, short_cfg):
    # One connection per run: the host closes and connects again at once (a ping,
    # then the run).  The target must take the old host's end before the new host;
    # CI once saw BUSY here (about 2 % of back-to-back connects before the fix).
    for _ in range(300):
        assert ping(emu.target, short_cfg, count=1)["protocol_version"] == P.VERSION
    assert emu.emulator.refused == 0


def test_bad_stream_during_a_run_aborts_it_safely(short_cfg, plan):
    with start_emulator(short_cfg, realtime=True) as emu:
        h = RawHost(emu.target)
        h.send(P.Hello())
        h.send(load_message(plan))
        h.send(P.Start())
        h.messages(P.Samples)
        h.send_raw(b"garbage!" * 4)
        got = h.messages()
        h.close()
        done = next(m for m in got if isinstance(m, P.Done))
        assert done.cause == P.Cause.PROTOCOL and done.safe_output
        assert _error_codes(got) == [P.ErrorCode.BAD_FRAME]
        assert emu.wait_idle()
        assert ping(emu.target, short_cfg)["protocol_version"] == 1


# --------------------------------------------------------------------------
# ping, measurement


def test_ping_and_measure(short_cfg, emu):
    r = ping(emu.target, short_cfg, count=5)
    assert r["protocol_version"] == 1 and r["simulated"] and not r["realtime"]
    assert r["Ts_s"] == short_cfg.rig.Ts_s and len(r["rtt_s"]) == 5 and 0 < r["rtt_min_s"] < 0.1
    assert r["info"]["config_digest"] == short_cfg.digest()
    m = measure_stream(short_cfg, target=emu.target, horizon_s=1.0)
    assert m["status"] == "complete" and m["n_samples"] == 10000
    assert m["samples_per_s"] > 10 * 5000  # well beyond real time when the target does not pace


# --------------------------------------------------------------------------
# the CLI: `twomass rig serve` as a real process, `twomass run --driver rig`, `twomass rig ping`


def _env() -> dict:
    e = dict(os.environ)
    e.pop("TWOMASS_DEBUG", None)
    return e


class Serve:
    """``twomass rig serve --port 0`` as a process; reads the port it prints."""

    def __init__(self, *args: str, timeout: float = 60.0) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "twomass", "rig", "serve", "--port", "0", "--idle-exit", "60", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
        line = self._readline(timeout)
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert m, line + self.proc.stderr.read()
        self.target = f"127.0.0.1:{m.group(1)}"
        self.out: list[str] = [line]

    def _readline(self, timeout: float) -> str:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            if not sel.select(timeout):
                raise AssertionError("twomass rig serve printed nothing")
            return self.proc.stdout.readline()
        finally:
            sel.close()

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return "".join(self.out) + out + err

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _short_toml(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text("[protocol.tracking]\nhorizon_s = 2.0\n[link]\nreply_timeout_s = 0.5\n")
    return p


def _twomass(*args, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "twomass", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=_env(), cwd=ROOT)


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_cli_run_against_a_faulty_emulator_process(tmp_path):
    toml = _short_toml(tmp_path)
    with Serve("--fault", "drop-after=3000") as srv:
        r = _twomass("--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                     "--driver", "rig", "--target", srv.target, "--archive", tmp_path / "arch")
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
        assert len(errors) == 1, r.stderr
        assert "did not complete" in errors[0] and "lost the link to target" in errors[0]
        # the emulator serves on: ping it through the CLI
        p = _twomass("rig", "ping", "--target", srv.target, "--json", timeout=30)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["protocol_version"] == 1
        log = srv.stop()
    assert "injected fault drop-after=3000" in log and "Traceback" not in log
    runs = open_archive(tmp_path / "arch").runs()
    assert list(runs["status"]) == ["aborted"] and list(runs["driver"]) == ["rig"]
    assert runs["samples"].iloc[0] == 3000 and "connection closed by the target" in runs["reason"].iloc[0]


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_cli_ctrl_c_aborts_the_target_and_archives(tmp_path, short_cfg):
    # a 31 s run (155 000 samples), interrupted 0.4 s in: on a loaded machine the run must not end
    # on its own before this process gets to send the signal
    toml = tmp_path / "long.toml"
    toml.write_text("[protocol.tracking]\nhorizon_s = 30.0\n[link]\nreply_timeout_s = 0.5\n")
    with start_emulator(short_cfg, realtime=True) as emu:
        # Ctrl-C as on a terminal: a shell's background job (how CI may run us) has SIGINT ignored, and a
        # child inherits an ignored signal; a handled one is reset to the default in the child
        old_sigint = signal.signal(signal.SIGINT, signal.default_int_handler)
        proc = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(toml), "run", "tracking", "--controller", "fo",
                                 "--delay", "1", "--reps", "1", "--driver", "rig", "--target", emu.target,
                                 "--archive", str(tmp_path / "arch")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
        signal.signal(signal.SIGINT, old_sigint)
        try:
            end = time.monotonic() + 60
            while emu.emulator.live.get("k", 0) < 2000 and time.monotonic() < end and proc.poll() is None:
                time.sleep(0.02)
            assert emu.emulator.live.get("k", 0) >= 2000, "the run never started"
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
        assert emu.wait_idle()
        rec = emu.runs[-1]
        assert rec.cause == "host_abort" and rec.reason == "aborted by the host: host interrupted (Ctrl-C)" and rec.safe_output
    runs = open_archive(tmp_path / "arch").runs()
    assert list(runs["status"]) == ["aborted"] and "interrupted" in runs["reason"].iloc[0]
    assert 0 < runs["samples"].iloc[0] < 155_000


@pytest.mark.parametrize(("exc", "said"), [(KeyboardInterrupt(), "host interrupted (Ctrl-C)"),
                                           (Terminated(), "host terminated (SIGTERM)"),
                                           (Terminated("interrupted (Ctrl-C)"), "host interrupted (Ctrl-C)")],  # a pool worker's SIGINT
                         ids=["ctrl-c", "sigterm", "worker-ctrl-c"])
def test_an_interrupted_host_tells_the_target_why(short_cfg, plan, exc, said):
    """Ctrl-C and SIGTERM (Terminated, a KeyboardInterrupt) both ABORT the run on the target, each named as it is."""
    with start_emulator(short_cfg, realtime=True) as emu:  # paced: the run is still going when the host is interrupted
        drv = RigDriver(short_cfg, emu.target)
        drv.load(plan)
        batches = drv.run()
        assert next(batches).k0 == 0
        with pytest.raises(type(exc)):
            batches.throw(exc)  # raised where the engine consumes the samples
        assert emu.wait_idle()
        rec = emu.runs[-1]
    assert rec.status == "aborted" and rec.cause == "host_abort" and rec.safe_output
    assert rec.reason == f"aborted by the host: {said}"
    assert 0 < rec.n_samples < plan.n_samples


@pytest.mark.parametrize(("exc", "said"), [(KeyboardInterrupt(), "host interrupted (Ctrl-C)"),
                                           (Terminated(), "host terminated (SIGTERM)")], ids=["ctrl-c", "sigterm"])
def test_an_interrupt_in_the_engine_between_batches_names_itself_to_the_target(tmp_path, short_cfg, plan, exc, said):
    """Ctrl-C lands in the engine (archiving a batch) more often than in the driver's wait on a loaded machine:
    the target is still told what happened, not 'the host ended the run'."""
    from twomass.engine import execute

    calls = []

    def progress(k: int, n: int) -> None:
        calls.append(k)
        if len(calls) == 2:
            raise exc

    with start_emulator(short_cfg, realtime=True) as emu:
        with pytest.raises(type(exc)):
            execute(plan, RigDriver(short_cfg, emu.target), open_archive(tmp_path / "a", create=True), short_cfg, progress=progress)
        assert emu.wait_idle()
        rec = emu.runs[-1]
    assert rec.status == "aborted" and rec.cause == "host_abort" and rec.safe_output
    assert rec.reason == f"aborted by the host: {said}"
    runs = open_archive(tmp_path / "a").runs()
    assert list(runs["status"]) == ["aborted"]


def test_cli_ping(cli, emu):
    code, out, err = cli("rig", "ping", "--target", emu.target)
    assert code == 0, err
    assert f"target {emu.target}: protocol v1, twomass-emulator" in out and "round trip" in out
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
def test_realtime_20s_run_is_paced_and_keeps_its_deadlines():
    # The target is its own process, as on the rig; a deadline is one 10 ms block. The emulator's own work per
    # block is well under 1 ms, but in a virtual machine select() has been seen waking up to ~15 ms late now and
    # then (with SCHED_FIFO, on an idle machine), so this test allows 1 % of the blocks late: a broken pacer
    # misses nearly all of them. The zero-miss figure for the notes comes from `twomass bench`, which prints
    # the misses of a 20 s realtime run; a timed assertion of zero would flake on a busy CI machine.
    cfg = load_config()
    with Serve("--realtime") as srv:
        m = measure_stream(cfg, target=srv.target, horizon_s=19.0)
    assert m["status"] == "complete" and m["n_samples"] == 100000 and m["realtime"]
    assert m["blocks"] == 2000 and m["deadline_misses"] <= 20, m
    assert 20.0 <= m["run_s"] < 21.0  # paced at Ts: 100000 samples take 20 s, not the 0.1 s of an unpaced run
    assert m["host_busy_fraction"] < 0.5  # the host keeps up with room to spare
