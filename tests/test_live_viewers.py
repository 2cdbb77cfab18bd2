"""The live view's viewers: both names of the protocol, the latched status, ``--live-wait``, the layout, and clients
that never read or that flood the server (issues 21 and 23).

The clients are real: the ``websockets`` package speaking ``foxglove.websocket.v1`` (what
``@foxglove/ws-protocol`` 0.8, Lichtblick and Foxglove Studio offer, and nothing else) or
``foxglove.sdk.v1``, and raw sockets that do the handshake and then never read.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

from twomass.archive import open_archive
from twomass.record import SAMPLE_FIELDS, SAMPLE_TOPIC, STATUS_TOPIC, decode_samples

from .conftest import assert_one_line_error, make_cfg, short_protocol
from .test_live import (
    RUN_S,
    SHORT_TOML,
    connect_when_listening,
    free_port,
    handshake,
    message_data,
    start_twomass,
    stuck_client,
    subscribe,
    utc_ns,
)

websockets = pytest.importorskip("websockets")
from websockets.sync.client import connect  # noqa: E402

OLD, NEW = "foxglove.websocket.v1", "foxglove.sdk.v1"


@pytest.fixture(scope="module")
def short():
    """A 2.5 s tracking plan (12 500 samples) and its configuration."""
    from twomass.design import build_controller
    from twomass.experiments import tracking_plan

    c = make_cfg(short_protocol(horizon_s=2.0), {"protocol": {"tracking": {"start_s": 0.5, "transition_s": 1.0}}})
    return c, tracking_plan(c, build_controller(c, "fo"), 1.0, 1, 1)


def read_run(ws, subs: dict[int, str], timeout_s: float = 30.0) -> tuple[np.ndarray, list[dict]]:
    """Read until the run's final status: the samples' k (from t_s) and the statuses, in the order received."""
    payloads, status = [], []
    deadline = time.monotonic() + timeout_s
    while not status or status[-1]["status"] == "running":
        assert time.monotonic() < deadline, "the run's final status did not arrive"
        frame = ws.recv(timeout=10)
        if isinstance(frame, bytes):
            sub, _, payload = message_data(frame)
            if subs[sub] == SAMPLE_TOPIC:
                payloads.append(payload)
            else:
                status.append(json.loads(payload))
    t = decode_samples(b"".join(payloads))["t_s"] if payloads else np.zeros(0)
    return t, status


def wait_until(cond, timeout_s: float = 10.0, what: str = "the condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"{what} did not happen within {timeout_s} s"
        time.sleep(0.01)


# ---------------------------------------------------------------------------------------------- both names


@pytest.mark.parametrize("offered", [[OLD], [NEW], [OLD, NEW], ["foxglove.sdk.v1.1"]], ids=["ws-protocol", "sdk", "both", "sdk-v1.1"])
def test_a_client_of_either_name_gets_the_name_it_offered_and_every_sample(short, tmp_path, offered):
    """``@foxglove/ws-protocol`` 0.8 offers only foxglove.websocket.v1: the SDK alone answered it with HTTP 400."""
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.live import LiveServer

    c, plan = short
    with LiveServer(port=0, preview_hz=np.inf) as live, connect(live.url, subprotocols=offered, open_timeout=5, max_size=None) as ws:
        assert ws.subprotocol == (NEW if NEW in offered else offered[0])  # the SDK prefers its own name
        channels = handshake(ws)
        subs = subscribe(ws, channels)
        wait_until(live.subscribed, what="the subscription")
        summary = execute(plan, SimDriver(c), open_archive(tmp_path / "a", create=True), c, observers=(live,))
        t, status = read_run(ws, subs)
    k = np.rint(t / plan.Ts_s).astype(np.int64)
    assert np.array_equal(k, np.arange(plan.n_samples))  # every sample, in order (unpaced, no rate cap)
    assert status[-1]["status"] == "complete" and status[-1]["run_id"] == summary.run_id
    assert live.front is None  # stopped


def test_a_client_that_offers_neither_name_is_refused_as_before():
    from websockets.exceptions import InvalidStatus

    from twomass.live import LiveServer

    with LiveServer(port=0) as live:
        with pytest.raises(InvalidStatus) as exc, connect(live.url, subprotocols=["foxglove.websocket.v2"], open_timeout=5):
            pass
        assert exc.value.response.status_code == 400
        with connect(live.url, subprotocols=[OLD], open_timeout=5) as ws:  # and the server is still there
            assert ws.subprotocol == OLD


@pytest.mark.parametrize(("header", "renamed"), [
    (b"Sec-WebSocket-Protocol: foxglove.websocket.v1", True),
    (b"sec-websocket-protocol:foxglove.websocket.v1 ", True),
    (b"Sec-WebSocket-Protocol: other\r\nSec-WebSocket-Protocol: foxglove.websocket.v1", True),
    (b"Sec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1", False),
    (b"Sec-WebSocket-Protocol: foxglove.sdk.v1.1", False),
    (b"Sec-WebSocket-Protocol: foxglove.websocket.v2", False),
    (b"X-Other: foxglove.websocket.v1", False),
])
def test_the_front_offers_the_sdk_its_name_only_where_the_client_offers_only_the_old_one(header, renamed):
    from twomass.live.front import rename_request, rename_response

    head = b"GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n" + header + b"\r\nSec-WebSocket-Version: 13"
    out, did = rename_request(head)
    assert did is renamed
    if not renamed:
        assert out == head
    else:
        lines = out.split(b"\r\n")
        assert [ln for ln in lines if ln.lower().startswith(b"sec-websocket-protocol")] == [b"Sec-WebSocket-Protocol: foxglove.sdk.v1"]
        assert [ln for ln in lines if not ln.lower().startswith(b"sec-websocket-protocol")] == \
            [ln for ln in head.split(b"\r\n") if not ln.lower().startswith(b"sec-websocket-protocol")]
    response = b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nSec-WebSocket-Protocol: foxglove.sdk.v1"
    assert rename_response(response) == response.replace(b"foxglove.sdk.v1", b"foxglove.websocket.v1")


# ---------------------------------------------------------------------------------------------- latched status


def first_status(url: str, offered: list[str]) -> tuple[dict, int, float]:
    """Subscribe to /run only: the first status, its log time, and how long after the subscription it came [s]."""
    with connect(url, subprotocols=offered, open_timeout=5) as ws:
        channels = handshake(ws)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 9, "channelId": channels[STATUS_TOPIC]["id"]}]}))
        t0 = time.monotonic()
        while True:
            frame = ws.recv(timeout=5)
            if isinstance(frame, bytes):
                _, log_ns, payload = message_data(frame)
                return json.loads(payload), log_ns, time.monotonic() - t0


def test_the_run_status_is_latched_a_late_subscriber_gets_the_current_one_at_once():
    from twomass.live import STATUS_PERIOD_S, LiveServer

    meta = {"run_id": "r-latched", "protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "Ts_s": 2e-4}
    with LiveServer(port=0) as live:
        assert live.wait_s is None
        start_ns = time.time_ns()
        live.run_started(meta, start_ns)  # nobody watches yet
        st, log_ns, after_s = first_status(live.url, [OLD])
        assert (st["run_id"], st["status"], st["samples"], log_ns) == ("r-latched", "running", 0, start_ns)
        assert after_s < STATUS_PERIOD_S / 2  # at once, not with the next periodic repetition
        live.run_finished("complete", "", 5000)
        st, log_ns, _ = first_status(live.url, [NEW])  # between runs: the last run's final status
        assert (st["status"], st["samples"], log_ns) == ("complete", 5000, start_ns + 5000 * 200_000)


# ---------------------------------------------------------------------------------------------- --live-wait


def test_live_wait_holds_the_run_until_a_viewer_subscribes_and_it_sees_k_0_on(short, tmp_path):
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.live import LiveServer
    from twomass.record import ViewerWait

    c, plan = short
    lines: list[str] = []
    done: dict = {}
    with LiveServer(port=0, preview_hz=np.inf, wait_s=30, say=lines.append, tell_waiting=True) as live:
        assert isinstance(live, ViewerWait)
        url = live.url
        arch = open_archive(tmp_path / "a", create=True)

        def go() -> None:
            done["summary"] = execute(plan, SimDriver(c), arch, c, observers=(live,))

        engine = threading.Thread(target=go)
        engine.start()
        try:
            with connect(live.url, subprotocols=[OLD], open_timeout=5, max_size=None) as ws:
                channels = handshake(ws)
                wait_until(lambda: lines, what="the waiting line")
                time.sleep(0.5)  # the viewer takes its time: the run waits for it
                assert live.sent == 0 and engine.is_alive()
                subscribed_ns = time.time_ns()
                subs = subscribe(ws, channels)
                t, status = read_run(ws, subs)
        finally:
            engine.join(60)
    k = np.rint(t / plan.Ts_s).astype(np.int64)
    assert k[0] == 0 and np.array_equal(k, np.arange(plan.n_samples))  # from the first sample on: the step at 0.5 s is there
    assert status[0]["status"] == "running" and status[-1]["status"] == "complete"
    assert status[-1]["run_id"] == done["summary"].run_id
    assert lines[0].startswith(f"live: run {done['summary'].run_id} waits up to 30 s for a viewer") and url in lines[0]
    assert lines[1:] == [f"live: a viewer subscribed: run {done['summary'].run_id} starts"]
    row = arch.index().iloc[0]  # the run's start, the origin of its log times, is after the wait, not before it
    started_ns = int(pd.Timestamp(row["started_utc"]).value)
    assert subscribed_ns - 50_000_000 < started_ns < subscribed_ns + 5_000_000_000, (subscribed_ns, started_ns)
    with open(arch.root / row["mcap"], "rb") as f:
        first = next(m for _, _, m in make_reader(f).iter_messages(topics=["/samples"]))
    assert 0 <= first.log_time - started_ns < 1000  # sample 0 is logged at the start (started_utc: to the microsecond)


def test_live_wait_without_a_viewer_ends_and_says_so():
    from twomass.live import LiveServer

    lines: list[str] = []
    with LiveServer(port=0, wait_s=0.3, say=lines.append) as live:  # off a terminal: only the time-out is said
        url = live.url
        t0 = time.monotonic()
        assert live.wait_for_viewer("r-alone")
        took = time.monotonic() - t0
    assert 0.3 <= took < 1.0
    assert lines == [f"live: no viewer subscribed to /samples on {url} within 0.3 s: run r-alone starts without one"]
    with LiveServer(port=0, say=lines.append) as live:  # without --live-wait: never waits
        t0 = time.monotonic()
        assert not live.wait_for_viewer("r-next")
        assert time.monotonic() - t0 < 0.05 and len(lines) == 1


@pytest.mark.parametrize("args", [
    ["run", "tracking", "--live-wait", "5"],
    ["run", "tracking", "--live-wait"],  # bare: the default wait, still without --live
    ["campaign", "--live-wait", "5"],
    ["identify", "all", "--live-wait", "5"],
    ["run", "tracking", "--live", "0.0.0.0:1", "--live-wait", "-1"],
    ["identify", "ku", "--live", "1", "--live-wait", "nan"],
], ids=["run-without-live", "bare-without-live", "campaign-without-live", "identify-without-live", "negative", "nan"])
def test_bad_live_waits_exit_2_with_one_line_before_anything_runs(cli, tmp_path, args):
    code, out, err = cli(*args, "--archive", tmp_path / "a")
    assert code == 2 and out == ""
    assert_one_line_error(err)
    assert "--live-wait" in err
    assert not (tmp_path / "a").exists()


@pytest.mark.slow
def test_live_wait_through_the_command_line_holds_a_realtime_run_for_a_late_viewer(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT_TOML)
    port = free_port()
    proc = start_twomass("--config", cfg, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                         "--live", str(port), "--live-wait", "60", "--realtime", "--archive", tmp_path / "a")
    with connect_when_listening(port, proc) as ws:
        channels = handshake(ws)
        time.sleep(1.5)  # late: the run would be half over
        subs = subscribe(ws, channels)
        t, status = read_run(ws, subs, timeout_s=60)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert err.splitlines() == [f"live: Foxglove WebSocket on ws://127.0.0.1:{port}"]  # off a terminal the wait is silent
    row = open_archive(tmp_path / "a").index().iloc[0]
    Ts = float(row["Ts_s"])
    k = np.rint(t / Ts).astype(np.int64)
    assert k[0] == 0 and np.array_equal(k, np.arange(round(RUN_S / Ts)))  # every sample, the first one first
    assert status[-1]["status"] == "complete" and status[-1]["run_id"] == row["run_id"]


# ---------------------------------------------------------------------------------------------- the layout


def test_the_layout_command_prints_a_foxglove_layout_of_the_topics_and_fields(cli):
    code, out, err = cli("live", "layout")
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert set(doc) >= {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
    panels = doc["configById"]

    def leaves(node) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(panels)  # every panel placed, none missing
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    assert all(p.startswith(f"{SAMPLE_TOPIC}.") and p.split(".", 1)[1] in SAMPLE_FIELDS for p in paths)
    assert {p.split(".", 1)[1] for p in paths} == {"y_m", "r_m", "u_V", "u_ff_V", "d_V"}
    assert all(cfg["xAxisVal"] == "timestamp" for cfg in panels.values() if "paths" in cfg)  # over time
    assert [cfg["topicPath"] for cfg in panels.values() if "topicPath" in cfg] == [STATUS_TOPIC]
    assert all(name.split("!")[0] in {"Plot", "RawMessages"} for name in panels)


# ---------------------------------------------------------------------------------------------- clients that never read


def flooding_client(port: int, stop: threading.Event) -> tuple[socket.socket, threading.Thread]:
    """A client that subscribes, never reads, and sends subscribe/unsubscribe requests as fast as it can."""
    ids: dict[str, int] = {}
    sock = stuck_client(port, ids=ids)
    sock.settimeout(None)

    def frame(text: str) -> bytes:
        data, mask = text.encode(), os.urandom(4)
        return bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data))

    burst = 200 * (frame(json.dumps({"op": "unsubscribe", "subscriptionIds": [1]}))
                   + frame(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids[SAMPLE_TOPIC]}]})))

    def flood() -> None:
        try:
            while not stop.is_set():
                sock.sendall(burst)
        except OSError:
            pass

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    return sock, t


@pytest.mark.slow  # 2 s waiting for the drop on 2 cores: CI runs it
def test_a_client_that_stops_reading_is_dropped_and_stopping_never_waits_for_it():
    """The SDK's own stop waited for such a client as long as it lived (issue 21: 90 s after the run, and on)."""
    from twomass.live import LiveServer

    data = b"\x00" * 1000  # large messages: the never-reading client's socket buffers fill in a fraction of a second

    def stream(seconds: float, until=lambda: False) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and not until():
            for _ in range(100):
                live._samples_ch.base.log(data, time.time_ns(), None)
            time.sleep(0.002)

    with LiveServer(port=0, preview_hz=np.inf, client_stall_s=1.0) as live:
        front = live.front
        assert front is not None
        stuck = stuck_client(live.port)
        wait_until(live.subscribed, what="the subscription")
        with connect(live.url, subprotocols=[OLD], open_timeout=5, max_size=None) as reader:  # and one that reads throughout
            subscribe(reader, handshake(reader))
            got = [0]

            def read() -> None:
                with contextlib.suppress(Exception):
                    while True:
                        got[0] += isinstance(reader.recv(timeout=10), bytes)

            threading.Thread(target=read, daemon=True).start()
            t0 = time.monotonic()
            stream(15.0, until=lambda: front.dropped > 0)
            assert front.dropped == 1, "the client that never reads was not dropped"
            assert time.monotonic() - t0 < 1.0 + 3.0  # the stall time, and the time to fill its buffers
            assert front.connections == 1  # the reader stays
            seen = got[0]
            stream(0.3)
            wait_until(lambda: got[0] > seen, what="the reader's next message")
            stuck2 = stuck_client(live.port)  # one more that never reads, there when the server stops
            stream(0.3)
            t0 = time.monotonic()
            live.stop()
            took = time.monotonic() - t0
    stuck.close()
    stuck2.close()
    assert took < 2.0


def test_a_flooding_client_that_never_reads_holds_up_neither_the_run_nor_the_stop(short, tmp_path):
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.live import LiveServer

    c, plan = short
    plain_t0 = time.monotonic()
    plain = execute(plan, SimDriver(c), open_archive(tmp_path / "plain", create=True), c)
    plain_s = time.monotonic() - plain_t0
    stop = threading.Event()
    with LiveServer(port=0, preview_hz=np.inf) as live:
        sock, flood = flooding_client(live.port, stop)
        try:
            wait_until(live.subscribed, what="the subscription")
            time.sleep(0.5)  # the flood in full swing
            t0 = time.monotonic()
            watched = execute(plan, SimDriver(c), open_archive(tmp_path / "live", create=True), c, observers=(live,))
            run_s = time.monotonic() - t0
            t0 = time.monotonic()
            live.stop()
            stop_s = time.monotonic() - t0
        finally:
            stop.set()
            sock.close()
            flood.join(5)
    assert stop_s < 2.0
    assert run_s < plain_s + 3.0  # handing 12 500 messages over: under a second; never waiting on the client
    assert (watched.e_rms_mm, watched.e_max_mm, watched.status) == (plain.e_rms_mm, plain.e_max_mm, plain.status)


@pytest.mark.slow
def test_the_command_ends_soon_after_a_realtime_run_watched_by_clients_that_never_read(tmp_path):
    """Issue 21 as reported: a 21 s ``--live --realtime`` run, one client that never reads and one that also floods."""
    port = free_port()
    proc = start_twomass("run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--live", str(port),
                         "--realtime", "--archive", tmp_path / "a")
    stop = threading.Event()
    stuck = stuck_client(port, proc)
    sock, flood = flooding_client(port, stop)
    try:
        _, err = proc.communicate(timeout=120)
        ended_ns = time.time_ns()
    finally:
        stop.set()
        stuck.close()
        sock.close()
        flood.join(5)
    assert proc.returncode == 0, err
    row = open_archive(tmp_path / "a").index().iloc[0]
    assert row["status"] == "complete"
    after_s = (ended_ns - utc_ns(row["finished_utc"])) / 1e9
    assert after_s < 5.0, f"the command ended {after_s:.1f} s after its run"
