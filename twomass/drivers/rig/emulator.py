"""The target emulator: the target side of protocol v1, running uploaded plans on the simulated rig.

It behaves like the lab's real-time target as far as the host can tell: it
accepts one host at a time, refuses malformed input with ERROR and keeps
serving, runs an uploaded plan on its own twin (:class:`~twomass.drivers.sim.SimSession`
built from *its* configuration's ``[sim]`` truth), streams the samples in
blocks, optionally paced at ``Ts`` (``realtime``), enforces the limits and
applies ``[rig] safe_output_V`` whenever a run ends or the host goes silent.

``faults`` inject link failures for tests (each fires once, in the first run
that reaches it): ``drop-after=N``, ``stall-after=N``, ``corrupt-after=N``,
``bad-version``.

Use :func:`start_emulator` for a background emulator (tests, benchmarks) and
``twomass rig serve`` for a process.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import select
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np

from ... import __version__
from ...config import Config, load_config
from ...errors import DriverError, InputError
from ...experiments.plan import ExperimentPlan, Limits
from ...processes import child_env, stop_process
from ...status import RunStatus
from ..sim import SimSession, Twin, twin_from_config
from . import protocol as P

__all__ = [
    "DEFAULT_PORT",
    "Emulator",
    "EmulatorHandle",
    "Fault",
    "RunRecord",
    "listening_process",
    "parse_fault",
    "plan_from_load",
    "realtime_scheduling",
    "serve_process",
    "start_emulator",
]

DEFAULT_PORT = 7700
FAULT_KINDS = ("drop-after", "stall-after", "corrupt-after", "bad-version")
_RECV_BYTES = 1 << 20
_POLL_S = 0.05


# --------------------------------------------------------------------------
# faults


@dataclass
class Fault:
    """An injected fault: ``kind`` in :data:`FAULT_KINDS`, ``after`` samples (run-relative)."""

    kind: str
    after: int = 0
    fired: bool = False

    @property
    def spec(self) -> str:
        return self.kind if self.kind == "bad-version" else f"{self.kind}={self.after}"


def parse_fault(spec: str) -> Fault:
    """``"drop-after=N"``, ``"stall-after=N"``, ``"corrupt-after=N"`` (N >= 1 samples) or ``"bad-version"``.

    Raises
    ------
    InputError
        On anything else.
    """
    s = spec.strip()
    if s == "bad-version":
        return Fault("bad-version")
    kind, sep, num = s.partition("=")
    if kind in FAULT_KINDS[:3] and sep:
        try:
            n = int(num)
        except ValueError:
            n = 0
        if n >= 1:
            return Fault(kind, n)
        raise InputError(f"--fault {kind}=N needs a whole number of samples N >= 1, got '{num}'")
    raise InputError(f"unknown fault '{spec}' (choose from drop-after=N, stall-after=N, corrupt-after=N, bad-version)")


# --------------------------------------------------------------------------
# what the emulator records


@dataclass
class RunRecord:
    """One run as the target saw it (kept in :attr:`Emulator.runs`)."""

    label: str
    n_plan: int
    n_samples: int = 0
    status: RunStatus = RunStatus.RUNNING
    cause: str = ""
    reason: str = ""
    realtime: bool = False
    deadline_misses: int = 0
    n_blocks: int = 0
    max_lateness_s: float = 0.0
    lateness_s: list[float] = field(default_factory=list)  # of each block, paced runs only (docs/protocol.md 8)
    elapsed_s: float = 0.0
    output_V: float = float("nan")
    safe_output: bool = False
    done_sent: bool = False

    @property
    def p99_lateness_s(self) -> float:
        """The 99th percentile of the block latenesses (nearest rank: the ceil(0.99 n)-th smallest; 0 unpaced)."""
        v = sorted(self.lateness_s)
        return v[math.ceil(0.99 * len(v)) - 1] if v else 0.0

    def late_blocks(self, Ts_s: float) -> int:
        """Blocks later than ``Ts/2`` (DONE's ``late_samples``: the emulator's lateness values are per block)."""
        return sum(late > Ts_s / 2 for late in self.lateness_s)


@dataclass
class _RunState:
    """Mutable bookkeeping of the run in progress."""

    sim: SimSession
    record: RunRecord
    t0: float
    end: tuple[P.Cause, str] | None = None
    stalled: bool = False
    link_dead: bool = False


# --------------------------------------------------------------------------
# target side of a LOAD


def plan_from_load(msg: P.Load, cfg: Config) -> ExperimentPlan:
    """The plan a LOAD describes, as this target will run it.

    Every plan field LOAD carries is taken as sent, except: the delay is the one
    realised, ``tau_s = delay_samples Ts``; the limits are the intersection of the
    plan's and the target's ``[rig]`` limits; the sample time must be the target's.
    The fields LOAD does not carry get this target's values (see below).

    Raises
    ------
    ProtocolError
        (code BAD_PLAN) naming the first problem.
    """
    problems = msg.problems()
    rig = cfg.rig
    if not problems and abs(msg.Ts_s - rig.Ts_s) > 1e-9 * rig.Ts_s:
        problems.append(f"plan Ts = {msg.Ts_s:g} s, this target runs at Ts = {rig.Ts_s:g} s")
    lim = Limits.of(msg).intersect(Limits.of(rig))
    if not problems and lim.problems():
        problems.append("the plan's limits do not overlap the target's")
    if problems:
        raise P.ProtocolError("plan refused: " + "; ".join(problems), P.ErrorCode.BAD_PLAN)
    ctrl = msg.controller("uploaded")
    values = msg.plan_values()
    values.update(lim.to_dict(), controller=ctrl, tau_s=msg.delay_samples * msg.Ts_s)
    # what LOAD does not carry (the host keeps its own values): this target's
    values.update(protocol="uploaded", controller_name="none" if ctrl is None else "uploaded", delay_factor=1.0,
                  eval_start_s=0.0, eval_stop_s=msg.duration_s, repetition=0, info={"label": msg.label})
    return ExperimentPlan.from_values(values)


def _warm_kernel(twin: Twin, cfg: Config) -> None:
    """Compile (or load from numba's cache) the stepping kernel before the first real-time run."""
    n, rig = 4, cfg.rig
    msg = P.Load.zeros(n, 1, delay_samples=1, Ts_s=rig.Ts_s, tau_s=rig.Ts_s, u_gain=1.0, u_min_V=rig.u_min_V,
                       u_max_V=rig.u_max_V, y_min_m=-1e3, y_max_m=1e3, A=np.eye(1))
    SimSession(plan_from_load(msg, cfg), twin).step(n)


# --------------------------------------------------------------------------
# the emulator


class Emulator:
    """A protocol-v1 target on a listening socket, one host at a time.

    Parameters
    ----------
    cfg : Config
        The target's configuration: ``[rig]`` (Ts, limits, safe output),
        ``[sim]`` (the twin's truth) and ``[link] silence_timeout_s``.
    host, port : str, int
        Where to listen (``port = 0``: any free port, see :attr:`port`).
    realtime : bool
        Pace the blocks at ``Ts`` and count deadline misses.
    faults : iterable of Fault or str
        Injected faults (see :func:`parse_fault`).
    block_s : float
        Samples per SAMPLES frame, as a duration [s] (default 10 ms = 50 samples).
    max_payload : int
        Largest frame payload accepted [bytes].
    rt_priority : int
        With ``realtime``: ask the OS for ``SCHED_FIFO`` at this priority (1..99) for the
        serving thread (needs root or CAP_SYS_NICE; otherwise it runs at normal
        priority, see :attr:`scheduling`); 0 leaves the scheduling alone.
    log : callable, optional
        Called with one line per session event (the CLI prints them).
    """

    def __init__(self, cfg: Config | None = None, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 realtime: bool = False, faults: Iterable[Fault | str] = (), block_s: float = 0.01,
                 max_payload: int = P.MAX_PAYLOAD, log: Callable[[str], None] | None = None,
                 rt_priority: int = 0) -> None:
        self.cfg = cfg or load_config()
        self.twin = twin_from_config(self.cfg)
        self.realtime = bool(realtime)
        self.rt_priority = int(rt_priority)
        self.scheduling = "normal"
        self.faults = [f if isinstance(f, Fault) else parse_fault(f) for f in faults]
        if not 0 < block_s <= self.cfg.link.silence_timeout_s:
            # a frame must come well within the host's patience (it counts a gap as a stall)
            raise InputError(f"block length must be in (0, link.silence_timeout_s = {self.cfg.link.silence_timeout_s:g}] s, got {block_s:g} s")
        self.block_samples = max(1, int(round(block_s / self.cfg.rig.Ts_s)))
        self.max_payload = int(max_payload)
        self.silence_timeout_s = self.cfg.link.silence_timeout_s
        self.safe_output_V = self.cfg.rig.safe_output_V
        self.output_V = self.safe_output_V
        self.log = log or (lambda line: None)
        self.runs: list[RunRecord] = []
        self.errors: list[tuple[str, str]] = []   # (code name, text) of every ERROR sent
        self.sessions = 0
        self.refused = 0
        self.live: dict[str, Any] = {"state": "listening", "k": 0}
        self._stop = threading.Event()
        _warm_kernel(self.twin, self.cfg)
        try:
            self._listener = socket.create_server((host, int(port)), backlog=8)
        except OSError as exc:
            raise DriverError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]

    @property
    def target(self) -> str:
        """``HOST:PORT`` to pass to ``--target``."""
        return f"{self.host}:{self.port}"

    def hello(self, version: int = P.VERSION) -> P.Hello:
        """The HELLO this target answers with."""
        flags = P.FLAG_SIMULATED | P.FLAG_DONE_STATS | (P.FLAG_REALTIME if self.realtime else 0)
        return P.Hello(version=version, role=P.ROLE_TARGET, flags=flags, max_payload=self.max_payload,
                       Ts_s=self.cfg.rig.Ts_s, name="twomass-emulator", info=json.dumps(self.describe()))

    def describe(self) -> dict[str, Any]:
        """What this target is (sent in HELLO's ``info``)."""
        sim = self.twin.sim
        return {
            "name": "twomass-emulator", "software": f"twomass {__version__}", "simulated": True,
            "realtime": self.realtime, "scheduling": self.scheduling, "Ts_s": self.cfg.rig.Ts_s,
            "block_samples": self.block_samples,
            "silence_timeout_s": self.silence_timeout_s, "safe_output_V": self.safe_output_V,
            "limits": Limits.of(self.cfg.rig).to_dict(),
            "twin": {"u_ss_coeffs": list(sim.u_ss_coeffs), "k_m": sim.k_m, "sensor_noise_std_m": sim.sensor_noise_std_m,
                     "static_friction_N": sim.static_friction_N, "coulomb_friction_N": sim.coulomb_friction_N,
                     "plant": dict(sim.plant)},
            "config_digest": self.cfg.digest(),
            "faults": [f.spec for f in self.faults if not f.fired],
        }

    # ---------------------------------------------------------------- serving

    def serve(self, max_sessions: int | None = None, idle_exit_s: float | None = None) -> None:
        """Serve hosts one after the other until :meth:`request_stop`, ``max_sessions`` or ``idle_exit_s``."""
        if self.realtime and self.rt_priority > 0:
            with realtime_scheduling(self.rt_priority) as self.scheduling:
                self._serve(max_sessions, idle_exit_s)
        else:
            self._serve(max_sessions, idle_exit_s)

    def _serve(self, max_sessions: int | None, idle_exit_s: float | None) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            if max_sessions is not None and self.sessions >= max_sessions:
                break
            if idle_exit_s is not None and time.monotonic() - last > idle_exit_s:
                self.log(f"no host for {idle_exit_s:g} s, exiting")
                break
            conn = self._accept(_POLL_S)
            if conn is not None:
                self.sessions += 1
                self._serve_one(*conn)
                last = time.monotonic()

    def _serve_one(self, conn: socket.socket, peer: str) -> None:
        try:
            session = _Session(self, conn, peer)
        except OSError as exc:  # the host vanished before the session began
            self.log(f"host {peer}: {exc}")
            conn.close()
            return
        session.serve()

    def _accept(self, timeout: float) -> tuple[socket.socket, str] | None:
        sel = selectors.DefaultSelector()
        try:
            sel.register(self._listener, selectors.EVENT_READ)
            if not sel.select(timeout):
                return None
        finally:
            sel.close()
        try:
            conn, addr = self._listener.accept()
        except OSError:  # nobody after all, or the host gave up already
            return None
        return conn, f"{addr[0]}:{addr[1]}"

    def refuse_waiting(self) -> None:
        """Answer every host waiting on the listener with ERROR BUSY (called while a session runs)."""
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            self.refused += 1
            try:
                conn.settimeout(0.5)
                conn.sendall(P.encode_message(P.Error(P.ErrorCode.BUSY, "target busy: another host is connected"), 0))
            except OSError:
                pass
            finally:
                conn.close()

    @property
    def listener(self) -> socket.socket:
        return self._listener

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def request_stop(self) -> None:
        """Ask :meth:`serve` to end (a run in progress ends with DONE, cause TARGET_FAULT)."""
        self._stop.set()

    def close(self) -> None:
        """Close the listening socket."""
        self._stop.set()
        self._listener.close()

    def fault(self, kind: str) -> Fault | None:
        """The first unfired fault of ``kind``."""
        return next((f for f in self.faults if f.kind == kind and not f.fired), None)


@contextlib.contextmanager
def realtime_scheduling(priority: int) -> Iterator[str]:
    """Run the calling thread under ``SCHED_FIFO`` at ``priority`` inside the block, then restore its policy.

    Yields what it got, for HELLO and the log: ``"SCHED_FIFO 10"`` or
    ``"normal (SCHED_FIFO refused: ...)"`` (not Linux, or not permitted).
    """
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, min(99, priority))))
    except (AttributeError, OSError) as exc:
        yield f"normal (SCHED_FIFO refused: {getattr(exc, 'strerror', None) or exc})"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, *old)


# --------------------------------------------------------------------------
# one connection


class _Session:
    """The target's state machine for one host connection (see docs/protocol.md, "State machine")."""

    def __init__(self, emu: Emulator, conn: socket.socket, peer: str) -> None:
        self.emu = emu
        self.conn = conn
        self.peer = peer
        conn.setblocking(True)
        conn.settimeout(emu.silence_timeout_s)  # bounds every send: a host that stops reading is silent
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.dec = P.FrameDecoder(max_payload=emu.max_payload)
        self.sel = selectors.SelectSelector()  # select(2): microsecond timeouts (epoll rounds up to 1 ms)
        self.sel.register(conn, selectors.EVENT_READ, "conn")
        self.sel.register(emu.listener, selectors.EVENT_READ, "listener")
        self.tx_seq = 0
        self.state = "connected"   # connected -> idle <-> loaded -> running -> idle; closed
        self.plan: ExperimentPlan | None = None
        self.load_label = ""
        self.run: _RunState | None = None
        self.last_rx = time.monotonic()
        self.inbox: deque[P.Frame] = deque()
        self.frame: P.Frame | None = None  # the frame being handled
        self.open = True
        self.host_flags = 0  # of the host's HELLO: HOST_FLAG_DONE_STATS asks for DONE's statistics tail

    # ---------------------------------------------------------------- plumbing

    def serve(self) -> None:
        self.emu.log(f"host {self.peer} connected")
        try:
            while self.open and not self.emu.stopping:
                self.pump(_POLL_S)
                if self.open and time.monotonic() - self.last_rx > self.emu.silence_timeout_s:
                    self.error(P.ErrorCode.SILENCE, f"no frame from the host for {self.emu.silence_timeout_s:g} s; closing")
                    self.close()
        except Exception as exc:  # the emulator never dies of one connection
            self.emu.log(f"host {self.peer}: internal error: {type(exc).__name__}: {exc}")
            if self.run is not None:
                self.run.end = (P.Cause.TARGET_FAULT, f"target internal error: {type(exc).__name__}: {exc}")
                self.finish_run(status=RunStatus.FAILED)
            self.error(P.ErrorCode.INTERNAL, f"target internal error: {type(exc).__name__}")
        finally:
            if self.run is not None:  # interrupted (Ctrl-C of the emulator)
                self.run.end = self.run.end or (P.Cause.TARGET_FAULT, "target shut down")
                self.finish_run()
            self.emu.output_V = self.emu.safe_output_V
            self.close()
            self.sel.close()
            self.emu.live = {"state": "listening", "k": 0}
            self.emu.log(f"host {self.peer} disconnected")

    def close(self) -> None:
        if self.open:
            self.open = False
            with contextlib.suppress(OSError):
                self.conn.close()
        self.state = "closed"

    def send(self, msg: P.Message, raw: bytes | None = None) -> bool:
        """Send one message (or the prepared frame ``raw``); False if the link is gone."""
        if not self.open:
            return False
        data = raw if raw is not None else P.encode_message(msg, self.tx_seq)
        self.tx_seq += 1
        try:
            self.conn.sendall(data)
            return True
        except OSError as exc:  # includes the send timeout: the host stopped reading
            self.emu.log(f"host {self.peer}: send failed ({type(exc).__name__}); closing")
            if self.run is not None:
                self.run.link_dead = True
                self.run.end = self.run.end or (P.Cause.HOST_SILENCE if isinstance(exc, socket.timeout) else P.Cause.LINK_LOST,
                                                f"host stopped reading ({type(exc).__name__})")
            self.close()
            return False

    def error(self, code: P.ErrorCode, text: str) -> None:
        self.emu.errors.append((code.name, text))
        self.emu.log(f"host {self.peer}: ERROR {code.name}: {text}")
        self.send(P.Error(int(code), text))

    def pump(self, timeout: float) -> None:
        """Wait up to ``timeout`` for input, read what is there and act on every complete frame."""
        if not self.open:
            return
        ready = {key.data for key, _ in self.sel.select(max(0.0, timeout))}
        if "conn" in ready:
            self._read()
        if "listener" in ready and self.open:
            # A host that closes and at once reconnects (one connection per run) sends
            # its FIN before the new SYN: read all that is pending, that end included,
            # so that it is not told BUSY (one read of 1 MB may stop short of the FIN).
            while self.open and select.select([self.conn], [], [], 0)[0]:
                self._read()
            if self.open:
                self.emu.refuse_waiting()

    def _read(self) -> None:
        try:
            data = self.conn.recv(_RECV_BYTES)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            data = b""
            self.emu.log(f"host {self.peer}: {exc}")
        if not data:
            self.lost("the host closed the connection")
            return
        self.last_rx = time.monotonic()
        try:
            frames = self.dec.feed(data)
        except P.ProtocolError as exc:
            self.on_bad_stream(exc)
            return
        self.inbox.extend(frames)
        while self.inbox and self.open:  # a run started by one of them drains the rest in order
            self.on_frame(self.inbox.popleft())

    def lost(self, why: str) -> None:
        if self.run is not None:
            self.run.link_dead = True
            self.run.end = self.run.end or (P.Cause.LINK_LOST, why)
        self.close()

    def on_bad_stream(self, exc: P.ProtocolError) -> None:
        """A framing error: answer ERROR, end any run, close (the stream cannot be resynchronised)."""
        if self.run is not None:
            self.run.end = self.run.end or (P.Cause.PROTOCOL, f"bad frame from the host: {exc}")
            self.finish_run()
        self.error(exc.code, str(exc))
        self.close()

    # ---------------------------------------------------------------- state machine

    def on_frame(self, fr: P.Frame) -> None:
        try:
            msg = P.decode_message(fr)
        except P.ProtocolError as exc:
            self.on_bad_message(exc)
            return
        if self.state == "connected" and not isinstance(msg, P.Hello):
            self.error(P.ErrorCode.BAD_STATE, f"expected HELLO first, got {P.MsgType(fr.type).name}")
            self.close()
            return
        self.frame = fr
        handlers: dict[type, Callable[[Any], None]] = {
            P.Hello: self.on_hello, P.Load: self.on_load, P.Start: self.on_start, P.Heartbeat: self.on_heartbeat,
            P.Stop: self.on_stop, P.Abort: self.on_stop, P.Error: self.on_host_error}
        handler = handlers.get(type(msg))
        if handler is None:
            self.out_of_state(P.MsgType(fr.type).name)
        else:
            handler(msg)

    def on_bad_message(self, exc: P.ProtocolError) -> None:
        """A well-framed but unusable message: unknown types are ignored, anything else ends a run."""
        if exc.code == P.ErrorCode.UNKNOWN_TYPE or self.run is None:
            if exc.code == P.ErrorCode.BAD_PLAN and self.state in ("idle", "loaded"):
                self.plan, self.state = None, "idle"  # a LOAD refused with BAD_PLAN (its N, nc or nd) leaves no plan loaded
            self.error(exc.code, str(exc))
            if self.state == "connected":
                self.close()
            return
        self.run.end = self.run.end or (P.Cause.PROTOCOL, f"bad message from the host: {exc}")
        self.finish_run()
        self.error(exc.code, str(exc))

    def out_of_state(self, name: str) -> None:
        if self.run is not None:
            self.run.end = self.run.end or (P.Cause.PROTOCOL, f"{name} not allowed while running")
            self.finish_run()
        self.error(P.ErrorCode.BAD_STATE, f"{name} not allowed in state {self.state if self.run is None else 'running'}")

    def on_hello(self, msg: P.Hello) -> None:
        if self.state != "connected":
            self.out_of_state("HELLO")
            return
        if msg.version != P.VERSION:
            self.error(P.ErrorCode.BAD_VERSION, f"this target speaks protocol version {P.VERSION}, the host asked for {msg.version}")
            self.close()
            return
        f = self.emu.fault("bad-version")
        if f is not None:
            f.fired = True
            bad = P.VERSION + 1
            self.emu.log(f"host {self.peer}: injected fault bad-version: answering HELLO with version {bad}")
            hello = self.emu.hello(version=bad)
            self.send(hello, raw=P.encode_frame(P.MsgType.HELLO, self.tx_seq, hello.encode(), version=bad))
            return
        self.send(self.emu.hello())
        self.host_flags = msg.flags
        self.state = "idle"

    def on_load(self, msg: P.Load) -> None:
        if self.state not in ("idle", "loaded") or self.run is not None:
            self.out_of_state("LOAD")
            return
        try:
            plan = plan_from_load(msg, self.emu.cfg)
        except P.ProtocolError as exc:
            self.plan, self.state = None, "idle"
            self.error(exc.code, str(exc))
            return
        self.plan, self.load_label, self.state = plan, msg.label, "loaded"
        payload_crc = zlib.crc32(self.frame.payload if self.frame is not None else msg.encode())
        self.send(P.Ready(plan.n_samples, plan.delay_samples, self.emu.block_samples, payload_crc, plan.duration_s))
        self.emu.log(f"host {self.peer}: loaded '{msg.label}' ({plan.n_samples} samples, {plan.duration_s:g} s)")

    def on_start(self, msg: P.Start) -> None:
        if self.state != "loaded" or self.plan is None or self.run is not None:
            self.out_of_state("START")
            return
        if msg.flags:
            self.error(P.ErrorCode.BAD_MESSAGE, f"unknown START flags 0x{msg.flags:08x}")
            return
        self.execute(self.plan)

    def on_heartbeat(self, msg: P.Heartbeat) -> None:
        if self.run is None:
            self.send(msg)  # echo outside a run (the host measures the round trip)

    def on_stop(self, msg: P.Stop | P.Abort) -> None:
        cause = P.Cause.HOST_ABORT if isinstance(msg, P.Abort) else P.Cause.HOST_STOP
        what = "aborted" if cause == P.Cause.HOST_ABORT else "stopped"
        reason = f"{what} by the host" + (f": {msg.reason}" if msg.reason else "")
        if self.run is not None:
            self.run.end = self.run.end or (cause, reason)
            return
        # outside a run: drop the plan, make safe, confirm
        self.plan, self.state = None, "idle"
        self.emu.output_V = self.emu.safe_output_V
        self.send(self.done(P.DoneStatus.ABORTED, cause, RunRecord("", 0, realtime=self.emu.realtime,
                                                                    output_V=self.emu.output_V, safe_output=True), reason))

    def done(self, status: P.DoneStatus, cause: P.Cause, rec: RunRecord, reason: str) -> P.Done:
        """The DONE of the run ``rec``; with the statistics tail if the host asked (its values per block, section 8.1)."""
        stats: tuple[float, int, int] | tuple[()] = ()
        if self.host_flags & P.HOST_FLAG_DONE_STATS:
            stats = (rec.p99_lateness_s, rec.late_blocks(self.emu.cfg.rig.Ts_s), len(rec.lateness_s))
        return P.Done(int(status), int(cause), rec.safe_output, rec.realtime, rec.n_samples, rec.deadline_misses,
                      rec.n_blocks, rec.output_V, rec.max_lateness_s, rec.elapsed_s, reason, *stats)

    def on_host_error(self, msg: P.Error) -> None:
        self.emu.log(f"host {self.peer} reports {msg.code_name}: {msg.text}")

    # ---------------------------------------------------------------- running a plan

    def execute(self, plan: ExperimentPlan) -> None:
        """START: run ``plan`` block by block until it ends, then DONE."""
        emu = self.emu
        rec = RunRecord(label=self.load_label, n_plan=plan.n_samples, realtime=emu.realtime)
        emu.runs.append(rec)
        self.run = run = _RunState(sim=SimSession(plan, emu.twin), record=rec, t0=time.monotonic())
        self.state = "running"
        emu.live = {"state": "running", "k": 0, "n": plan.n_samples}
        emu.log(f"host {self.peer}: run '{rec.label}' started ({'realtime' if emu.realtime else 'as fast as possible'})")
        while run.end is None:
            self.wait_release()
            if run.end is not None:
                break
            self.step_block()
        silent = run.end[0] == P.Cause.HOST_SILENCE
        self.finish_run()
        if silent and self.open:  # DONE is out; a silent host gets no more than that
            self.error(P.ErrorCode.SILENCE, f"no frame from the host for {emu.silence_timeout_s:g} s; closing")
            self.close()

    def release_time(self) -> float:
        """When the next block may be computed: the end of its last sample period."""
        run = self.run
        assert run is not None
        k1 = min(run.sim.k + self.emu.block_samples, run.sim.plan.n_samples)
        return run.t0 + k1 * run.sim.plan.Ts_s

    def wait_release(self) -> None:
        """Serve the link until the next block is due (at once without ``realtime``); note any reason to end."""
        run = self.run
        assert run is not None
        due = self.release_time() if self.emu.realtime else 0.0
        while run.end is None:
            now = time.monotonic()
            if now - self.last_rx > self.emu.silence_timeout_s:
                run.end = (P.Cause.HOST_SILENCE, f"host silent for more than {self.emu.silence_timeout_s:g} s: safe output applied")
                return
            if self.emu.stopping:
                run.end = (P.Cause.TARGET_FAULT, "target shut down")
                return
            wait = _POLL_S if run.stalled else max(0.0, due - now)
            self.pump(min(wait, _POLL_S))
            if not run.stalled and time.monotonic() >= due:
                return

    def step_block(self) -> None:
        """Fire a due fault, else compute the next block (cut at a pending fault) and send it."""
        run = self.run
        assert run is not None
        n = self.emu.block_samples
        fault = self._sample_fault()
        if fault is not None and run.sim.k >= fault.after:
            self._fire(fault)
            return
        if fault is not None:
            n = min(n, fault.after - run.sim.k)
        self._send_block(n)

    def _send_block(self, n: int, corrupt: bool = False) -> None:
        run = self.run
        assert run is not None
        s = run.sim
        k0, k1 = s.step(n)
        p = s.plan
        release = run.t0 + k1 * p.Ts_s
        msg = P.Samples(k0, p.r_m[k0:k1], s.y[k0:k1], s.u[k0:k1], p.d_V[k0:k1])
        if not self.send(msg, self._corrupted(msg) if corrupt else None):
            return
        rec = run.record
        rec.n_samples = k1
        rec.n_blocks += 1
        self.emu.output_V = float(s.u[k1 - 1])
        self.emu.live["k"] = k1
        if self.emu.realtime:
            late = time.monotonic() - release
            rec.lateness_s.append(late)
            rec.max_lateness_s = max(rec.max_lateness_s, late)
            if late > self.emu.block_samples * p.Ts_s:
                rec.deadline_misses += 1
        if s.done:
            cause = P.Cause.COMPLETE if s.status == RunStatus.COMPLETE else P.Cause.WATCHDOG
            if s.reason.startswith("diverged"):  # the kernel's non-finite check: the target's own fault, not the stroke
                cause = P.Cause.TARGET_FAULT
            run.end = (cause, s.reason)

    def _sample_fault(self) -> Fault | None:
        """The next unfired sample-count fault (drop, stall, corrupt) this run can reach."""
        run = self.run
        assert run is not None
        n = run.sim.plan.n_samples
        cands = [f for f in self.emu.faults if not f.fired and f.kind != "bad-version" and f.after < n]
        return min(cands, key=lambda f: f.after, default=None)

    def _fire(self, fault: Fault) -> None:
        run = self.run
        assert run is not None
        fault.fired = True
        self.emu.log(f"host {self.peer}: injected fault {fault.spec} at sample {run.sim.k}")
        if fault.kind == "drop-after":
            run.end = (P.Cause.TARGET_FAULT, f"injected fault {fault.spec}: connection dropped")
            run.link_dead = True
            self.close()
        elif fault.kind == "stall-after":
            run.stalled = True
        else:  # corrupt-after: the next block goes out with a damaged payload, then the run goes on
            self._send_block(self.emu.block_samples, corrupt=True)

    def _corrupted(self, msg: P.Samples) -> bytes:
        raw = bytearray(P.encode_message(msg, self.tx_seq))
        raw[P.HEADER_SIZE + 8] ^= 0xFF  # first byte of r[k0]: the CRC no longer matches
        return bytes(raw)

    def finish_run(self, status: RunStatus | None = None) -> None:
        """End the run: safe output, record, DONE (if the link is up); back to idle."""
        run = self.run
        if run is None:
            return
        self.run = None
        emu = self.emu
        cause, reason = run.end or (P.Cause.TARGET_FAULT, "run ended without a cause")
        st = status or (RunStatus.COMPLETE if cause == P.Cause.COMPLETE else RunStatus.ABORTED)
        emu.output_V = emu.safe_output_V
        rec = run.record
        rec.status, rec.cause, rec.reason = st, cause.name.lower(), reason
        rec.elapsed_s = time.monotonic() - run.t0
        rec.output_V, rec.safe_output = emu.output_V, True
        code = P.DoneStatus.of(st)
        if not run.link_dead and self.open:
            rec.done_sent = self.send(self.done(code, cause, rec, reason))
        self.plan, self.state = None, ("idle" if self.open else "closed")
        emu.live = {"state": "idle", "k": rec.n_samples}
        misses = f", {rec.deadline_misses} deadline misses (max lateness {rec.max_lateness_s * 1e3:.2f} ms)" if rec.realtime else ""
        emu.log(f"host {self.peer}: run '{rec.label}' {st} ({rec.cause}) after {rec.n_samples} of {rec.n_plan} samples"
                f"{misses}; output at the safe {rec.output_V:g} V" + (f": {reason}" if reason else ""))


# --------------------------------------------------------------------------
# in a background thread


class EmulatorHandle:
    """A running background emulator: ``port``, ``target`` (``"HOST:PORT"``), ``runs``, ``stop()``."""

    def __init__(self, emulator: Emulator, thread: threading.Thread) -> None:
        self.emulator = emulator
        self.thread = thread

    @property
    def port(self) -> int:
        return self.emulator.port

    @property
    def host(self) -> str:
        return self.emulator.host

    @property
    def target(self) -> str:
        return self.emulator.target

    @property
    def runs(self) -> list[RunRecord]:
        return self.emulator.runs

    @property
    def errors(self) -> list[tuple[str, str]]:
        return self.emulator.errors

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until no host is connected (the last session ended); True if so."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.emulator.live.get("state") == "listening":
                return True
            time.sleep(0.01)
        return False

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving, join the thread, close the listening socket."""
        self.emulator.request_stop()
        self.thread.join(timeout)
        self.emulator.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_emulator(cfg: Config | None = None, host: str = "127.0.0.1", port: int = 0, realtime: bool = False,
                   faults: Iterable[Fault | str] = (), **opts: Any) -> EmulatorHandle:
    """Start an :class:`Emulator` in a daemon thread; returns its handle (use as a context manager).

    >>> with start_emulator(cfg) as emu:                      # doctest: +SKIP
    ...     RigDriver(cfg, emu.target).load(plan)
    """
    emu = Emulator(cfg, host=host, port=port, realtime=realtime, faults=faults, **opts)
    th = threading.Thread(target=emu.serve, name=f"twomass-emulator:{emu.port}", daemon=True)
    th.start()
    return EmulatorHandle(emu, th)



@contextlib.contextmanager
def listening_process(cmd: Sequence[str], log: str | Path | None = None, timeout_s: float = 60.0,
                      name: str = "the target") -> Iterator[str]:
    """``cmd``, a target whose first line is ``listening on HOST:PORT`` (``twomass rig serve --port 0``, the C
    target's ``twomass-target --port 0``), as a process of its own; yields its ``HOST:PORT``, SIGTERMs it at the end.

    Its log goes to ``log`` (default: a temporary file), never into an undrained pipe.

    Raises
    ------
    DriverError
        If the target does not report its address within ``timeout_s``: "``name`` did not start: " its last line.
    """
    with contextlib.ExitStack() as stack:
        if log is None:
            log = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="twomass-target-"))) / "target.log"
        log = Path(log)
        with open(log, "w", encoding="utf-8") as fh:
            # ends with this process, also when it is SIGKILLed (the child sets PR_SET_PDEATHSIG: child_env)
            proc = subprocess.Popen(list(cmd), stdout=fh, stderr=subprocess.STDOUT, text=True, env=child_env())
        try:
            t_end = time.monotonic() + timeout_s
            hit = None
            while hit is None and proc.poll() is None and time.monotonic() < t_end:
                hit = re.search(r"listening on (\S+:\d+)", log.read_text(encoding="utf-8", errors="replace"))
                if hit is None:
                    time.sleep(0.05)
            if hit is None:
                lines = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()
                raise DriverError(f"{name} did not start: {lines[-1] if lines else 'no output'}")
            yield hit.group(1)
        finally:
            stop_process(proc)


def serve_process(config_paths: Sequence[str | Path] = (), realtime: bool = False, log: str | Path | None = None,
                  timeout_s: float = 60.0, args: Sequence[str] = ()) -> contextlib.AbstractContextManager[str]:
    """``twomass [--config F ..] rig serve --port 0 [--realtime] [ARGS]`` as a process of its own
    (:func:`listening_process`): a context manager that yields its ``HOST:PORT``."""
    cmd = [sys.executable, "-m", "twomass"]
    for p in config_paths:
        cmd += ["--config", str(p)]
    cmd += ["rig", "serve", "--port", "0", *(["--realtime"] if realtime else []), *args]
    return listening_process(cmd, log, timeout_s, "the target emulator")
