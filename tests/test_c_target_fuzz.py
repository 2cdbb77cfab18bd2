"""A random fuzz of the C target's sanitizer build (-fsanitize=address,undefined) through real sockets.

At least 10 000 frames from a seeded generator: garbage, headers of any length, any type before and
after HELLO, payloads of the right size with random contents and of wrong sizes, plans with random
(also non-finite) numbers and shapes, runs started and then hit by more frames, truncated and
bit-flipped streams.  Whatever the target answers must be well-formed protocol v1; it must keep
serving (a plan still runs afterwards), exit 0 on SIGTERM, and its stderr must hold no sanitizer
report (ASAN_OPTIONS=abort_on_error=1:halt_on_error=1, UBSAN_OPTIONS=halt_on_error=1).
"""

from __future__ import annotations

import math
import random
import socket
import struct
import time

import numpy as np
import pytest

from twomass.config import load_config
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, ping
from twomass.experiments import tracking_plan

from .test_c_target_harness import SANITIZER_WORDS, SHORT, CTarget, build, overrides, rig_run

N_FRAMES = 10_000
SEED = 24  # the number: the same frames on every run
SPECIAL = [0.0, -0.0, 1.0, -1.0, 2e-4, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]
_FIXED_SIZES = {P.MsgType.READY: 24, P.MsgType.START: 4, P.MsgType.HEARTBEAT: 12}


def _f64(rng: random.Random) -> float:
    return rng.choice(SPECIAL) if rng.random() < 0.2 else rng.gauss(0.0, 10.0 ** rng.randint(-6, 3))


def _text(rng: random.Random, n: int) -> bytes:
    raw = bytes(rng.randrange(256) for _ in range(n)) if rng.random() < 0.3 else "".join(
        rng.choice("abcä€\n\t ") for _ in range(n)).encode()
    claimed = len(raw) if rng.random() < 0.8 else rng.randrange(0, 0x10000)
    return struct.pack("<H", claimed) + raw


def _load(rng: random.Random, runnable: bool) -> bytes:
    """A LOAD: well-formed (runnable: Ts, limits and numbers a target takes) or with random numbers."""
    n, nc, nd = rng.randint(1, 300), rng.randint(0, 6), rng.randint(0, 400)
    arr = (lambda *shape: np.array([_f64(rng) for _ in range(int(np.prod(shape)))]).reshape(shape)) if not runnable else (
        lambda *shape: np.array([rng.uniform(-0.5, 0.5) for _ in range(int(np.prod(shape)))]).reshape(shape))
    m = P.Load(n_samples=n, delay_samples=nd, seed=rng.randrange(2**64), Ts_s=2e-4 if runnable or rng.random() < 0.5 else _f64(rng),
               tau_s=nd * 2e-4, u_bias_V=rng.uniform(0, 8) if runnable else _f64(rng), u_gain=rng.uniform(0, 2) if runnable else _f64(rng),
               u_hold_V=4.0, jitter_amplitude_V=rng.choice([0.0, 0.4]), jitter_freq_rad_s=450.0, jitter_phase_rad=rng.uniform(-7, 7),
               u_min_V=0.0, u_max_V=10.0, y_min_m=-0.002 if runnable else _f64(rng), y_max_m=0.022,
               x0=np.array([0.01, 0.0, 0.01, 0.0]) if runnable else arr(4), A=arr(nc, nc), B=arr(nc, 2), C=arr(1, nc), D=arr(1, 2),
               xc0=arr(nc), r_m=np.full(n, 0.01) if runnable else arr(n), u_ff_V=arr(n), d_V=arr(n),
               label="".join(rng.choice("ab/1ü") for _ in range(rng.randint(0, 20))), flags=0 if runnable else rng.choice([0, 0, 1]))
    payload = bytearray(m.encode())
    if not runnable and rng.random() < 0.5:  # a header field of any value: N, nd, nc, the label's length
        off = rng.choice([0, 4, 8, 152])
        size = 2 if off == 152 else 4
        payload[off:off + size] = rng.randrange(2 ** (8 * size)).to_bytes(size, "little")
    return bytes(payload)


def _payload(rng: random.Random, mtype: int) -> bytes:
    r = rng.random()
    if mtype == P.MsgType.LOAD:
        return _load(rng, runnable=r < 0.3) if r < 0.8 else bytes(rng.randrange(256) for _ in range(rng.randint(0, 400)))
    if mtype == P.MsgType.HELLO and r < 0.6:
        return struct.pack("<HBBId", rng.choice([1, 1, 2, 0, 65535]), rng.randrange(256), rng.randrange(256), rng.randrange(2**32),
                           _f64(rng)) + _text(rng, rng.randint(0, 30)) + _text(rng, rng.randint(0, 30))
    if mtype in (P.MsgType.STOP, P.MsgType.ABORT) and r < 0.7:
        return _text(rng, rng.randint(0, 600))
    if mtype == P.MsgType.ERROR and r < 0.7:
        return struct.pack("<H", rng.randrange(65536)) + _text(rng, rng.randint(0, 50))
    if mtype == P.MsgType.DONE and r < 0.6:
        return bytes(rng.randrange(256) for _ in range(40)) + _text(rng, rng.randint(0, 40))
    if mtype == P.MsgType.SAMPLES and r < 0.6:
        n = rng.randint(0, 20)
        claimed = n if rng.random() < 0.7 else rng.randrange(2**32)
        return struct.pack("<II", rng.randrange(2**32), claimed) + bytes(32 * n)
    if mtype in _FIXED_SIZES and r < 0.7:
        size = _FIXED_SIZES[P.MsgType(mtype)] + (0 if rng.random() < 0.7 else rng.choice([-1, 1, 5]))
        if mtype == P.MsgType.START and rng.random() < 0.8:
            return bytes(max(size, 0))
        return bytes(rng.randrange(256) for _ in range(max(size, 0)))
    return bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))


def _connection(rng: random.Random, runnable: bytes) -> tuple[bytes, int]:
    """The bytes one fuzzing host sends, and how many frames (or garbage chunks) they are."""
    kind = rng.random()
    if kind < 0.08:  # garbage
        return bytes(rng.randrange(256) for _ in range(rng.randint(1, 2048))), 1
    if kind < 0.14:  # a header with any length, maybe any version
        head = P.MAGIC + bytes([rng.choice([1, 1, 0, 2, 255]), rng.randrange(256)]) + struct.pack("<II", 0, rng.randrange(2**32))
        return head + bytes(rng.randrange(256) for _ in range(rng.randint(0, 20))), 1
    frames: list[bytes] = []
    seq = 0
    if kind > 0.2:
        frames.append(P.encode_message(P.Hello(), 0))
        seq = 1
    if kind > 0.6:  # a run: a plan it takes, START, then more frames during (or after) the run
        frames += [P.encode_frame(P.MsgType.LOAD, seq, runnable), P.encode_message(P.Start(), seq + 1)]
        seq += 2
    for _ in range(rng.randint(1, 12)):
        mtype = rng.choice([*range(1, 11), *range(1, 11), rng.randrange(256)])
        frames.append(P.encode_frame(mtype, seq, _payload(rng, mtype)))
        seq += 1
    data = bytearray(b"".join(frames))
    damage = rng.random()
    if damage < 0.1 and data:  # a flipped bit
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif damage < 0.2:  # cut short
        data = data[:rng.randrange(len(data) + 1)]
    elif damage < 0.25:  # a frame out of sequence
        data += P.encode_message(P.Heartbeat(), seq + rng.randint(1, 5))
    return bytes(data), len(frames)


def _exchange(target: str, data: bytes) -> bytes:
    """Send, close our side, read until the target hangs up (bounded)."""
    host, port = target.rsplit(":", 1)
    out = b""
    with socket.create_connection((host, int(port)), timeout=5.0) as s:
        try:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
        except OSError:  # the target may hang up before reading everything
            pass
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            try:
                chunk = s.recv(1 << 16)
            except (TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            out += chunk
    return out


def _well_formed(answer: bytes) -> list:
    """Every frame the target sent is protocol v1 and decodes (a truncated tail is the reset's doing)."""
    msgs = [P.decode_message(f) for f in P.FrameDecoder().feed(answer)]
    assert all(isinstance(m, (P.Hello, P.Error, P.Done, P.Heartbeat, P.Ready, P.Samples)) for m in msgs), msgs
    return msgs


@pytest.mark.slow  # 1.3 s under the sanitizers on 2 cores: CI runs it
def test_ten_thousand_random_frames_against_the_sanitizer_build(ctrls):
    build(sanitize=True)
    cfg = load_config(overrides=overrides(SHORT, {"link": {"silence_timeout_s": 1.0}}))
    rng = random.Random(SEED)
    runnable = _load(rng, runnable=True)
    sent = connections = 0
    seen: dict[str, int] = {}
    with CTarget(cfg, sanitize=True) as t:
        t_start = time.monotonic()
        while sent < N_FRAMES:
            data, n = _connection(rng, runnable)
            for m in _well_formed(_exchange(t.target, data)):
                name = type(m).__name__ if not isinstance(m, P.Error) else m.code_name
                seen[name] = seen.get(name, 0) + 1
            sent += n
            connections += 1
            assert t.alive, t.stderr()
        fuzz_s = time.monotonic() - t_start
        # it serves on: a ping, a real plan through the project's host
        assert t.wait_idle(10) and ping(t.target, cfg)["protocol_version"] == 1
        plan = tracking_plan(cfg, ctrls["hinf"], 1.0, 1, 1)
        _, u, end = rig_run(cfg, t.target, plan)
        assert end.status == "complete" and u.size == plan.n_samples
        assert t.stop() == 0
        err = t.stderr()
    assert not any(w in err for w in SANITIZER_WORDS), err[-4000:]
    assert "internal error" not in t.log()
    assert sent >= N_FRAMES and connections > 500
    # the fuzz reached the paths it is meant to: every error code a host can provoke, runs and their ends
    assert {"BAD_FRAME", "BAD_VERSION", "TOO_LARGE", "UNKNOWN_TYPE", "BAD_STATE", "BAD_PLAN", "BAD_MESSAGE"} <= seen.keys(), seen
    assert {"Hello", "Ready", "Samples", "Done", "Heartbeat"} <= seen.keys(), seen
    print(f"fuzz: {sent} frames in {connections} connections, {fuzz_s:.1f} s; answers {seen}")


@pytest.mark.parametrize("n_bytes", [1, 15, 16, 17, 100])
def test_a_frame_cut_anywhere_is_waited_for_then_the_host_silence_closes(ctrls, n_bytes):
    """A host that sends part of a frame and then nothing: the target waits for the rest (no answer)
    until the silence timeout, answers ERROR SILENCE, closes, and serves the next host."""
    cfg = load_config(overrides={"link": {"silence_timeout_s": 0.3}})
    frame = P.encode_message(load_message(tracking_plan(load_config(overrides=SHORT), ctrls["fo"], 1.0, 1, 1)), 0)
    with CTarget(cfg, sanitize=True) as t:
        with socket.create_connection((t.host, t.port), timeout=3.0) as s:
            s.sendall(frame[:n_bytes])
            t0 = time.monotonic()
            answer = b""
            while True:
                chunk = s.recv(4096)
                if not chunk:
                    break
                answer += chunk
            dt = time.monotonic() - t0
        msgs = _well_formed(answer)
        assert [m.code for m in msgs] == [P.ErrorCode.SILENCE] and 0.25 < dt < 1.5
        assert ping(t.target, cfg)["protocol_version"] == 1
        assert t.stop() == 0
    assert not any(w in t.stderr() for w in SANITIZER_WORDS), t.stderr()

