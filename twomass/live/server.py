"""The live view's server: :class:`LiveServer`, ``--live [HOST:]PORT`` and its observers (the package docstring says how it works)."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from ..errors import InputError
from ..record import (
    SAMPLE_MESSAGE_BYTES,
    SAMPLE_SCHEMA_ENCODING,
    SAMPLE_SCHEMA_NAME,
    SAMPLE_TOPIC,
    STATUS_SCHEMA,
    STATUS_TOPIC,
    encode_samples,
    log_times_ns,
    sample_schema,
    status_message,
)
from ..status import RunStatus
from .front import CLIENT_STALL_S, Front

if TYPE_CHECKING:
    from ..record import RunObserver

__all__ = [
    "BACKLOG_MESSAGES",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "PREVIEW_RATE_HZ",
    "REALTIME_SLACK_S",
    "STATUS_PERIOD_S",
    "STOP_GRACE_S",
    "STOP_TIMEOUT_S",
    "LiveServer",
    "check_live_wait",
    "live_observers",
    "parse_live_address",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
BACKLOG_MESSAGES = 16384
"""Messages the server buffers per client before it drops the oldest (about 3 s of a 5 kHz run)."""
REALTIME_SLACK_S = 0.5
"""A batch of samples whose end is ahead of real time (``k * Ts`` against the wall time since the run
started) by at most this much [s] is streamed in full (the rig's clock against the host's, its batching)."""
PREVIEW_RATE_HZ = 1000.0
"""Sample messages a second of wall time at most for a run ahead of real time (an unpaced twin)."""
PREVIEW_BURST_S = 0.05
"""A preview's largest burst, in seconds of :data:`PREVIEW_RATE_HZ`."""
STATUS_PERIOD_S = 1.0
"""A running run repeats its ``/run`` status this often [s wall] (with its sample count so far)."""
STOP_GRACE_S = 0.25
"""How long a stopping server waits for its queues to reach the subscribed clients [s] (a fixed time, never a client)."""
STOP_TIMEOUT_S = 0.75
"""How long a stopping server waits for the SDK's own stop [s] before it closes every connection itself
(the SDK's stop waits for a client that does not read): stopping takes at most about 2 s in all."""

_USAGE = "--live takes [HOST:]PORT with PORT in 1..65535"


def parse_live_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as ``(host, port)``; the host defaults to :data:`DEFAULT_HOST`.

    An IPv6 host is written in brackets: ``[::1]:8765``.

    Raises
    ------
    InputError
        Empty, a non-numeric port, a port outside 1..65535, or an empty host before the colon.
    """
    s = str(text).strip()
    if not s:
        raise InputError(f"{_USAGE}, got an empty value")
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise InputError(f"{_USAGE} (an IPv6 host in brackets: [::1]:8765), got '{s}'")
    if sep and not host.strip():
        raise InputError(f"{_USAGE}, got an empty host in '{s}'")
    if not port_s:
        raise InputError(f"{_USAGE}, got no port in '{s}'")
    if not port_s.isascii() or not port_s.isdigit():
        raise InputError(f"{_USAGE}, got a port that is not a number in '{s}'")
    port = int(port_s)
    if not 1 <= port <= 65535:
        raise InputError(f"{_USAGE}, got port {port}")
    return host.strip(), port


def check_live_wait(address: str | None, wait_s: float | None) -> None:
    """``--live-wait SECONDS`` makes sense: with ``--live``, and a finite time of at least 0 s.

    Raises
    ------
    InputError
        As one line.
    """
    if wait_s is None:
        return
    if address is None:
        raise InputError("--live-wait needs --live [HOST:]PORT (it waits for a viewer of the live view)")
    if not (np.isfinite(wait_s) and wait_s >= 0):
        raise InputError(f"--live-wait takes SECONDS >= 0, got {wait_s:g}")


class LiveServer:
    """A Foxglove WebSocket server that streams runs as they execute; a :class:`~twomass.record.RunObserver`.

    Parameters
    ----------
    host : str
        Address to listen on (default loopback only; ``0.0.0.0`` for every interface).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` once started).
    name : str
        The server's name, as Foxglove shows it.
    backlog : int
        Messages buffered per client before the oldest are dropped.
    realtime_slack_s : float
        How far ahead of real time a batch may be and still be streamed in full [s] (see the module docstring).
    preview_hz : float
        Sample messages a second of wall time at most for a run further ahead (``inf``: every sample).
    wait_s : float, optional
        ``--live-wait``: :meth:`wait_for_viewer` holds each run's start until a client subscribes
        to ``/samples``, at most this long [s]; None (default) never holds a run.
    say : callable, optional
        Where its few lines for the person at the command line go (the wait); default nowhere.
    tell_waiting : bool
        Also say that it waits and where to connect (on a terminal); that the time ran out is always said.
    client_stall_s : float
        A client that takes no byte for this long while bytes wait for it is dropped [s].

    Use it as a context manager (``with LiveServer(...) as live``), or call
    :meth:`start` and :meth:`stop`.  It streams one run at a time, in the
    engine's thread.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "twomass",
                 backlog: int = BACKLOG_MESSAGES, realtime_slack_s: float = REALTIME_SLACK_S,
                 preview_hz: float = PREVIEW_RATE_HZ, wait_s: float | None = None, say: Callable[[str], None] | None = None,
                 tell_waiting: bool = False, client_stall_s: float = CLIENT_STALL_S) -> None:
        self.host = host
        self._port = int(port)
        self.name = name
        self.backlog = int(backlog)
        self.realtime_slack_s = float(realtime_slack_s)
        self.preview_hz = float(preview_hz)
        self.wait_s = None if wait_s is None else float(wait_s)
        self._say = say
        self.tell_waiting = bool(tell_waiting)
        self.client_stall_s = float(client_stall_s)
        self._run_t = 0.0
        self._server: Any = None
        self._front: Front | None = None
        self._latched: tuple[bytes, int] | None = None  # the current /run status (message, log time), for a new subscriber
        self._subscribed = threading.Event()  # set by the server's thread when a client subscribes to /samples
        self._ctx: Any = None
        self._samples_ch: Any = None
        self._status_ch: Any = None
        self._meta: dict[str, Any] = {}
        self._start_ns = 0
        self._Ts_s = float("nan")
        self._tokens = 0.0
        self._token_t = 0.0
        self._status_t = 0.0
        self.sent = 0
        """Sample messages handed to the server (for every subscribed client) since it started."""
        self.busy_s = 0.0
        """Time the engine spent in :meth:`samples` [s]: what streaming held the runs up by, directly."""
        self.error: str | None = None
        """Why streaming stopped, if the SDK ever failed (the runs go on without the live view)."""

    # ------------------------------------------------------------------ server

    @property
    def port(self) -> int:
        """The port it listens on (the one chosen, once started with port 0)."""
        return self._front.port if self._front is not None else self._port

    @property
    def front(self) -> Front | None:
        """The connections' front door (:mod:`twomass.live.front`), while it runs."""
        return self._front

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``, what to open in Foxglove."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def channel_ids(self) -> dict[str, int]:
        """``topic -> channel id`` of the two channels (once started)."""
        return {ch.topic(): int(ch.id()) for ch in (self._samples_ch, self._status_ch) if ch is not None}

    def subscribed(self) -> bool:
        """Whether a client subscribes to ``/samples`` now."""
        return self._samples_ch is not None and bool(self._samples_ch.has_sinks())

    def start(self) -> Self:
        """Listen; the channels are advertised to every client that connects.

        Raises
        ------
        InputError
            The address cannot be listened on (port in use, unknown host), as one line.
        """
        if self._server is not None:
            return self
        import foxglove

        where = f"[{self.host}]" if ":" in self.host else self.host
        try:  # the address of --live is the front's (twomass.live.front: it also admits foxglove.websocket.v1)
            front = Front(self.host, self._port, stall_s=self.client_stall_s)
        except (OSError, ValueError, OverflowError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc) or type(exc).__name__
            raise InputError(f"--live {where}:{self._port}: cannot listen: {why}") from None
        # its own context, kept while the server runs: nothing else logged in this process reaches the viewer
        self._ctx = ctx = foxglove.Context()
        self._samples_ch = foxglove.Channel(SAMPLE_TOPIC, message_encoding=SAMPLE_SCHEMA_ENCODING, context=ctx,
                                            schema=foxglove.Schema(name=SAMPLE_SCHEMA_NAME, encoding=SAMPLE_SCHEMA_ENCODING,
                                                                   data=sample_schema()))
        self._status_ch = foxglove.Channel(STATUS_TOPIC, schema=STATUS_SCHEMA, context=ctx)
        try:  # the SDK's server on a free loopback port, reached through the front only
            self._server = foxglove.start_server(name=self.name, host="127.0.0.1", port=0, context=ctx,
                                                 message_backlog_size=self.backlog, server_listener=self._listener())
        except (RuntimeError, OSError, ValueError, OverflowError) as exc:
            front.close()
            self._close_channels()
            why = str(exc).removeprefix("FoxgloveError: ").strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"--live {where}:{self._port}: cannot start the live server: {why}") from None
        front.start(int(self._server.port))
        self._front = front
        return self

    def _listener(self) -> Any:
        """The SDK's server listener: a new subscriber to ``/run`` gets the current status at once, one to ``/samples`` ends a wait.

        The protocol has no latched topics, and foxglove-sdk 0.30 neither: the status
        is logged again when a client subscribes (in the server's thread; it reaches the
        new subscriber, and again the others, which changes nothing for them).
        """
        from foxglove.websocket import ServerListener

        live = self

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                try:
                    if channel.topic == SAMPLE_TOPIC:
                        live._subscribed.set()
                    elif channel.topic == STATUS_TOPIC:
                        latched, ch = live._latched, live._status_ch
                        if latched is not None and ch is not None:
                            ch.log(latched[0], log_time=latched[1])
                except Exception:  # never into the server (nor the run)
                    pass

        return Listener()

    def stop(self) -> None:
        """Stop listening and disconnect the clients, after :data:`STOP_GRACE_S` if one is subscribed.

        The grace lets the server send what it holds -- the last run's final
        status -- to a client that reads; it is waited for whatever the clients do.
        A client that has not read for the grace is dropped, and whatever the SDK's
        own stop waits for, every connection is closed after :data:`STOP_TIMEOUT_S`.
        """
        server, self._server = self._server, None
        front, self._front = self._front, None
        stopper: threading.Thread | None = None
        if server is not None:
            if front is not None:
                front.stall_s = min(front.stall_s, STOP_GRACE_S)  # a client that has not read for the grace goes now
            with contextlib.suppress(Exception):
                if any(ch is not None and ch.has_sinks() for ch in (self._samples_ch, self._status_ch)):
                    time.sleep(STOP_GRACE_S)
            # the SDK's stop closes each connection with a closing handshake and waits for a client that does not
            # read until its socket goes: it gets STOP_TIMEOUT_S, then the front closes every connection itself
            stopper = threading.Thread(target=_quietly, args=(server.stop,), name="twomass-live-stop", daemon=True)
            stopper.start()
            stopper.join(STOP_TIMEOUT_S)
        if front is not None:
            front.close()
        if stopper is not None:
            stopper.join(STOP_TIMEOUT_S)  # a daemon: should the SDK still hang, the process does not wait for it
        self._close_channels()

    def _close_channels(self) -> None:
        for ch in (self._samples_ch, self._status_ch):
            if ch is not None:
                with contextlib.suppress(Exception):
                    ch.close()
        self._samples_ch = self._status_ch = self._ctx = None

    def __enter__(self) -> Self:
        """Started (see :meth:`start`)."""
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        """Stopped."""
        self.stop()

    # ------------------------------------------------------------------ RunObserver

    def _failed(self, exc: BaseException) -> None:
        """The SDK raised: the live view ends here, the run goes on."""
        self.error = f"{type(exc).__name__}: {exc}"
        self._samples_ch = self._status_ch = None

    def _status(self, status: str, reason: str, samples: int, log_ns: int) -> None:
        """The run's status on ``/run``, and kept for whoever subscribes later (latched)."""
        ch = self._status_ch
        if ch is None:
            return
        try:
            msg = status_message(self._meta, status, reason, samples)
            self._latched = (msg, int(log_ns))
            if ch.has_sinks():
                ch.log(msg, log_time=int(log_ns))
        except Exception as exc:  # never into the run
            self._failed(exc)

    def run_started(self, meta: Mapping[str, Any], start_ns: int) -> None:
        """A run begins: ``running`` on ``/run``, logged at its start [ns, UTC]."""
        self._meta = dict(meta)
        self._start_ns = int(start_ns)
        self._Ts_s = float(meta.get("Ts_s", float("nan")))
        self._run_t = self._token_t = self._status_t = time.monotonic()
        self._tokens = self.preview_hz * PREVIEW_BURST_S if np.isfinite(self.preview_hz) else np.inf
        self._status(RunStatus.RUNNING, "", 0, self._start_ns)

    def wait_for_viewer(self, run_id: str = "the next run") -> bool:
        """``--live-wait``: return once a client subscribes to ``/samples``, or once :attr:`wait_s` has passed;
        True if it waited at all.

        A :class:`~twomass.record.ViewerWait`: the engine calls it before :meth:`run_started` and
        before the driver starts, so a viewer who subscribes while it waits sees run ``run_id`` from
        its first sample on (and its status as it starts; ``/run`` is latched).  Without
        ``wait_s``, with a subscriber already there, or once streaming failed, it returns at
        once.  Ctrl-C ends the wait (and the run, as aborted).
        """
        if self.wait_s is None or self._samples_ch is None or self.subscribed():
            return False
        run = run_id
        if self.tell_waiting:
            self._tell(f"live: run {run} waits up to {self.wait_s:g} s for a viewer: in Foxglove, Open connection -> "
                       f"Foxglove WebSocket -> {self.url} (layout: twomass live layout)")
        deadline = time.monotonic() + self.wait_s
        while not self.subscribed():
            left = deadline - time.monotonic()
            if left <= 0:
                self._tell(f"live: no viewer subscribed to {SAMPLE_TOPIC} on {self.url} within {self.wait_s:g} s: run {run} starts without one")
                return True
            self._subscribed.wait(min(left, 0.1))  # set by the server's thread; re-checked: a subscriber may also leave
            self._subscribed.clear()
        if self.tell_waiting:
            self._tell(f"live: a viewer subscribed: run {run} starts")
        return True

    def _tell(self, line: str) -> None:
        if self._say is not None:
            with contextlib.suppress(Exception):
                self._say(line)

    def samples(self, k: np.ndarray, cols: Mapping[str, np.ndarray], log_ns: np.ndarray) -> None:
        """Samples ``k`` on ``/samples``, each logged at its ``log_ns`` [ns, UTC] (every n-th when faster than the cap)."""
        t0 = time.perf_counter()
        try:
            self._log_samples(k, cols, log_ns)
        finally:
            self.busy_s += time.perf_counter() - t0

    def _log_samples(self, k: np.ndarray, cols: Mapping[str, np.ndarray], log_ns: np.ndarray) -> None:
        ch = self._samples_ch
        if ch is None:
            return
        now = time.monotonic()
        if np.isfinite(self.preview_hz):
            self._tokens = min(self.preview_hz * PREVIEW_BURST_S, self._tokens + (now - self._token_t) * self.preview_hz)
        self._token_t = now
        n = len(k)
        if n and ch.has_sinks():
            ahead_s = (int(k[-1]) + 1) * self._Ts_s - (now - self._run_t)  # NaN (no Ts): taken as real time
            take: np.ndarray | None = None  # every sample
            if ahead_s > self.realtime_slack_s and self._tokens < n:  # a preview: every n-th
                m = int(self._tokens)
                take = np.linspace(0, n - 1, m).astype(np.int64) if m >= 1 else np.zeros(0, dtype=np.int64)
            if take is None:  # in real time: the preview's budget is not touched
                sel, times = cols, np.asarray(log_ns).tolist()
            else:
                sel, times = {name: np.asarray(v)[take] for name, v in cols.items()}, np.asarray(log_ns)[take].tolist()
                self._tokens -= take.size
            data = encode_samples(sel).tobytes()
            log = ch.base.log  # the SDK's channel itself: the Python wrapper re-checks the type per message
            size = SAMPLE_MESSAGE_BYTES
            try:
                for i, t in enumerate(times):
                    log(data[i * size:(i + 1) * size], t, None)
            except Exception as exc:  # never into the run
                self._failed(exc)
                return
            self.sent += len(times)
        if n and now - self._status_t >= STATUS_PERIOD_S:
            self._status_t = now
            self._status(RunStatus.RUNNING, "", int(k[-1]) + 1, int(log_ns[-1]))

    def run_finished(self, status: str, reason: str, samples: int) -> None:
        """The run ended: its status on ``/run``, logged one period after its last sample."""
        if np.isfinite(self._Ts_s):
            end_ns = int(log_times_ns(self._start_ns, np.asarray([samples]), self._Ts_s)[0])
        else:
            end_ns = time.time_ns()
        self._status(str(status), reason, samples, end_ns)


def _quietly(fn: Callable[[], object]) -> None:
    """``fn()``, its exception ignored (the SDK's stop, in a thread of its own)."""
    with contextlib.suppress(Exception):
        fn()


def _sdk_logging() -> None:
    """The SDK's own diagnostics off the command line's stderr, unless ``FOXGLOVE_LOG_LEVEL`` asks for them.

    They concern the viewers (a browser tab closed without a closing handshake,
    a client that is not Foxglove), not the run, and would print between the
    result lines.  ``FOXGLOVE_LOG_LEVEL=info`` shows them.
    """
    import logging

    import foxglove

    if os.environ.get("FOXGLOVE_LOG_LEVEL"):
        foxglove.set_log_level()  # the variable's level, through logging.basicConfig
    else:
        logger = logging.getLogger("foxglove")
        if logger.level == logging.NOTSET and not logger.handlers:  # left alone if the application configured it
            logger.setLevel(logging.CRITICAL)


@contextlib.contextmanager
def live_observers(address: str | None, announce: Callable[[str], None] | None = None, wait_s: float | None = None,
                   tell_waiting: bool = False) -> Iterator[tuple[RunObserver, ...]]:
    """The observers of ``--live [HOST:]PORT`` (and ``--live-wait``): a started :class:`LiveServer`, or none without an address.

    Parameters
    ----------
    address : str or None
        ``[HOST:]PORT`` (:func:`parse_live_address`); None streams nothing.
    announce : callable, optional
        Called once with ``"live: Foxglove WebSocket on ws://HOST:PORT"`` when the server listens,
        and with the lines of the wait.
    wait_s : float, optional
        ``--live-wait SECONDS``: hold each run until a client subscribes to ``/samples``, at most this long.
    tell_waiting : bool
        Say that a run waits and where to connect (on a terminal); that the time ran out is always said.

    Raises
    ------
    InputError
        A bad address or one that cannot be listened on, a wait without an address or below 0 s, before anything runs.
    """
    if wait_s is not None:
        check_live_wait(address, wait_s)
    if address is None:
        yield ()
        return
    host, port = parse_live_address(address)
    _sdk_logging()
    with LiveServer(host, port, wait_s=wait_s, say=announce, tell_waiting=tell_waiting) as live:
        if announce:
            announce(f"live: Foxglove WebSocket on {live.url}")
        yield (live,)
