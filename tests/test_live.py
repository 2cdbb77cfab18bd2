"""The live view (``--live``): a real Foxglove WebSocket client against ``twomass`` processes, no mocks.

The client speaks the Foxglove WebSocket protocol with the ``websockets``
package: ``serverInfo`` and ``advertise`` (JSON text frames), ``subscribe``,
then binary ``messageData`` frames -- opcode 0x01, uint32 subscription id,
uint64 log time [ns], payload.  The live view accepts the protocol under
both its names, ``foxglove.sdk.v1`` (the SDK's) and ``foxglove.websocket.v1``
(the published one); this client offers both, test_live_viewers each alone.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from twomass.archive import open_archive
from twomass.record import (
    SAMPLE_FIELDS,
    SAMPLE_SCHEMA_ENCODING,
    SAMPLE_SCHEMA_NAME,
    SAMPLE_TOPIC,
    STATUS_SCHEMA,
    STATUS_SCHEMA_NAME,
    STATUS_TOPIC,
    decode_samples,
    sample_schema,
)

from .conftest import ROOT, assert_one_line_error

websockets = pytest.importorskip("websockets")
from websockets.sync.client import connect  # noqa: E402

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]

# A 2.5 s tracking run (12 500 samples at Ts = 0.2 ms): paced with --realtime it takes 2.5 s.
SHORT_TOML = """
[protocol.tracking]
start_s = 0.5
transition_s = 1.0
horizon_s = 2.0
"""
RUN_S = 2.5


@pytest.fixture()
def short_cfg(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text(SHORT_TOML)
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_twomass(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "twomass", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)


def connect_when_listening(port: int, proc: subprocess.Popen, timeout_s: float = 30.0):
    """A Foxglove WebSocket client, once the process listens on ``port``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=5, max_size=None)
        except OSError:
            if proc.poll() is not None:
                _, err = proc.communicate()
                pytest.fail(f"twomass exited {proc.returncode} before listening: {err}")
            if time.monotonic() > deadline:
                proc.kill()
                pytest.fail("twomass did not listen")
            time.sleep(0.05)


def utc_ns(when: object) -> int:
    """A time of the index (``started_utc``, ``finished_utc``) in ns since the epoch."""
    return int(pd.Timestamp(when).value)


def handshake(ws) -> dict[str, dict]:
    """serverInfo, then advertise: the channels by topic."""
    info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo" and info["name"] == "twomass"
    channels: dict[str, dict] = {}
    while set(channels) != {SAMPLE_TOPIC, STATUS_TOPIC}:
        msg = json.loads(ws.recv(timeout=10))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c for c in msg["channels"]})
    return channels


def subscribe(ws, channels: dict[str, dict]) -> dict[int, str]:
    subs = {1: SAMPLE_TOPIC, 2: STATUS_TOPIC}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
    return subs


def message_data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time [ns], payload) of a binary messageData frame."""
    assert frame[0] == 0x01
    sub, log_ns = struct.unpack_from("<IQ", frame, 1)
    return sub, log_ns, frame[13:]


def result_numbers(stdout: str) -> str:
    """The result line without its run id (the numbers and the status)."""
    (line,) = stdout.splitlines()
    return line.split(None, 1)[1]


@pytest.mark.slow  # a paced run of 5 s on 2 cores: CI runs it
def test_a_client_receives_every_sample_during_a_realtime_run_bit_exactly(tmp_path, short_cfg):
    port = free_port()
    arch = tmp_path / "arch"
    proc = start_twomass("--config", short_cfg, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                         "--live", f"127.0.0.1:{port}", "--realtime", "--archive", arch)
    samples: list[tuple[int, int, bytes]] = []  # (receipt [ns], log time [ns], payload)
    status: list[tuple[int, dict]] = []
    with connect_when_listening(port, proc) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        channels = handshake(ws)
        s, r = channels[SAMPLE_TOPIC], channels[STATUS_TOPIC]
        assert (s["encoding"], s["schemaName"], s["schemaEncoding"]) == ("protobuf", SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA_ENCODING)
        assert base64.b64decode(s["schema"]) == sample_schema()
        assert (r["encoding"], r["schemaName"], r["schemaEncoding"]) == ("json", STATUS_SCHEMA_NAME, "jsonschema")
        assert json.loads(r["schema"]) == STATUS_SCHEMA
        subs = subscribe(ws, channels)
        try:
            while True:
                frame = ws.recv(timeout=60)
                if isinstance(frame, bytes):
                    sub, log_ns, payload = message_data(frame)
                    if subs[sub] == SAMPLE_TOPIC:
                        samples.append((time.time_ns(), log_ns, payload))
                    else:
                        status.append((log_ns, json.loads(payload)))
        except websockets.exceptions.ConnectionClosed:
            pass  # the run is over: the process stops its server
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert err.splitlines() == [f"live: Foxglove WebSocket on ws://127.0.0.1:{port}"]  # once, and nothing else
    assert result_numbers(out).endswith("complete")

    a = open_archive(arch)
    row = a.index().iloc[0]
    run_id, Ts = row["run_id"], float(row["Ts_s"])
    df = a.samples(run_id).sort_values("k")
    n = len(df)
    assert n == round(RUN_S / Ts) and row["status"] == "complete"
    started, finished = utc_ns(row["started_utc"]), utc_ns(row["finished_utc"])

    # streamed while the run executed, sample by sample
    assert len(samples) >= n // 2, f"only {len(samples)} of {n} samples reached the client"
    recv_ns = np.array([t for t, _, _ in samples])
    assert recv_ns[0] < finished - 1e9 and recv_ns[-1] - recv_ns[0] > 1e9, "the samples did not arrive while the run executed"
    got = decode_samples(b"".join(p for _, _, p in samples))
    log_ns = np.array([t for _, t, _ in samples], dtype=np.int64)
    k = np.rint(got["t_s"] / Ts).astype(np.int64)
    assert np.array_equal(k, np.arange(k[0], k[0] + k.size)), "samples missing or out of order"
    assert k[-1] == n - 1
    # log time = start + k Ts, the start being the run's (ns; the index keeps microseconds)
    start_ns = log_ns - k * round(Ts * 1e9)
    assert np.all(start_ns == start_ns[0]) and 0 <= start_ns[0] - started < 1000
    assert started <= log_ns.min() and log_ns.max() <= finished + Ts * 1e9
    # the archived values, bit for bit
    ref = df.set_index("k").loc[k]
    for name in SAMPLE_FIELDS:
        assert np.array_equal(got[name].view(np.uint64), ref[name].to_numpy(np.float64).view(np.uint64)), name

    # the run's status: running (once a second), then complete
    assert len(status) >= 2 and all(d["run_id"] == run_id for _, d in status)
    assert {d["status"] for _, d in status[:-1]} == {"running"} and status[-1][1]["status"] == "complete"
    assert status[-1][1]["samples"] == n and status[-1][0] == start_ns[0] + n * round(Ts * 1e9)


def stuck_client(port: int, proc: subprocess.Popen | None = None, ids: dict[str, int] | None = None) -> socket.socket:
    """A client that subscribes to everything and then never reads (its receive buffer 4 kB); ``ids`` gets the channel ids."""
    from websockets.client import ClientProtocol
    from websockets.frames import Opcode
    from websockets.http11 import Response
    from websockets.typing import Subprotocol
    from websockets.uri import parse_uri

    deadline = time.monotonic() + 30
    while True:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            sock.connect(("127.0.0.1", port))
            break
        except OSError:
            sock.close()
            assert (proc is None or proc.poll() is None) and time.monotonic() < deadline, "twomass did not listen"
            time.sleep(0.05)
    sock.settimeout(10)
    proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}"), subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS])
    proto.send_request(proto.connect())
    sock.sendall(b"".join(proto.data_to_send()))
    ids = {} if ids is None else ids
    while set(ids) != {SAMPLE_TOPIC, STATUS_TOPIC}:
        proto.receive_data(sock.recv(4096))
        for ev in proto.events_received():
            if isinstance(ev, Response):
                assert ev.status_code == 101
            elif ev.opcode == Opcode.TEXT:
                msg = json.loads(ev.data)
                if msg["op"] == "advertise":
                    ids.update({c["topic"]: c["id"] for c in msg["channels"]})
    proto.send_text(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids[SAMPLE_TOPIC]},
                                                                     {"id": 2, "channelId": ids[STATUS_TOPIC]}]}).encode())
    sock.sendall(b"".join(proto.data_to_send()))
    return sock  # and never read again


@pytest.mark.slow  # a paced run of 5 s on 2 cores: CI runs it
def test_a_client_that_never_reads_changes_nothing_in_the_run(tmp_path, short_cfg):
    port = free_port()
    args = ["--config", short_cfg, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--seed", "7"]
    plain = start_twomass(*args, "--archive", tmp_path / "plain")  # the same run without --live, alongside
    proc = start_twomass(*args, "--live", str(port), "--realtime", "--archive", tmp_path / "live")
    sock = stuck_client(port, proc)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        sock.close()
    assert proc.returncode == 0, err
    plain_out, plain_err = plain.communicate(timeout=60)
    assert plain.returncode == 0, plain_err
    assert result_numbers(out) == result_numbers(plain_out)  # e_RMS, |e_max|, |u_max|, status
    a, b = open_archive(tmp_path / "live"), open_archive(tmp_path / "plain")
    ra, rb = a.index().iloc[0], b.index().iloc[0]
    cols = ["k", *SAMPLE_FIELDS]
    pa_, pb_ = a.samples(ra["run_id"])[cols].sort_values("k"), b.samples(rb["run_id"])[cols].sort_values("k")
    assert len(pa_) == round(RUN_S / float(ra["Ts_s"]))
    assert np.array_equal(pa_.to_numpy().view(np.uint64), pb_.to_numpy().view(np.uint64))
    # paced, and not held up by the stuck client
    took_s = (utc_ns(ra["finished_utc"]) - utc_ns(ra["started_utc"])) / 1e9
    assert RUN_S <= took_s < RUN_S + 3.0


def test_a_stuck_client_whose_backlog_overflows_holds_no_run_up(tmp_path, cfg):
    """In-process, every sample of a 105 000-sample run streamed (no rate cap) to a client that never reads."""
    from twomass.design import build_controller
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.experiments import tracking_plan
    from twomass.live import LiveServer

    plan = tracking_plan(cfg, build_controller(cfg, "fo"), 1.0, 1, 1)
    plain = execute(plan, SimDriver(cfg), open_archive(tmp_path / "plain", create=True), cfg)
    with LiveServer(port=0, backlog=64, preview_hz=np.inf) as live:
        sock = stuck_client(live.port)
        try:
            deadline = time.monotonic() + 10
            while not live.subscribed():
                assert time.monotonic() < deadline
                time.sleep(0.01)
            t0 = time.monotonic()
            watched = execute(plan, SimDriver(cfg), open_archive(tmp_path / "live", create=True), cfg, observers=(live,))
            took_s = time.monotonic() - t0
        finally:
            sock.close()
    assert live.sent == plan.n_samples and live.error is None  # 8 MB handed over to a 4 kB window: most dropped, none waited for
    assert took_s < 10
    assert (watched.e_rms_mm, watched.e_max_mm, watched.u_max_V, watched.status) == (plain.e_rms_mm, plain.e_max_mm, plain.u_max_V, plain.status)
    a, b = open_archive(tmp_path / "live").samples(watched.run_id), open_archive(tmp_path / "plain").samples(plain.run_id)
    cols = ["k", *SAMPLE_FIELDS]
    assert np.array_equal(a[cols].to_numpy().view(np.uint64), b[cols].to_numpy().view(np.uint64))


@pytest.mark.parametrize("value", ["", "  ", "abc", "12ab", "0", "65536", "-1", "host:", ":8765", "::1:8765", "1.5", "８７６５"])
def test_bad_live_addresses_are_one_line_errors(value):
    from twomass.errors import InputError
    from twomass.live import parse_live_address

    with pytest.raises(InputError) as exc:
        parse_live_address(value)
    assert "\n" not in str(exc.value) and str(exc.value).startswith("--live takes [HOST:]PORT")


@pytest.mark.parametrize(("value", "expected"), [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:1", ("0.0.0.0", 1)),
                                                 ("localhost:65535", ("localhost", 65535)), ("[::1]:8765", ("::1", 8765))])
def test_live_addresses(value, expected):
    from twomass.live import parse_live_address

    assert parse_live_address(value) == expected


@pytest.mark.slow  # 0.9 s of processes on 2 cores: CI runs it
def test_a_bad_port_and_a_port_in_use_exit_2_with_one_line(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        bad = start_twomass("run", "tracking", "--live", "99999", "--archive", tmp_path / "a")
        used = start_twomass("run", "tracking", "--live", f"127.0.0.1:{port}", "--archive", tmp_path / "b")
        (bad_out, bad_err), (used_out, used_err) = bad.communicate(timeout=120), used.communicate(timeout=120)
    assert bad.returncode == 2 and bad_out == ""
    assert_one_line_error(bad_err)
    assert "65535" in bad_err
    assert used.returncode == 2 and used_out == ""
    assert_one_line_error(used_err)
    assert f"127.0.0.1:{port}" in used_err and "in use" in used_err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # nothing ran


@pytest.mark.slow  # 2 s of fresh interpreters on 2 cores: CI runs it
def test_without_live_the_sdk_is_not_imported():
    code = ("import sys, twomass.cli.main, twomass.campaign, twomass.engine, twomass.live, twomass.identify.calibrate; "
            "sys.exit('foxglove' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False, env={**os.environ}).returncode == 0


@pytest.mark.slow  # a paced second on 2 cores: CI runs it
def test_the_realtime_twin_hands_out_no_sample_before_its_time(cfg):
    from twomass.config import load_config
    from twomass.design import build_controller
    from twomass.drivers.sim import SimDriver
    from twomass.experiments import tracking_plan

    c = load_config(overrides={"protocol": {"tracking": {"start_s": 0.5, "transition_s": 0.2, "horizon_s": 0.5}}})
    plan = tracking_plan(c, build_controller(c, "fo"), 1.0, 1, 1)
    drv = SimDriver(c, realtime=True)
    drv.load(plan)
    t0 = time.monotonic()
    late = []
    for b in drv.run():
        due = (b.k0 + len(b)) * plan.Ts_s
        late.append(time.monotonic() - t0 - due)
        assert len(b) <= round(SimDriver.REALTIME_BLOCK_S / plan.Ts_s)
    assert drv.end is not None and drv.end.n_samples == plan.n_samples
    assert min(late) >= -0.005  # not early (the driver's clock starts a little after ours)
    assert time.monotonic() - t0 >= plan.n_samples * plan.Ts_s


def test_the_overhead_benchmark_measures_with_a_subscribed_client(cfg):
    from twomass.bench.live import measure_overhead

    res = measure_overhead(cfg, repeat=1)
    assert set(res) == {"live_overhead", "live_run_s", "live_plain_run_s", "live_messages", "live_busy_s"}
    assert res["live_messages"] > 0 and res["live_run_s"] > 0  # the client subscribed and got samples; timing is not tested
