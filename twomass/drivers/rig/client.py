"""Driver ``rig``: the host side of protocol v1 (docs/protocol.md).

:class:`RigDriver` uploads a plan to a real-time target (``load``), starts it
and hands the streamed samples to the engine (``run``), sending heartbeats
while it waits.  Every wait is bounded by ``[link]``; a lost link, a stall, a
corrupt frame, Ctrl-C or SIGTERM ends the run with ABORT (where the link still works)
and a :class:`~twomass.errors.DriverError` that the engine archives as
``aborted``.  ``x1`` is not measured on a rig: the batches carry NaN.

:func:`ping` checks a target (``twomass bench`` times runs over the link: :mod:`twomass.bench.link`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import selectors
import socket
import statistics
import sys
import time
import zlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ... import __version__
from ...config import Config, LinkParams, load_config
from ...errors import DriverError, InputError, Terminated
from ...experiments.plan import ExperimentPlan
from ...processes import terminated
from ...status import RunStatus
from ..base import RunEnd, SampleBatch, check_batch
from . import protocol as P

__all__ = ["RigDriver", "load_message", "parse_target", "ping"]

_RECV_BYTES = 1 << 20
_ABORT_GRACE_S = 1.0


MAX_PING_COUNT = 1000  # heartbeat round trips of one ping


def parse_target(target: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (or ``"[v6]:PORT"``) -> ``(host, port)``.

    Raises
    ------
    InputError
        If it is not of that form or the port is not in 1..65535.
    """
    t = str(target).strip()
    if t.startswith("["):
        host, _, rest = t[1:].partition("]")
        port_s = rest[1:] if rest.startswith(":") else ""
    else:
        host, _, port_s = t.rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        port = -1
    if not host or not 1 <= port <= 65535:
        raise InputError(f"--target must be HOST:PORT (e.g. 127.0.0.1:7700), got '{target}'")
    try:
        host.encode("idna")
    except UnicodeError:
        raise InputError(f"--target host '{host}' is not a valid host name") from None
    return host, port


def load_message(plan: ExperimentPlan) -> P.Load:
    """The LOAD that uploads ``plan`` (:meth:`~twomass.drivers.rig.protocol.Load.from_plan`), checked.

    Raises
    ------
    InputError
        If the plan cannot be expressed in protocol v1 (an integer out of its wire range, e.g.
        a negative seed, an inconsistent controller, a delay over the protocol's limit,
        non-finite or inconsistent values).
    """
    try:
        msg = P.Load.from_plan(plan)
    except P.ProtocolError as exc:
        raise InputError(f"plan {plan.key}: {exc}") from None
    if any(np.shape(getattr(msg, k)) != msg.shape_of(k) for k in P.LOAD_NAMES["controller"]):
        raise InputError(f"plan {plan.key}: controller matrices do not match its order {msg.order}")
    if msg.delay_samples > P.MAX_DELAY_SAMPLES:
        raise InputError(f"plan {plan.key}: delay of {msg.delay_samples} samples exceeds the protocol's {P.MAX_DELAY_SAMPLES}")
    problems = msg.problems()
    if problems:
        raise InputError(f"plan {plan.key} cannot be uploaded: {'; '.join(problems)}")
    return msg


# --------------------------------------------------------------------------
# one connection to a target


class _Link:
    """A connected, HELLO'd socket with its frame decoder; every failure is a DriverError."""

    def __init__(self, sock: socket.socket, where: str) -> None:
        self.sock = sock
        self.where = where
        self.dec = P.FrameDecoder()
        self.tx_seq = 0
        self.sel = selectors.DefaultSelector()
        self.sel.register(sock, selectors.EVENT_READ)
        self.inbox: deque[P.Message] = deque()
        self.dead = False
        self.failure: DriverError | None = None
        self.wait_s = 0.0
        self.done_stats = False  # the target's HELLO offers DONE's statistics tail (the host always asks for it)

    @classmethod
    def open(cls, host: str, port: int, lp: LinkParams) -> tuple[_Link, P.Hello]:
        """Connect (``connect_timeout_s``) and exchange HELLO (``reply_timeout_s``)."""
        where = f"{host}:{port}"
        try:
            sock = socket.create_connection((host, port), timeout=lp.connect_timeout_s)
        except TimeoutError:
            raise DriverError(f"cannot reach target {where}: no answer within {lp.connect_timeout_s:g} s") from None
        except OSError as exc:
            raise DriverError(f"cannot reach target {where}: {exc.strerror or exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(lp.reply_timeout_s)  # bounds every send
        link = cls(sock, where)
        try:
            link.send(P.Hello(role=P.ROLE_HOST, flags=P.HOST_FLAG_DONE_STATS, name=f"twomass {__version__} host"))
            hello = link.expect(P.Hello, lp.reply_timeout_s, "HELLO")
            if hello.version != P.VERSION:
                raise DriverError(f"target {where} speaks protocol version {hello.version}, this host speaks version {P.VERSION}")
            if hello.role != P.ROLE_TARGET:
                raise DriverError(f"{where} answered HELLO as a host, not a target")
            if not (math.isfinite(hello.Ts_s) and hello.Ts_s > 0):
                raise DriverError(f"target {where} sent HELLO with Ts_s = {hello.Ts_s:g} s, not a sample time")
        except BaseException:
            link.close()
            raise
        return link, hello

    @property
    def usable(self) -> bool:
        """The socket is up and the incoming stream is still trusted."""
        return not self.dead and not self.dec.failed

    def send(self, msg: P.Message, payload: bytes | None = None) -> None:
        data = P.encode_frame(msg.TYPE, self.tx_seq, msg.encode() if payload is None else payload)
        self.tx_seq += 1
        try:
            self.sock.sendall(data)
        except TimeoutError:
            self.dead = True
            raise DriverError(f"target {self.where} stopped reading (send timed out)") from None
        except OSError as exc:
            self.dead = True
            raise DriverError(f"lost the link to target {self.where} ({exc.strerror or exc})") from None

    def poll(self, timeout: float) -> list[P.Message]:
        """Messages received within ``timeout`` [s] (maybe none).

        A failure (lost link, bad frame) raises DriverError, but only after
        the messages that arrived before it have been returned.
        """
        if self.failure is not None and not self.inbox:
            raise self.failure
        if not self.inbox:
            t = time.monotonic()
            ready = self.sel.select(max(0.0, timeout))
            self.wait_s += time.monotonic() - t
            if ready:
                try:
                    self._read()
                except DriverError as exc:
                    self.failure = exc
                    if not self.inbox:
                        raise
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def _read(self) -> None:
        try:
            data = self.sock.recv(_RECV_BYTES)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.dead = True
            raise DriverError(f"lost the link to target {self.where} ({exc.strerror or exc})") from None
        if not data:
            self.dead = True
            raise DriverError(f"lost the link to target {self.where} (connection closed by the target)")
        try:
            frames = self.dec.feed(data)
        except P.ProtocolError as exc:
            self._decode(exc.frames)  # the good frames before the bad one still count
            if exc.code == P.ErrorCode.BAD_VERSION:
                raise DriverError(f"protocol version mismatch with target {self.where}: {exc}") from None
            raise DriverError(f"bad data from target {self.where}: {exc}") from None
        self._decode(frames)

    def _decode(self, frames: list[P.Frame]) -> None:
        for fr in frames:
            try:
                msg = P.decode_message(fr, with_stats=self.done_stats)
                if isinstance(msg, P.Hello) and msg.role == P.ROLE_TARGET:  # from now on its DONEs have the tail if it offers it
                    self.done_stats = bool(msg.flags & P.FLAG_DONE_STATS)
                self.inbox.append(msg)
            except P.ProtocolError as exc:
                if exc.code != P.ErrorCode.UNKNOWN_TYPE:  # unknown types from a newer target are skipped
                    raise DriverError(f"bad message from target {self.where}: {exc}") from None

    def expect(self, cls: type, timeout: float, what: str) -> Any:
        """Wait for a message of type ``cls`` (skipping heartbeats); ERROR or a timeout raise DriverError."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise DriverError(f"target {self.where} did not answer {what} within {timeout:g} s")
            msgs = self.poll(left)
            for i, m in enumerate(msgs):
                if isinstance(m, P.Error):
                    raise DriverError(f"target {self.where} refused {what}: {m.code_name}: {m.text}")
                if isinstance(m, cls):
                    self.inbox.extend(msgs[i + 1:])
                    return m
                if not isinstance(m, (P.Heartbeat, P.Samples)):
                    raise DriverError(f"target {self.where} answered {what} with {m.TYPE.name}")

    def wait_done(self, timeout: float) -> P.Done | None:
        """The DONE that ends a run, if it comes within ``timeout`` (everything else is skipped)."""
        end = time.monotonic() + timeout
        try:
            while self.usable and time.monotonic() < end:
                for m in self.poll(end - time.monotonic()):
                    if isinstance(m, P.Done):
                        return m
        except DriverError:
            return None
        return None

    def close(self) -> None:
        self.dead = True
        self.sel.close()
        with contextlib.suppress(OSError):
            self.sock.close()


# --------------------------------------------------------------------------
# the driver


@dataclass
class _Stream:
    """Bookkeeping of the samples of one run as they arrive."""

    plan: ExperimentPlan
    heartbeat_s: float
    k: int = 0
    pending: list[P.Samples] = field(default_factory=list)
    t_start: float = field(default_factory=time.monotonic)
    last_data: float = field(default_factory=time.monotonic)
    hb_next: float = 0.0
    heartbeats: int = 0
    frames: int = 0
    batches: int = 0
    max_gap_s: float = 0.0

    def add(self, m: P.Samples, now: float, where: str) -> None:
        """Check one SAMPLES frame against the plan and queue it."""
        n, p = len(m), self.plan
        if m.k0 != self.k or n < 1 or m.k0 + n > p.n_samples:
            raise DriverError(f"target {where} sent samples {m.k0}..{m.k0 + n - 1}, expected from {self.k} (plan of {p.n_samples})")
        sl = slice(m.k0, m.k0 + n)
        if not (np.array_equal(m.r_m, p.r_m[sl]) and np.array_equal(m.d_V, p.d_V[sl])):
            raise DriverError(f"target {where} ran a reference or disturbance that differs from the plan near sample {m.k0}")
        self.k += n
        self.frames += 1
        self.max_gap_s = max(self.max_gap_s, now - self.last_data)
        self.last_data = now
        self.pending.append(m)

    def take(self) -> SampleBatch | None:
        """All queued samples as one batch (x1 unknown: NaN)."""
        if not self.pending:
            return None
        ms, self.pending = self.pending, []
        y = np.concatenate([m.y_m for m in ms])
        u = np.concatenate([m.u_V for m in ms])
        self.batches += 1
        return SampleBatch(k0=ms[0].k0, y_m=y, u_V=u, x1_m=np.full(y.size, np.nan))


def _unknown_codes(done: P.Done) -> str:
    """What of ``done``'s status and cause protocol v1 does not define ("unknown status 7"); empty if nothing."""
    out = [f"unknown {what} {code}" for what, code, known in (("status", done.status, P.DoneStatus), ("cause", done.cause, P.Cause))
           if code not in known.__members__.values()]
    return " and ".join(out)


def _interrupt_reason(exc: KeyboardInterrupt) -> str:
    """The ABORT reason for the target when the host is interrupted: Ctrl-C, or SIGTERM (:class:`Terminated`).

    A :class:`Terminated` carries its own reason (a pool worker raises one for Ctrl-C too, ``"interrupted
    (Ctrl-C)"``); a plain KeyboardInterrupt after the SIGTERM handler fired (its Terminated swallowed) is SIGTERM."""
    if isinstance(exc, Terminated):
        return f"host {exc.reason}"
    return "host terminated (SIGTERM)" if terminated() else "host interrupted (Ctrl-C)"


class RigDriver:
    """The ``rig`` driver: runs plans on a protocol-v1 target at ``target = "HOST:PORT"``.

    One TCP connection per run: ``load`` connects, says HELLO and uploads the
    plan (LOAD -> READY), ``run`` sends START and yields the SAMPLES as they
    arrive until DONE.  Timeouts come from ``cfg.link``.
    """

    name = "rig"

    def __init__(self, cfg: Config, target: str) -> None:
        self.cfg = cfg
        self.lp = cfg.link
        self.host, self.port = parse_target(target)
        self.target = f"{self.host}:{self.port}"
        self.target_hello: P.Hello | None = None
        self._link: _Link | None = None
        self._plan: ExperimentPlan | None = None
        self._end: RunEnd | None = None

    def describe(self) -> dict[str, Any]:
        """The driver's identity (what the target says about itself is in each run end's ``info``)."""
        return {"driver": "rig", "target": self.target, "protocol_version": P.VERSION, "link": dataclasses.asdict(self.lp)}

    def _target_info(self) -> Any:
        if self.target_hello is None:
            return None
        try:
            return json.loads(self.target_hello.info)
        except ValueError:
            return self.target_hello.info

    @property
    def end(self) -> RunEnd | None:
        return self._end

    def load(self, plan: ExperimentPlan) -> None:
        """Connect, HELLO, upload ``plan`` and wait for READY."""
        self._close()
        self._end, self._plan = None, None
        msg = load_message(plan)
        payload = msg.encode()
        link, hello = _Link.open(self.host, self.port, self.lp)
        self._link, self.target_hello = link, hello
        try:
            Ts = self.cfg.rig.Ts_s
            if abs(hello.Ts_s - Ts) > 1e-9 * Ts:  # the target's own check of a LOAD (docs/protocol.md, LOAD)
                raise DriverError(f"target {self.target} runs at Ts = {hello.Ts_s:g} s, this host's [rig] Ts_s is {Ts:g} s")
            if len(payload) > hello.max_payload:
                raise DriverError(f"plan {plan.key} needs a LOAD of {len(payload)} bytes; target {self.target} accepts at most {hello.max_payload}")
            link.send(msg, payload)
            ready = link.expect(P.Ready, self.lp.reply_timeout_s, "LOAD")
            if (ready.n_samples, ready.delay_samples, ready.load_crc32) != (plan.n_samples, plan.delay_samples, zlib.crc32(payload)):
                raise DriverError(f"target {self.target} acknowledged a different plan ({ready.n_samples} samples, "
                                  f"delay {ready.delay_samples}, crc {ready.load_crc32:08x})")
        except BaseException:
            self._abort("the host gave up loading the plan")
            raise
        self._plan = plan

    def run(self) -> Iterator[SampleBatch]:
        """START the loaded plan and yield its samples until DONE; see the module docstring for failures."""
        link, plan = self._link, self._plan
        if link is None or plan is None:
            raise DriverError("driver rig: load a plan before running it")
        st = _Stream(plan, self.lp.heartbeat_s)
        try:
            link.send(P.Start())
            st.hb_next = time.monotonic() + self.lp.heartbeat_s
            while self._end is None:
                failure = done = None
                try:
                    done = self._receive(link, st)
                except DriverError as exc:
                    failure = exc
                batch = st.take()
                bad = check_batch(plan, batch) if batch is not None and failure is None else None
                if bad is not None:
                    assert batch is not None
                    done = self._target_ended(link, done, batch, st)
                    if done is None:
                        failure = DriverError(f"target {self.target} reported {bad}, which the plan's limits forbid")
                if batch is not None:
                    yield batch
                if failure is not None:
                    self._fail(str(failure), st)
                if done is not None:
                    self._finish(done, st)
        except KeyboardInterrupt as exc:
            self._abort(_interrupt_reason(exc))
            raise
        except GeneratorExit:
            self._abort("the host ended the run (interrupted or failed)")
            raise
        finally:
            self._close()

    def _receive(self, link: _Link, st: _Stream) -> P.Done | None:
        """One wait on the link: queue the samples, heartbeat when due, detect a stall; the DONE if it came."""
        lp = self.lp
        timeout = min(st.hb_next, st.last_data + lp.reply_timeout_s) - time.monotonic()
        msgs = link.poll(timeout)
        now = time.monotonic()
        done = None
        for m in msgs:
            if isinstance(m, P.Samples):
                st.add(m, now, self.target)
            elif isinstance(m, P.Done):
                done = m
                break
            elif isinstance(m, P.Error):
                raise DriverError(f"target {self.target} reported {m.code_name}: {m.text}")
            elif not isinstance(m, P.Heartbeat):
                raise DriverError(f"target {self.target} sent {m.TYPE.name} during a run")
        if done is None and now >= st.hb_next:
            link.send(P.Heartbeat(st.heartbeats, now))
            st.heartbeats += 1
            st.hb_next = now + lp.heartbeat_s
        if done is None and now - st.last_data > lp.reply_timeout_s:
            raise DriverError(f"target {self.target} stalled: no samples for {lp.reply_timeout_s:g} s")
        return done

    def _target_ended(self, link: _Link, done: P.Done | None, batch: SampleBatch, st: _Stream) -> P.Done | None:
        """The DONE of a target that ended the run itself on the last sample of ``batch``, which broke
        the plan's limits (its stroke watchdog or its non-finite check fired); None if it did not."""
        lim = st.plan.limits
        if lim.violation(batch.u_V[:-1], batch.y_m[:-1]) is not None:
            return None  # the target ran on past a bad sample
        if done is None:  # the DONE follows the bad sample at once
            done = link.wait_done(min(_ABORT_GRACE_S, self.lp.reply_timeout_s))
        if done is not None and done.run_status != RunStatus.COMPLETE and done.n_samples == st.k:
            return done
        return None

    def _finish(self, done: P.Done, st: _Stream) -> None:
        """The run's end from the target's DONE: complete only if the host has every sample of the plan and the
        target says complete; a DONE that the protocol does not define fails the run as the target's fault."""
        unknown = _unknown_codes(done)
        if unknown:
            self._fail(f"target {self.target} sent DONE with {unknown}", st)
        if done.n_samples != st.k:
            self._fail(f"target {self.target} reports {done.n_samples} samples in DONE, the host received {st.k}", st)
        status, reason = self._verdict(done, st.k, st.plan.n_samples)
        self._end = RunEnd(status=status, reason=reason, n_samples=st.k, info=self._end_info(done, st))

    def _verdict(self, done: P.Done, received: int, n_plan: int) -> tuple[RunStatus, str]:
        """The status and reason of a run that ``done`` (of known status and cause) ended after ``received`` samples."""
        if done.run_status != RunStatus.COMPLETE:
            return done.run_status, done.reason or done.cause_name
        said = f"target {self.target} reported the run complete"
        if done.cause != P.Cause.COMPLETE:
            return RunStatus.ABORTED, f"{said} with cause {done.cause_name}"
        if received != n_plan:
            return RunStatus.ABORTED, f"{said} after {received} of {n_plan} samples"
        return RunStatus.COMPLETE, ""

    def _end_info(self, done: P.Done, st: _Stream) -> dict[str, Any]:
        elapsed = time.monotonic() - st.t_start
        wait = self._link.wait_s if self._link else 0.0
        return {
            "target": self.target, "target_info": self._target_info(), "cause": done.cause_name,
            "realtime": done.realtime, "deadline_misses": done.deadline_misses, "blocks": done.n_blocks,
            "max_lateness_s": done.max_lateness_s, "p99_lateness_s": done.p99_lateness_s,  # these three: None from a
            "late_samples": done.late_samples, "lateness_count": done.lateness_count,     # target without DONE_STATS
            "target_elapsed_s": done.elapsed_s,
            "output_V": done.output_V, "safe_output": done.safe_output,
            "host_elapsed_s": elapsed, "host_busy_fraction": max(0.0, 1.0 - wait / elapsed) if elapsed > 0 else 0.0,
            "host_max_gap_s": st.max_gap_s, "frames": st.frames, "heartbeats": st.heartbeats,
        }

    def _fail(self, reason: str, st: _Stream) -> None:
        msg = f"{reason} after {st.k} of {st.plan.n_samples} samples"
        raise DriverError(msg + self._abort(msg))

    def _abort(self, reason: str) -> str:
        """Send ABORT where the link allows, wait briefly for DONE, close; returns what the target confirmed."""
        link, self._link = self._link, None
        if link is None:
            return ""
        done = None
        try:
            if not link.dead:
                link.send(P.Abort(reason[:500]))
                done = link.wait_done(min(_ABORT_GRACE_S, self.lp.reply_timeout_s))
        except DriverError:
            pass
        finally:
            link.close()
        if done is not None and done.safe_output:
            return f"; the target applied its safe output ({done.output_V:g} V)"
        return ""

    def stop(self, success: bool = False) -> None:
        """End the run now: ``success=False`` sends ABORT, ``True`` STOP (both make the target safe).

        Called while Ctrl-C or SIGTERM is being handled (the engine's interrupt handler), the ABORT names it."""
        if self._link is None:
            return
        if not success:
            handling = sys.exc_info()[1]
            self._abort(_interrupt_reason(handling) if isinstance(handling, KeyboardInterrupt) else "stopped by the host")
            return
        link = self._link
        try:
            link.send(P.Stop("stopped by the host"))
            done = link.wait_done(self.lp.reply_timeout_s)
            if done is not None and self._plan is not None:
                unknown = _unknown_codes(done)
                status, reason = ((RunStatus.ABORTED, f"target {self.target} sent DONE with {unknown}") if unknown
                                  else self._verdict(done, done.n_samples, self._plan.n_samples))
                self._end = RunEnd(status=status, reason=reason, n_samples=done.n_samples,
                                   info={"cause": done.cause_name, "output_V": done.output_V, "safe_output": done.safe_output})
        except DriverError:
            pass
        finally:
            self._close()

    def _close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()


# --------------------------------------------------------------------------
# checks


def ping(target: str, cfg: Config | None = None, count: int = 3) -> dict[str, Any]:
    """Connect to ``target``, exchange HELLO and ``count`` heartbeat echoes.

    Returns
    -------
    dict
        ``target``, ``protocol_version``, ``name``, ``realtime``, ``simulated``,
        ``Ts_s``, ``max_payload_bytes``, ``info`` (the target's description),
        ``connect_s`` (connect + HELLO) and the round trips ``rtt_s`` [s].

    Raises
    ------
    DriverError
        If the target cannot be reached or does not speak protocol v1.
    """
    lp = (cfg or load_config()).link
    host, port = parse_target(target)
    if not 1 <= count <= MAX_PING_COUNT:
        raise InputError(f"--count must be in 1..{MAX_PING_COUNT}, got {count}")
    t0 = time.monotonic()
    link, hello = _Link.open(host, port, lp)
    t_hello = time.monotonic() - t0
    rtts = []
    try:
        for i in range(count):
            t = time.monotonic()
            link.send(P.Heartbeat(i, t))
            while link.expect(P.Heartbeat, lp.reply_timeout_s, "HEARTBEAT").counter != i:
                pass
            rtts.append(time.monotonic() - t)
    finally:
        link.close()
    try:
        info: Any = json.loads(hello.info)
    except ValueError:
        info = hello.info
    return {
        "target": f"{host}:{port}", "protocol_version": hello.version, "name": hello.name,
        "realtime": bool(hello.flags & P.FLAG_REALTIME), "simulated": bool(hello.flags & P.FLAG_SIMULATED),
        "Ts_s": hello.Ts_s, "max_payload_bytes": hello.max_payload, "info": info, "connect_s": t_hello,
        "rtt_s": rtts, "rtt_min_s": min(rtts), "rtt_median_s": statistics.median(rtts), "rtt_max_s": max(rtts),
    }
