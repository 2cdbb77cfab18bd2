"""``twomass bench``'s ``live_overhead``: what watching a run with ``--live`` costs it, and the viewer it is measured with.

The viewer is a WebSocket client written out by hand (the SDK ships none, and the benchmark
must not depend on a test library): :func:`ws_connect`, :func:`ws_text`, :func:`ws_frame`, and
:func:`drain`, which subscribes and reads everything as Foxglove would.  It runs as a process
of its own (``python -c "from twomass.bench.live import drain; ..."``), so this module imports
nothing heavy at the top.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from typing import TYPE_CHECKING

import numpy as np

from ..live import LiveServer
from ..processes import stop_process
from ..record import SAMPLE_TOPIC, STATUS_TOPIC

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["drain", "measure_overhead", "ws_connect", "ws_frame", "ws_text"]


def ws_connect(host: str, port: int, timeout_s: float = 10.0) -> tuple[socket.socket, bytearray]:
    """A WebSocket connection by hand (the SDK ships no client).

    The SDK's server speaks the Foxglove WebSocket protocol as ``foxglove.sdk.v1``,
    the same protocol as ``foxglove.websocket.v1`` under its new name; both are offered.
    Returns the socket and what was read past the handshake.
    """
    sock = socket.create_connection((host, port), timeout=timeout_s)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("the server closed the connection during the handshake")
        head += chunk
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(f"no WebSocket upgrade: {head.splitlines()[0]!r}")
    return sock, bytearray(head[head.index(b"\r\n\r\n") + 4:])


def ws_text(sock: socket.socket, text: str) -> None:
    """Send one masked text frame (a client must mask)."""
    data = text.encode()
    n = len(data)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big") if n < 65536
                            else bytes([0x80 | 127]) + n.to_bytes(8, "big"))
    mask = os.urandom(4)
    sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def ws_frame(sock: socket.socket, buf: bytearray) -> tuple[int, bytes]:
    """The next frame ``(opcode, payload)`` from the server (which does not mask); ``buf`` holds what was read ahead."""

    def need(n: int) -> None:
        while len(buf) < n:
            chunk = sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            buf.extend(chunk)

    need(2)
    opcode, n, at = buf[0] & 0x0F, buf[1] & 0x7F, 2
    if n >= 126:
        size = 2 if n == 126 else 8
        need(at + size)
        n, at = int.from_bytes(buf[at:at + size], "big"), at + size
    need(at + n)
    payload = bytes(buf[at:at + n])
    del buf[:at + n]
    return opcode, payload


def drain(host: str, port: int, topics: list[str]) -> None:
    """A viewer for the benchmark: connect, subscribe to ``topics`` once advertised, read everything until the server closes."""
    sock, buf = ws_connect(host, port)
    ids: dict[str, int] = {}
    while not set(topics) <= set(ids):
        opcode, payload = ws_frame(sock, buf)
        if opcode == 0x1:
            msg = json.loads(payload)
            if msg.get("op") == "advertise":
                ids.update({c["topic"]: int(c["id"]) for c in msg["channels"]})
    subs = [{"id": i + 1, "channelId": ids[t]} for i, t in enumerate(topics)]
    ws_text(sock, json.dumps({"op": "subscribe", "subscriptions": subs}))
    sock.settimeout(None)
    with contextlib.suppress(OSError):
        while sock.recv(1 << 20):
            pass


def measure_overhead(cfg: Config, repeat: int = 3) -> dict[str, float]:
    """The cost of watching: one unpaced 21 s tracking run (fo) with a :class:`LiveServer` and one subscribed client.

    The client is a separate process that reads everything (as Foxglove would)
    and stays connected throughout; runs with and without the observer
    alternate, each timed best of ``repeat``.  On a loaded machine the number
    scatters by several percent either way: the run takes about 0.2 s, and
    streaming costs it a few milliseconds.

    Returns
    -------
    dict
        ``live_overhead`` (time with / time without - 1), ``live_run_s``, ``live_plain_run_s`` [s],
        and of the fastest live run ``live_messages`` (sample messages streamed) and ``live_busy_s``
        (the time spent in the observer: the direct cost, without the noise of the rest of the run).
    """
    from ..archive import open_archive
    from ..design import build_controller
    from ..drivers.sim import SimDriver
    from ..engine import execute
    from ..experiments import tracking_plan

    plan = tracking_plan(cfg, build_controller(cfg, "fo"), 1.0, 1, 1)
    best = {"plain": np.inf, "live": np.inf}
    messages, busy_s = 0, 0.0
    with tempfile.TemporaryDirectory(prefix="twomass-live-bench-") as td, LiveServer(port=0) as live:
        client = subprocess.Popen([sys.executable, "-c", "import sys; from twomass.bench.live import drain; "
                                   "drain(sys.argv[1], int(sys.argv[2]), sys.argv[3:])", live.host, str(live.port), SAMPLE_TOPIC, STATUS_TOPIC],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 30.0
            while not live.subscribed():
                if client.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the benchmark's live client did not subscribe")
                time.sleep(0.02)
            execute(plan, SimDriver(cfg), open_archive(os.path.join(td, "warm"), create=True), cfg)  # compile, caches
            for i in range(repeat):
                for mode in ("plain", "live") if i % 2 == 0 else ("live", "plain"):  # neither always runs after the other
                    arch = open_archive(os.path.join(td, f"{mode}{i}"), create=True)
                    drv = SimDriver(cfg)
                    sent, busy0 = live.sent, live.busy_s
                    t0 = time.perf_counter()
                    execute(plan, drv, arch, cfg, observers=(live,) if mode == "live" else ())
                    dt = time.perf_counter() - t0
                    if dt < best[mode]:
                        best[mode] = dt
                        if mode == "live":
                            messages, busy_s = live.sent - sent, live.busy_s - busy0
        finally:
            live.stop()
            stop_process(client, terminate=False)  # it ends when the server goes
    return {"live_overhead": best["live"] / best["plain"] - 1.0, "live_run_s": best["live"], "live_plain_run_s": best["plain"],
            "live_messages": float(messages), "live_busy_s": busy_s}
