"""The C reference target's protocol behaviour, run against both targets where the emulator does the same
(``target_kind``: the parametrisation prepared for tests/test_rig.py): answers to bad frames, BUSY, the
silence timeout, STOP and ABORT, errors during a run, the watchdog and divergence, faults; and the C
target's safety: a SIGKILLed host, SIGTERM and SIGINT.  Real sockets on 127.0.0.1; every wait bounded.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.config import load_config
from twomass.drivers.rig import RigDriver
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, ping
from twomass.engine import execute
from twomass.errors import DriverError, RunAborted
from twomass.experiments import open_loop_plan, tracking_plan

from .conftest import ROOT
from .test_c_target_harness import (
    NO_NOISE,
    SHORT,
    CTarget,
    RawHost,
    build,
    cli_env,
    error_codes,
    overrides,
    rig_run,
    samples_of,
    sim_run,
    start_target,
    target_kind_fixture,  # noqa: F401 (the fixture target_kind)
)

N_FAULT = 2000
_sim, _rig, _overrides, _env = sim_run, rig_run, overrides, cli_env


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


def test_bad_frames_are_answered_per_the_spec_and_the_target_serves_on(target_kind, short_cfg, plan):
    with start_target(target_kind, short_cfg) as t:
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
            got = _session(t.target, *frames, hello=with_hello)
            assert error_codes(got) == codes, (frames, got)
            if words:
                assert words in got[-1].text, (words, got[-1])
        # a frame cut short (the host hangs up mid-frame): no answer, the target serves on
        assert error_codes(_session(t.target, hello[:9])) == []
        assert error_codes(_session(t.target, P.encode_message(load_message(plan), 1)[:1000], hello=True)) == []
        # the heartbeat is echoed unchanged outside a run
        got = _session(t.target, P.encode_message(P.Heartbeat(3, 1.5), 1), hello=True)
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
            got = _session(t.target, P.encode_message(bad, 1), hello=True)
            assert error_codes(got) == [P.ErrorCode.BAD_PLAN] and got[-1].text == words, got
        payload = bytearray(msg.encode())
        for offset, value, words in ((0, 0, "LOAD: n_samples = 0 outside [1, 2147483647]"),
                                     (8, 65, "LOAD: controller order 65 > 64"),
                                     (4, 2**20 + 1, "LOAD: delay of 1048577 samples > 1048576")):
            bad = bytearray(payload)
            bad[offset:offset + 4] = value.to_bytes(4, "little")
            got = _session(t.target, P.encode_frame(P.MsgType.LOAD, 1, bytes(bad)), hello=True)
            assert error_codes(got) == [P.ErrorCode.BAD_PLAN] and got[-1].text == words, got
        got = _session(t.target, P.encode_frame(P.MsgType.LOAD, 1, bytes(payload) + b"\0"), hello=True)
        assert error_codes(got) == [P.ErrorCode.BAD_MESSAGE] and "the layout for N = 15000, nc = " in got[-1].text
        # an unknown type on a live connection is ignored: it still loads and runs, to the end
        with RawHost(t.target) as h:
            h.send(P.Hello())
            h.send_raw(P.encode_frame(0xEE, 1, b""))
            h.send(load_message(plan))
            h.send(P.Start())
            got = h.messages(P.Done)
        assert error_codes(got) == [P.ErrorCode.UNKNOWN_TYPE] and got[-1].cause == P.Cause.COMPLETE
        assert samples_of(got) == plan.n_samples == got[-1].n_samples
        assert t.wait_idle()
        assert ping(t.target, short_cfg)["protocol_version"] == 1
        assert {c for c, _ in t.errors} >= {"BAD_FRAME", "BAD_VERSION", "TOO_LARGE", "UNKNOWN_TYPE", "BAD_STATE",
                                            "BAD_PLAN", "BAD_MESSAGE"}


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


def test_a_host_that_reconnects_at_once_is_not_told_busy(target_kind, short_cfg):
    with start_target(target_kind, short_cfg) as t:
        for _ in range(200):
            assert ping(t.target, short_cfg, count=1)["protocol_version"] == P.VERSION
        assert t.emulator.refused == 0


def test_silence_in_a_run_applies_the_safe_output_then_error_silence(target_kind, plan):
    cfg = load_config(overrides=_overrides(SHORT, {"link": {"silence_timeout_s": 0.3}, "rig": {"safe_output_V": 1.5}}))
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
        # outside a run: ERROR SILENCE and close, after the timeout
        with RawHost(t.target) as h:
            h.hello()
            t0 = time.monotonic()
            got = h.messages()
            dt = time.monotonic() - t0
        assert error_codes(got) == [P.ErrorCode.SILENCE] and 0.25 <= dt < 1.0


def test_stop_and_abort_in_and_outside_a_run(target_kind, short_cfg, plan):
    cfg = load_config(overrides=_overrides(SHORT, {"rig": {"safe_output_V": 0.5}}))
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
            assert 0 < samples_of(got) == done.n_samples < plan.n_samples and done.n_blocks == len([m for m in got if isinstance(m, P.Samples)])
        # outside a run: the plan is dropped, DONE with n = 0 confirms the safe output
        h.send(load_message(plan))
        h.messages(P.Ready)
        h.send(P.Stop(""))
        done = h.messages(P.Done)[-1]
        assert (done.cause, done.n_samples, done.safe_output, done.output_V, done.reason) == (P.Cause.HOST_STOP, 0, True, 0.5, "stopped by the host")
        h.send(P.Start())  # nothing loaded any more
        assert error_codes(h.messages(P.Error)) == [P.ErrorCode.BAD_STATE]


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


def test_watchdog_and_divergence_end_the_run_as_the_sim_driver_does(tmp_path, target_kind, quiet_cfg):
    # full voltage: the load swings past the stroke watchdog
    n = int(3.0 / quiet_cfg.rig.Ts_s)
    plan = open_loop_plan(quiet_cfg, np.full(n, quiet_cfg.rig.u_max_V), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    arch = open_archive(tmp_path / "a", create=True)
    with start_target(target_kind, quiet_cfg) as t:
        with pytest.raises(RunAborted, match="stroke watchdog"):
            execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        y, _, end = _sim(quiet_cfg, plan)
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
        _, _, end = _sim(quiet_cfg, huge)
        assert done.reason == end.reason and done.reason.startswith("diverged: non-finite command or measurement at sample 0")


def test_the_target_enforces_its_own_limits(c_target_binary, short_cfg, plan):
    strict = load_config(overrides=_overrides(SHORT, {"rig": {"u_max_V": 4.4, "y_min_m": -0.5, "y_max_m": 0.5}}))
    with CTarget(strict) as t:
        _, u, end = _rig(short_cfg, t.target, plan)
    assert end.status == "complete" and u.max() == 4.4 and u.min() >= 0.0
    assert _sim(short_cfg, plan)[1].max() > 4.4


# --------------------------------------------------------------------------
# faults: the host sees what it sees with the emulator


@pytest.mark.parametrize("kind,words,n_kept", [("drop-after", "lost the link", N_FAULT), ("stall-after", "stalled", N_FAULT),
                                               ("corrupt-after", "CRC mismatch", N_FAULT),
                                               ("bad-version", "protocol version mismatch", 0)])
def test_fault_aborts_the_run_and_the_target_serves_on(tmp_path, target_kind, quiet_cfg, ctrls, kind, words, n_kept):
    plan = tracking_plan(quiet_cfg, ctrls["fo"], 1.0, 1, 1)
    spec = kind if kind == "bad-version" else f"{kind}={N_FAULT}"
    arch = open_archive(tmp_path / "a", create=True)
    with start_target(target_kind, quiet_cfg, faults=[spec]) as t:
        t0 = time.monotonic()
        with pytest.raises(RunAborted) as ei:
            execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        assert time.monotonic() - t0 < 5.0
        msg = str(ei.value)
        assert words in msg and "\n" not in msg
        row = arch.runs().iloc[-1]
        assert row["status"] == "aborted" and words in row["reason"] and row["samples"] == n_kept
        if n_kept:
            y, _, _ = _sim(quiet_cfg, plan)
            assert np.max(np.abs(arch.samples(row["run_id"])["y_m"].to_numpy() - y[:n_kept])) <= 1e-12
        assert t.wait_idle() and t.emulator.output_V == quiet_cfg.rig.safe_output_V
        s = execute(plan, RigDriver(quiet_cfg, t.target), arch, quiet_cfg)
        assert s.status == "complete" and t.runs[-1].status == "complete"
        if kind == "stall-after":
            assert t.runs[0].cause == "host_abort" and t.runs[0].n_samples == N_FAULT and "safe output" in msg
        if kind == "drop-after":
            assert t.runs[0].cause == "target_fault" and not t.runs[0].done_sent


# --------------------------------------------------------------------------
# safety: a killed host, a stopped target


@pytest.mark.slow  # a twomass host process that designs a controller: ~7 s; CI runs it
def test_a_host_sigkilled_mid_run_leaves_the_target_serving_with_the_safe_output(tmp_path, c_target_binary):
    cfg = load_config(overrides={"rig": {"safe_output_V": 1.5}})
    toml = tmp_path / "safe.toml"
    toml.write_text("[rig]\nsafe_output_V = 1.5\n[link]\nreply_timeout_s = 1.0\n")
    with CTarget(config_paths=[toml], realtime=True) as t:
        host = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(toml), "run", "tracking", "--controller",
                                 "fo", "--delay", "1", "--reps", "1", "--driver", "rig", "--target", t.target,
                                 "--archive", str(tmp_path / "arch")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=_env(), cwd=ROOT)
        try:
            t.wait_for(r"run '.*' started \(realtime\)", timeout=120)
            time.sleep(0.5)  # 2500 samples into a 21 s run
            host.send_signal(signal.SIGKILL)
            host.wait(10)
        finally:
            if host.poll() is None:
                host.kill()
                host.wait()
        m = t.wait_for(r"run '.*' aborted \(link_lost\) after (\d+) of 105000 samples.*output at the safe 1.5 V; DONE not sent")
        assert 1000 < int(m.group(1)) < 105000
        assert t.wait_idle() and t.alive
        info = ping(t.target, cfg)["info"]  # the next host finds the safe output applied
        assert info["output_V"] == 1.5 and info["safe_output_V"] == 1.5
        quick = load_config(overrides=_overrides(SHORT, {"rig": {"safe_output_V": 1.5}}))
        plan = tracking_plan(quick, build_fo(quick), 1.0, 1, 1)
        _, _, end = _rig(quick, t.target, plan)
        assert end.status == "complete" and end.info["output_V"] == 1.5


def build_fo(cfg):
    from twomass.design import build_controller

    return build_controller(cfg, "fo")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_sigterm_and_sigint_end_the_run_with_the_safe_output_and_exit_0(c_target_binary, plan, sig):
    cfg = load_config(overrides=_overrides(SHORT, {"rig": {"safe_output_V": 2.0}}))
    t = CTarget(cfg, realtime=True)
    try:
        with RawHost(t.target, flags=P.HOST_FLAG_DONE_STATS) as h:
            h.hello()
            h.send(load_message(plan))
            h.send(P.Start())
            got = h.messages(P.Samples)
            t.proc.send_signal(sig)
            got += h.messages(P.Done)
            got += h.messages()  # then the target closes
        done = next(m for m in got if isinstance(m, P.Done))
        assert (done.cause, done.status, done.reason) == (P.Cause.TARGET_FAULT, P.DoneStatus.ABORTED, "target shut down")
        assert done.safe_output and done.output_V == 2.0 and samples_of(got) == done.n_samples < plan.n_samples
        assert t.proc.wait(10) == 0
        name = "SIGTERM" if sig == signal.SIGTERM else "SIGINT"
        assert t.log_lines()[-1] == f"stopped ({name}); output at the safe 2 V"
        assert "target shut down" in t.runs[-1].reason and t.stderr() == ""
    finally:
        t.close()


