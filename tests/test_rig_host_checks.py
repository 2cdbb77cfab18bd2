"""What the host (driver ``rig``) checks of a target's word, against a fake target over a real socket (issue 21).

A target is not trusted to say a run is complete: the host archives a run ``complete`` only if it received
exactly the plan's samples and the target's DONE says complete; a HELLO whose ``Ts_s`` is not a usable
sample time or not the configuration's, and a DONE with a status or cause the protocol does not define,
are refused.  :class:`FakeTarget` speaks the frames with :mod:`twomass.drivers.rig.protocol`'s encoders and
says what each test scripts; every wait is bounded.
"""

from __future__ import annotations

import math
import socket
import threading
import zlib
from collections.abc import Callable
from typing import Self

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.config import load_config
from twomass.drivers.rig import RigDriver
from twomass.drivers.rig import protocol as P
from twomass.engine import execute
from twomass.errors import RunAborted
from twomass.experiments import open_loop_plan

N = 2500  # samples of the plan (0.5 s: longer than its delay)
BLOCK = 50


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides={"link": {"reply_timeout_s": 0.5}})


@pytest.fixture(scope="module")
def plan(cfg):
    return open_loop_plan(cfg, np.full(N, 4.3), (0.01, 0.0, 0.01, 0.0), "identify-eigen")


def target_hello(Ts_s: float = 2e-4, flags: int = P.FLAG_SIMULATED) -> P.Hello:
    return P.Hello(role=P.ROLE_TARGET, flags=flags, Ts_s=Ts_s, name="fake target", info="{}")


def samples(load: P.Load, k0: int, k1: int) -> list[P.Samples]:
    """SAMPLES frames for ``k0 .. k1-1`` that a host takes: the plan's r and d echoed, y = r, u = 4 V."""
    return [P.Samples(k, load.r_m[k:min(k + BLOCK, k1)], load.r_m[k:min(k + BLOCK, k1)], np.full(min(BLOCK, k1 - k), 4.0),
                      load.d_V[k:min(k + BLOCK, k1)]) for k in range(k0, k1, BLOCK)]


def done(n: int, status: int = P.DoneStatus.COMPLETE, cause: int = P.Cause.COMPLETE, reason: str = "",
         stats: tuple = ()) -> P.Done:
    return P.Done(int(status), int(cause), True, False, n, 0, -(-n // BLOCK), 0.0, 0.0, n * 2e-4, reason, *stats)


class FakeTarget:
    """One host connection served by script: ``hello`` answers HELLO, READY (echoing the LOAD) answers LOAD, the
    messages ``run(load)`` answer START; STOP or ABORT get a DONE (n = 0).  ``received`` is what the host sent."""

    def __init__(self, run: Callable[[P.Load], list], hello: P.Hello | None = None) -> None:
        self.hello = hello or target_hello()
        self.run = run
        self.received: list = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(10.0)
        self.target = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self._listener.accept()
        except OSError:
            return
        dec, seq, load = P.FrameDecoder(), 0, None
        with conn:
            conn.settimeout(10.0)
            try:
                while data := conn.recv(1 << 20):
                    for fr in dec.feed(data):
                        msg = P.decode_message(fr)
                        self.received.append(msg)
                        out: list = []
                        if isinstance(msg, P.Hello):
                            out = [self.hello]
                        elif isinstance(msg, P.Load):
                            load = msg
                            out = [P.Ready(msg.n_samples, msg.delay_samples, BLOCK, zlib.crc32(fr.payload), msg.duration_s)]
                        elif isinstance(msg, P.Start):
                            assert load is not None
                            out = self.run(load)
                        elif isinstance(msg, (P.Stop, P.Abort)):
                            out = [done(0, P.DoneStatus.ABORTED, P.Cause.HOST_ABORT, "aborted by the host")]
                        for m in out:
                            conn.sendall(P.encode_message(m, seq))
                            seq += 1
            except OSError:  # the host hung up
                return

    def sent(self, cls: type) -> list:
        return [m for m in self.received if isinstance(m, cls)]

    def close(self) -> None:
        self._listener.close()
        self._thread.join(10.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _run(tmp_path, cfg, plan, fake: FakeTarget):
    """``plan`` through the host on ``fake``: the archive and, if the run did not complete, its RunAborted."""
    arch = open_archive(tmp_path / "a", create=True)
    try:
        execute(plan, RigDriver(cfg, fake.target), arch, cfg)
    except RunAborted as exc:
        return arch, exc
    return arch, None


def test_a_complete_run_is_archived_complete_with_the_statistics_the_target_offers(tmp_path, cfg, plan):
    # the fake itself: all samples and DONE complete are a complete run; the tail is read only if HELLO offers it
    for flags, stats in ((P.FLAG_SIMULATED, ()), (P.FLAG_SIMULATED | P.FLAG_DONE_STATS, (1.5e-5, 3, N))):
        with FakeTarget(lambda load, s=stats: [*samples(load, 0, N), done(N, stats=s)], target_hello(flags=flags)) as fake:
            arch, exc = _run(tmp_path / str(flags), cfg, plan, fake)
        assert exc is None and fake.sent(P.Hello)[0].flags == P.HOST_FLAG_DONE_STATS
        row = arch.runs().iloc[-1]
        assert row["status"] == "complete" and row["samples"] == N
        end = arch.metadata(row["run_id"])["driver_end"]
        assert (end["p99_lateness_s"], end["late_samples"], end["lateness_count"]) == (stats or (None, None, None))


@pytest.mark.parametrize("sent", [N // 2, 0], ids=["half", "none"])
def test_a_target_that_ends_early_is_archived_aborted(tmp_path, cfg, plan, sent):
    # issue 21: samples 0..N/2-1 (or none) and then DONE(complete, n_samples = what was sent): the host archived the
    # run complete, and `verify --deep` passed it; the host checked DONE's count against what it received only
    with FakeTarget(lambda load: [*samples(load, 0, sent), done(sent)]) as fake:
        arch, exc = _run(tmp_path, cfg, plan, fake)
    words = f"target {fake.target} reported the run complete after {sent} of {N} samples"
    assert exc is not None and exc.status == "aborted" and words in str(exc)
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and row["reason"] == words and row["samples"] == sent
    assert arch.metadata(row["run_id"])["driver_end"]["cause"] == "complete"  # what the target said is kept
    assert arch.verify(deep=True).ok  # an aborted run with its partial samples, consistent


def test_a_done_complete_with_another_cause_is_not_complete(tmp_path, cfg, plan):
    with FakeTarget(lambda load: [*samples(load, 0, N), done(N, cause=P.Cause.WATCHDOG)]) as fake:
        arch, exc = _run(tmp_path, cfg, plan, fake)
    assert exc is not None and arch.runs().iloc[-1]["status"] == "aborted"
    assert arch.runs().iloc[-1]["reason"] == f"target {fake.target} reported the run complete with cause watchdog"


@pytest.mark.parametrize(("status", "cause", "words"), [(7, P.Cause.COMPLETE, "unknown status 7"),
                                                        (P.DoneStatus.ABORTED, 42, "unknown cause 42"),
                                                        (P.DoneStatus.COMPLETE, 255, "unknown cause 255")],
                         ids=["status-7", "cause-42", "complete-cause-255"])
def test_a_done_with_an_unknown_status_or_cause_is_refused(tmp_path, cfg, plan, status, cause, words):
    # issue 21: a DONE with status 7 was archived as failed with the reason "complete"
    with FakeTarget(lambda load: [*samples(load, 0, N), done(N, status, cause, "complete")]) as fake:
        arch, exc = _run(tmp_path, cfg, plan, fake)
    assert exc is not None and exc.status == "aborted"
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and row["samples"] == N
    assert row["reason"].startswith(f"target {fake.target} sent DONE with {words}") and f"after {N} of {N} samples" in row["reason"]
    assert fake.sent(P.Abort)  # the host made the target safe: it does not know what the target did


@pytest.mark.parametrize("Ts_s", [math.nan, math.inf, 0.0, -2e-4, 1e-3], ids=["nan", "inf", "zero", "negative", "other"])
def test_a_hello_with_a_bad_or_another_sample_time_is_refused(tmp_path, cfg, plan, Ts_s):
    # issue 21: a HELLO with Ts_s = NaN was accepted; one with another sample time than the configuration's too
    # (the target would refuse the LOAD if it checks, but the host does not rely on that)
    with FakeTarget(lambda load: [*samples(load, 0, N), done(N)], target_hello(Ts_s)) as fake:
        arch, exc = _run(tmp_path, cfg, plan, fake)
    if Ts_s == 1e-3:
        words = f"target {fake.target} runs at Ts = 0.001 s, this host's [rig] Ts_s is 0.0002 s"
    else:
        words = f"target {fake.target} sent HELLO with Ts_s = {Ts_s:g} s, not a sample time"
    assert exc is not None and words in str(exc)
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and row["samples"] == 0 and words in row["reason"]
    assert not fake.sent(P.Load)  # nothing was uploaded
