"""Property-based tests of the rig protocol: the frame parser and the message codecs on any bytes, and a live target
under fire (both targets: the emulator and the C target; the C target's sanitizer build gets 10 000 frames in
test_c_target_fuzz.py)."""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twomass.config import load_config
from twomass.drivers.rig import RigDriver
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import ping
from twomass.experiments import tracking_plan

from .test_c_target_harness import TARGET_KINDS, build, start_target

FAST = settings(max_examples=300, deadline=1000, suppress_health_check=[HealthCheck.too_slow])

frames_st = st.lists(st.tuples(st.integers(0, 255), st.binary(max_size=300)), min_size=1, max_size=6)
chunks_st = st.lists(st.integers(1, 97), min_size=1, max_size=40)


def _stream(frames) -> bytes:
    return b"".join(P.encode_frame(t, i, p) for i, (t, p) in enumerate(frames))


def _feed_chunked(dec: P.FrameDecoder, data: bytes, sizes) -> list[P.Frame]:
    out, pos, i = [], 0, 0
    while pos < len(data):
        n = sizes[i % len(sizes)]
        out += dec.feed(data[pos:pos + n])
        pos += n
        i += 1
    return out


# --------------------------------------------------------------------------
# the frame parser


@FAST
@given(st.binary(max_size=4096), chunks_st)
def test_decoder_on_any_bytes_raises_only_protocol_error(data, sizes):
    dec = P.FrameDecoder(max_payload=1 << 16)
    t0 = time.monotonic()
    try:
        frames = _feed_chunked(dec, data, sizes)
    except P.ProtocolError as exc:
        assert dec.failed and isinstance(exc.code, P.ErrorCode)
        with pytest.raises(P.ProtocolError):  # a failed decoder stays failed
            dec.feed(b"TM")
    else:
        assert all(isinstance(f, P.Frame) for f in frames)
        assert dec.pending <= len(data)
    assert time.monotonic() - t0 < 1.0


@FAST
@given(frames_st, chunks_st)
def test_valid_frames_survive_any_chunking(frames, sizes):
    got = _feed_chunked(P.FrameDecoder(), _stream(frames), sizes)
    assert [(f.type, f.payload) for f in got] == frames
    assert [f.seq for f in got] == list(range(len(frames)))


@FAST
@given(frames_st, st.data())
def test_any_damaged_byte_is_detected_never_misread(frames, data):
    raw = bytearray(_stream(frames))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    dec = P.FrameDecoder()
    try:
        got = dec.feed(bytes(raw))
    except P.ProtocolError:
        return
    # no error: the damage hit a length field and the decoder waits for bytes that never came;
    # whatever it delivered is an undamaged prefix of the original frames
    assert [(f.type, f.payload) for f in got] == frames[:len(got)] and len(got) < len(frames)


@FAST
@given(frames_st, st.data())
def test_truncated_stream_gives_a_prefix_without_error(frames, data):
    raw = _stream(frames)
    cut = data.draw(st.integers(0, len(raw)))
    got = P.FrameDecoder().feed(raw[:cut])
    assert [(f.type, f.payload) for f in got] == frames[:len(got)]


@given(st.integers(P.MAX_PAYLOAD + 1, 2**32 - 1))
def test_oversized_header_is_refused_before_the_payload(length):
    head = P.MAGIC + bytes([P.VERSION, P.MsgType.LOAD]) + (0).to_bytes(4, "little") + length.to_bytes(4, "little") + bytes(4)
    with pytest.raises(P.ProtocolError) as ei:
        P.FrameDecoder().feed(head)
    assert ei.value.code == P.ErrorCode.TOO_LARGE


# --------------------------------------------------------------------------
# the message codecs


@FAST
@given(st.integers(0, 255), st.binary(max_size=600))
def test_decode_message_on_any_payload_raises_only_protocol_error(mtype, payload):
    try:
        msg = P.decode_message(P.Frame(mtype, 0, payload))
    except P.ProtocolError as exc:
        assert exc.code in (P.ErrorCode.UNKNOWN_TYPE, P.ErrorCode.BAD_MESSAGE, P.ErrorCode.BAD_PLAN)
        return
    assert mtype == msg.TYPE
    assert P.decode_message(P.Frame(mtype, 0, msg.encode())).encode() == msg.encode()


u32 = st.integers(0, 2**32 - 1)
f64 = st.floats(allow_nan=False)
text = st.text(max_size=200)


@FAST
@given(st.one_of(
    st.builds(P.Hello, st.integers(0, 65535), st.integers(0, 255), st.integers(0, 255), u32, f64, text, text),
    st.builds(P.Ready, u32, u32, u32, u32, f64),
    st.builds(P.Start, u32),
    st.builds(P.Heartbeat, u32, f64),
    st.builds(P.Stop, text),
    st.builds(P.Abort, text),
    st.builds(P.Done, st.integers(0, 255), st.integers(0, 255), st.booleans(), st.booleans(), u32, u32, u32, f64, f64, f64, text),
    st.builds(P.Error, st.integers(0, 65535), text),
))
def test_messages_round_trip(msg):
    frame = P.FrameDecoder().feed(P.encode_message(msg, 0))[0]
    assert P.decode_message(frame) == msg


@FAST
@given(st.builds(P.Done, st.integers(0, 255), st.integers(0, 255), st.booleans(), st.booleans(), u32, u32, u32, f64, f64, f64,
                 text, f64, u32, u32))
def test_done_with_its_statistics_tail_decodes_only_when_negotiated(done):
    # docs/protocol.md 8.1: the 16 bytes after DONE's reason are there only if both HELLOs set DONE_STATS
    frame = P.FrameDecoder().feed(P.encode_message(done, 0))[0]
    assert P.decode_message(frame, with_stats=True) == done and done.has_stats
    plain = dataclasses.replace(done, p99_lateness_s=None, late_samples=None, lateness_count=None)
    assert len(frame.payload) == len(plain.encode()) + 16 and not plain.has_stats
    for payload, with_stats in ((frame.payload, False), (plain.encode(), True)):  # 16 bytes too many, too few
        with pytest.raises(P.ProtocolError) as ei:
            P.decode_message(P.Frame(P.MsgType.DONE, 0, payload), with_stats=with_stats)
        assert ei.value.code == P.ErrorCode.BAD_MESSAGE


def test_done_has_all_three_statistics_or_none():
    with pytest.raises(ValueError, match="together, or none"):
        P.Done(0, 0, True, True, 1, 0, 1, 0.0, 0.0, 0.1, "", 1e-5, None, None)


@FAST
@given(st.integers(1, 60), st.integers(0, 6), st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1), text)
def test_load_round_trip(n, nc, seed, rng_seed, label):
    rng = np.random.default_rng(rng_seed)
    m = P.Load(n_samples=n, delay_samples=int(rng.integers(0, 100)), seed=seed, Ts_s=2e-4, tau_s=0.38,
               u_bias_V=4.0, u_gain=1.2, u_hold_V=4.1, jitter_amplitude_V=0.4, jitter_freq_rad_s=450.0, jitter_phase_rad=0.1,
               u_min_V=0.0, u_max_V=10.0, y_min_m=-0.002, y_max_m=0.022, x0=rng.normal(size=4),
               A=rng.normal(size=(nc, nc)), B=rng.normal(size=(nc, 2)), C=rng.normal(size=(1, nc)), D=rng.normal(size=(1, 2)),
               xc0=rng.normal(size=nc), r_m=rng.normal(size=n), u_ff_V=rng.normal(size=n), d_V=rng.normal(size=n), label=label)
    payload = m.encode()
    assert len(payload) == P.Load.size(n, nc, label)
    back = P.Load.decode(payload)
    assert back.encode() == payload and back.label == label and back.seed == seed
    for name in ("x0", "A", "B", "C", "D", "xc0", "r_m", "u_ff_V", "d_V"):
        assert np.array_equal(getattr(back, name), getattr(m, name)), name
    # and every shorter or longer payload is refused
    for bad in (payload[:-1], payload + b"\0"):
        with pytest.raises(P.ProtocolError):
            P.Load.decode(bad)


# --------------------------------------------------------------------------
# a live target under fire


@pytest.fixture(scope="module", params=TARGET_KINDS)
def live(request):
    """One target of each kind for the module (the fuzzing and the run after it), as ``target_kind`` does."""
    if request.param == "c":
        build()
    cfg = load_config(overrides={"protocol": {"tracking": {"horizon_s": 1.0, "transition_s": 0.5}}, "link": {"silence_timeout_s": 1.0}})
    with start_target(request.param, cfg) as emu:
        yield cfg, emu


def _hit(target: str, data: bytes) -> bytes:
    """Send ``data``, close our side, read the answer until the target hangs up (bounded)."""
    host, port = target.rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=3.0) as s:
        try:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
        except OSError:  # the target may hang up before reading everything
            pass
        out = b""
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            try:
                chunk = s.recv(1 << 16)
            except (TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            out += chunk
        return out


hello_frame = P.encode_message(P.Hello(), 0)
attack_st = st.one_of(
    st.binary(max_size=2048),                                                     # garbage
    st.builds(lambda t, p: P.encode_frame(t, 0, p), st.integers(0, 255), st.binary(max_size=256)),  # any type first
    st.builds(lambda fs: hello_frame + b"".join(P.encode_frame(t, i + 1, p) for i, (t, p) in enumerate(fs)),
              st.lists(st.tuples(st.integers(0, 255), st.binary(max_size=256)), max_size=4)),      # after a good HELLO
    st.builds(lambda n: P.MAGIC + bytes([P.VERSION, 2]) + bytes(4) + n.to_bytes(4, "little") + bytes(4),
              st.integers(0, 2**32 - 1)),                                       # headers with any length
    st.builds(lambda v, b: P.MAGIC + bytes([v]) + b, st.integers(0, 255), st.binary(max_size=64)),  # any version
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(attack=attack_st)
def test_live_target_answers_garbage_with_well_formed_frames(live, attack):
    _cfg, emu = live
    answer = _hit(emu.target, attack)
    # whatever the target says is well-formed protocol v1: a HELLO, ERRORs, DONEs, echoes
    msgs = [P.decode_message(f) for f in P.FrameDecoder().feed(answer)]
    assert all(isinstance(m, (P.Hello, P.Error, P.Done, P.Heartbeat, P.Ready)) for m in msgs)
    assert emu.thread.is_alive()


def test_live_target_still_runs_plans_after_the_fuzzing(live, ctrls):
    cfg, emu = live
    assert emu.wait_idle()
    assert ping(emu.target, cfg)["protocol_version"] == 1
    plan = tracking_plan(cfg, ctrls["fo"], 1.0, 1, 1)
    drv = RigDriver(cfg, emu.target)
    drv.load(plan)
    assert sum(len(b) for b in drv.run()) == plan.n_samples and drv.end.status == "complete"
