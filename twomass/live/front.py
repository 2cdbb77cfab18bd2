"""The live view's front door: a loopback TCP front before the SDK's server that also admits ``foxglove.websocket.v1``.

The Foxglove WebSocket protocol was published as the subprotocol
``foxglove.websocket.v1`` (``@foxglove/ws-protocol``, Foxglove Studio, Lichtblick,
every tool built on them); the SDK's server (foxglove-sdk 0.30) speaks the same
protocol under the name ``foxglove.sdk.v1`` (and ``foxglove.sdk.v1.1``) and
answers a handshake that offers only the old name with HTTP 400 -- it has no
option to accept it, and its handshake is compiled Rust.  So the server listens
on a free loopback port and :class:`Front` listens on the address of ``--live``:
for each connection it reads the client's HTTP upgrade request, and if the
client offers ``foxglove.websocket.v1`` but no ``foxglove.sdk.*`` name it offers
``foxglove.sdk.v1`` to the SDK in its place and renames the SDK's choice back
in the response (the protocols are the same; Foxglove says so); then it pipes
the bytes both ways unchanged.  A client that offers a new name goes through
untouched.  One thread serves every connection (``selectors``, non-blocking
sockets), and it never waits on a client:

* at most :data:`CLIENT_BUFFER_BYTES` wait for a client; beyond that the front
  stops reading from the SDK, whose per-client queue then drops the oldest
  messages as it does for a slow client that it serves directly;
* a client that accepts no byte for :data:`CLIENT_STALL_S` while bytes wait
  for it is dropped (it may connect again);
* what a client sends is read at most at :data:`CLIENT_RATE_BPS` (a Foxglove
  client sends a few subscriptions), so a client that floods requests cannot
  keep the SDK, or the interpreter, busy;
* :meth:`Front.close` closes every connection at once, so stopping never
  waits for a client -- the SDK's own ``stop`` waits for a client that does not
  read until its socket goes away.

The extra hop costs a wake-up of this thread per burst of messages: on the
development VM (2 cores) the median delivery time of a 5 kHz stream grows by
about 0.1 ms (the README's live section has the numbers).
"""

from __future__ import annotations

import contextlib
import errno
import selectors
import socket
import struct
import threading
import time

__all__ = [
    "CLIENT_BUFFER_BYTES",
    "CLIENT_RATE_BPS",
    "CLIENT_STALL_S",
    "HANDSHAKE_TIMEOUT_S",
    "MAX_CONNECTIONS",
    "NEW_SUBPROTOCOLS",
    "OLD_SUBPROTOCOL",
    "Front",
    "rename_request",
    "rename_response",
]

OLD_SUBPROTOCOL = "foxglove.websocket.v1"
"""The protocol's published name (ws-protocol's specification, ``@foxglove/ws-protocol``, Lichtblick, Foxglove Studio)."""
NEW_SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.sdk.v1.1")
"""The names the SDK's server accepts; the first is what the front offers it for the old name."""
CLIENT_BUFFER_BYTES = 256 * 1024
"""Bytes the front holds for one client (and for the SDK from one client) before it stops reading the other side."""
CLIENT_STALL_S = 5.0
"""A client that takes no byte for this long while bytes wait for it is dropped [s]."""
CLIENT_RATE_BPS = 64 * 1024
"""What the front reads of one client a second at most [bytes/s] (a burst of up to 4 s of it at once)."""
HANDSHAKE_TIMEOUT_S = 10.0
"""A connection whose upgrade is not done by then is closed [s]."""
MAX_CONNECTIONS = 32
"""Connections served at once; one more is closed as it arrives."""
HEAD_LIMIT_BYTES = 16 * 1024
"""The largest HTTP head (request or response) the front reads."""
_CHUNK = 1 << 16


def _offered(lines: list[bytes]) -> list[str]:
    """The subprotocols a request's header lines offer, in order."""
    out: list[str] = []
    for line in lines:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol":
            out.extend(v.strip() for v in value.decode("latin-1").split(",") if v.strip())
    return out


def rename_request(head: bytes) -> tuple[bytes, bool]:
    """An upgrade request's head (up to and without the blank line) as the SDK accepts it; and whether it was renamed.

    A request that offers :data:`OLD_SUBPROTOCOL` and none of :data:`NEW_SUBPROTOCOLS`
    offers ``foxglove.sdk.v1`` instead (its other header lines unchanged); any other is
    returned as it is (the SDK refuses it if it offers neither).
    """
    lines = head.split(b"\r\n")
    offered = _offered(lines[1:])
    if OLD_SUBPROTOCOL not in offered or any(p in offered for p in NEW_SUBPROTOCOLS):
        return head, False
    kept = [line for line in lines[1:] if line.partition(b":")[0].strip().lower() != b"sec-websocket-protocol"]
    return b"\r\n".join([lines[0], *kept, f"Sec-WebSocket-Protocol: {NEW_SUBPROTOCOLS[0]}".encode()]), True


def rename_response(head: bytes) -> bytes:
    """The SDK's upgrade response head with its chosen ``foxglove.sdk.v1`` named :data:`OLD_SUBPROTOCOL` again."""
    lines = head.split(b"\r\n")
    for i, line in enumerate(lines):
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol" and value.strip() == NEW_SUBPROTOCOLS[0].encode():
            lines[i] = name + b": " + OLD_SUBPROTOCOL.encode()
    return b"\r\n".join(lines)


class _Link:
    """One client's connection and the front's connection to the SDK for it."""

    __slots__ = ("backend", "backend_eof", "client", "connecting", "down", "head", "masks", "phase", "renamed",
                 "t_open", "t_progress", "t_tokens", "tokens", "up")

    REQUEST, RESPONSE, OPEN = 0, 1, 2

    def __init__(self, client: socket.socket, now: float) -> None:
        self.client = client
        self.backend: socket.socket | None = None
        self.phase = self.REQUEST
        self.head = bytearray()  # the HTTP head being read (request, then response)
        self.up = bytearray()    # client -> SDK
        self.down = bytearray()  # SDK -> client
        self.renamed = False
        self.connecting = False
        self.backend_eof = False
        self.t_open = self.t_progress = self.t_tokens = now
        self.tokens = float(4 * CLIENT_RATE_BPS)
        self.masks: dict[socket.socket, int] = {}


class Front:
    """The front of the live view: listens on ``(host, port)`` and forwards each connection to the SDK's server.

    Parameters
    ----------
    host, port : str, int
        Where to listen (``port`` 0: a free one, see :attr:`port`).  Bound when
        constructed, so a port in use is an ``OSError`` here.
    stall_s : float
        :data:`CLIENT_STALL_S`, for tests.

    Call :meth:`start` with the SDK's address once it listens, and :meth:`close` to end.
    """

    def __init__(self, host: str, port: int, *, stall_s: float = CLIENT_STALL_S) -> None:
        family, *_, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        self._listener = socket.create_server(addr, family=family, backlog=MAX_CONNECTIONS)
        self._listener.setblocking(False)
        self.port = int(self._listener.getsockname()[1])
        self.stall_s = float(stall_s)
        self._backend: tuple[str, int] = ("127.0.0.1", 0)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._links: list[_Link] = []
        self._sel: selectors.BaseSelector | None = None
        self.accepted = 0
        """Connections accepted since it started."""
        self.renamed = 0
        """Of them, those that offered only ``foxglove.websocket.v1``."""
        self.dropped = 0
        """Clients dropped for not reading (:data:`CLIENT_STALL_S`)."""
        self.error: str | None = None
        """Why the front stopped serving, if it ever failed."""

    @property
    def connections(self) -> int:
        """Connections open now."""
        return len(self._links)

    def start(self, backend_port: int) -> None:
        """Serve, forwarding to the SDK's server on ``127.0.0.1:backend_port``."""
        self._backend = ("127.0.0.1", int(backend_port))
        self._thread = threading.Thread(target=self._serve, name="twomass-live-front", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 1.0) -> None:
        """Close the listener and every connection at once (waits at most ``timeout_s`` for the thread)."""
        self._stopping = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._thread is None or not self._thread.is_alive():
            self._close_all()

    # ------------------------------------------------------------------ the thread

    def _serve(self) -> None:
        self._sel = sel = selectors.DefaultSelector()
        sel.register(self._listener, selectors.EVENT_READ)
        sel.register(self._wake_r, selectors.EVENT_READ)
        try:
            while not self._stopping:
                for link in list(self._links):
                    try:
                        self._interest(sel, link)
                    except (OSError, ValueError, KeyError):  # a socket gone bad: its link goes
                        self._drop(link)
                for key, mask in sel.select(0.1):  # the housekeeping below runs at least every 0.1 s
                    if key.fileobj is self._listener:
                        self._accept()
                    elif key.fileobj is self._wake_r:
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(64)
                    else:
                        link, is_client = key.data
                        if link in self._links:
                            self._event(link, is_client, mask)
                self._housekeeping(time.monotonic())
        except Exception as exc:  # a bug or the selector failing: the live view ends, quietly (the runs go on)
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._close_all()
            sel.close()

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. out of descriptors: the client goes, the front stays
                return
            if len(self._links) >= MAX_CONNECTIONS:
                sock.close()
                continue
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._links.append(_Link(sock, time.monotonic()))
            self.accepted += 1

    def _interest(self, sel: selectors.BaseSelector, link: _Link) -> None:
        """(Re-)register the link's sockets for what they can do now."""
        R, W = selectors.EVENT_READ, selectors.EVENT_WRITE
        want = {link.client: (R if len(link.up) < CLIENT_BUFFER_BYTES and link.tokens >= 1 else 0) | (W if link.down else 0)}
        if link.backend is not None:
            reading = link.phase != _Link.REQUEST and not link.backend_eof and len(link.down) < CLIENT_BUFFER_BYTES
            want[link.backend] = (R if reading else 0) | (W if link.connecting or link.up else 0)
        for sock, mask in want.items():
            had = link.masks.get(sock, 0)
            if mask == had:
                continue
            if had and mask:
                sel.modify(sock, mask, (link, sock is link.client))
            elif mask:
                sel.register(sock, mask, (link, sock is link.client))
            else:
                sel.unregister(sock)
            link.masks[sock] = mask

    def _event(self, link: _Link, is_client: bool, mask: int) -> None:
        try:
            if mask & selectors.EVENT_WRITE:
                if is_client:
                    self._flush_down(link)
                else:
                    self._flush_up(link, writable=True)
            if mask & selectors.EVENT_READ and link in self._links:
                if is_client:
                    self._read_client(link)
                else:
                    self._read_backend(link)
        except (OSError, ValueError):  # a reset, a refused connection to the SDK: the link goes
            self._drop(link)

    def _read_client(self, link: _Link) -> None:
        data = _recv(link.client, int(min(_CHUNK, CLIENT_BUFFER_BYTES - len(link.up), link.tokens)))
        if data is None:
            return
        if not data:  # the client is gone: so is its connection to the SDK
            self._drop(link)
            return
        link.tokens -= len(data)
        if link.phase != _Link.REQUEST:
            link.up += data
            self._flush_up(link)
            return
        parts = self._head(link, data)
        if parts is None:
            return
        request, link.renamed = rename_request(parts[0])
        self.renamed += link.renamed
        link.up += request + parts[1]
        link.phase = _Link.RESPONSE
        backend = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        backend.setblocking(False)
        with contextlib.suppress(OSError):
            backend.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link.backend = backend
        rc = backend.connect_ex(self._backend)
        if rc not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            raise OSError(rc, "cannot reach the live server")
        link.connecting = rc != 0
        self._flush_up(link)

    def _read_backend(self, link: _Link) -> None:
        assert link.backend is not None
        data = _recv(link.backend, min(_CHUNK, CLIENT_BUFFER_BYTES - len(link.down)))
        if data is None:
            return
        if not data:  # the SDK closed it: what it sent still goes to the client, then the client is closed
            link.backend_eof = True
            if not link.down:
                self._drop(link)
            return
        if link.phase == _Link.RESPONSE:
            parts = self._head(link, data)
            if parts is None:
                return
            data = (rename_response(parts[0]) if link.renamed else parts[0]) + parts[1]
            link.phase = _Link.OPEN
        if not link.down:
            link.t_progress = time.monotonic()  # the stall clock starts when bytes begin to wait
        link.down += data
        self._flush_down(link)

    def _head(self, link: _Link, data: bytes) -> tuple[bytes, bytes] | None:
        """An HTTP head read in pieces: ``(head, what follows it)`` once whole, else None (too long: the link goes)."""
        link.head += data
        end = link.head.find(b"\r\n\r\n")
        if end < 0:
            if len(link.head) > HEAD_LIMIT_BYTES:
                self._drop(link)
            return None
        parts = bytes(link.head[:end]), bytes(link.head[end:])
        link.head.clear()
        return parts

    def _flush_up(self, link: _Link, writable: bool = False) -> None:
        """Send what waits for the SDK (``writable``: the socket said so, which also ends a connect in progress)."""
        if link.backend is None:
            return
        if link.connecting:
            if not writable:
                return
            err = link.backend.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                raise OSError(err, "cannot reach the live server")
            link.connecting = False
        while link.up:
            try:
                n = link.backend.send(link.up[:_CHUNK])
            except (BlockingIOError, InterruptedError):
                return
            del link.up[:n]

    def _flush_down(self, link: _Link) -> None:
        while link.down:
            try:
                n = link.client.send(link.down[:_CHUNK])
            except (BlockingIOError, InterruptedError):
                return
            del link.down[:n]
            link.t_progress = time.monotonic()
        if link.backend_eof:
            self._drop(link)

    def _housekeeping(self, now: float) -> None:
        for link in list(self._links):
            link.tokens = min(4.0 * CLIENT_RATE_BPS, link.tokens + (now - link.t_tokens) * CLIENT_RATE_BPS)
            link.t_tokens = now
            if link.phase != _Link.OPEN and now - link.t_open > HANDSHAKE_TIMEOUT_S:
                self._drop(link)
            elif link.down and now - link.t_progress > self.stall_s:
                self.dropped += 1
                self._drop(link)

    def _drop(self, link: _Link) -> None:
        """Close a link's sockets now, whatever waits in them."""
        if link not in self._links:
            return
        self._links.remove(link)
        for sock in (link.client, link.backend):
            if sock is None:
                continue
            if link.masks.get(sock) and self._sel is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._sel.unregister(sock)
            _hard_close(sock)

    def _close_all(self) -> None:
        for link in list(self._links):
            self._drop(link)
        for sock in (self._listener, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                sock.close()


def _recv(sock: socket.socket, n: int) -> bytes | None:
    """Up to ``n`` bytes; ``b""`` at the end of the stream, None when there is nothing to read now (or no room)."""
    if n < 1:
        return None
    try:
        return sock.recv(n)
    except (BlockingIOError, InterruptedError):
        return None


def _hard_close(sock: socket.socket) -> None:
    """Close at once, with a reset if bytes are still queued (the kernel does not keep trying to deliver them)."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    with contextlib.suppress(OSError):
        sock.close()
