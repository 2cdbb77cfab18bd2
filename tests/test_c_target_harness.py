"""The C reference target (target/) driven from Python: build it, start it, read its log, talk to it.

No tests here: the helpers of tests/test_c_target*.py.  :func:`start_c_target` has the signature of
:func:`twomass.drivers.rig.start_emulator` and returns a handle with the parts of the emulator's
handle that the rig tests use (``target``, ``port``, ``runs``, ``errors``, ``wait_idle``, ``stop``,
``emulator.output_V``, ``emulator.refused``), read from the target's log; so a test written for the
emulator can be pointed at the C target (see :data:`TARGET_KINDS`).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
import pytest

from twomass.bench import ctarget
from twomass.bench.ctarget import TARGET_DIR, c_compiler
from twomass.config import Config, load_config
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.emulator import Fault

ROOT = Path(__file__).resolve().parents[1]
BINARY = TARGET_DIR / ctarget.BINARIES[False]
TARGET_KINDS = ("emulator", "c")
"""The two targets a rig protocol test can run against (the ``target_kind`` fixture's params)."""

SHORT = {"protocol": {"tracking": {"horizon_s": 2.0}, "disturbance": {"start_s": 0.5, "horizon_s": 1.5}},
         "link": {"reply_timeout_s": 0.5}}
"""3 s tracking runs and a quick host (test_rig.py's)."""
NO_NOISE = {"sim": {"sensor_noise_std_m": 0.0}}
"""Without sensor noise the C target equals --driver sim to rounding (its generator differs from numpy's)."""
SANITIZER_WORDS = ("AddressSanitizer", "UndefinedBehaviorSanitizer", "runtime error:", "LeakSanitizer")
SANITIZE_ALL = os.environ.get("TWOMASS_CTARGET_SANITIZE") == "1"
"""TWOMASS_CTARGET_SANITIZE=1: every test runs the sanitizer build (``make -C target sanitize``)."""
SANITIZER_ENV = {"ASAN_OPTIONS": "abort_on_error=1:halt_on_error=1:detect_leaks=1",
                 "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}


@pytest.fixture(params=TARGET_KINDS, name="target_kind")
def target_kind_fixture(request: pytest.FixtureRequest) -> str:
    """The fixture ``target_kind``: which target a test runs against, the in-process emulator or the C target
    (built first).  A module that wants it imports ``target_kind_fixture`` (pytest finds it by its name)."""
    if request.param == "c":
        build()
    return str(request.param)


@functools.cache
def build(sanitize: bool = False) -> Path:
    """``make -C target [sanitize]`` once per session (:func:`twomass.bench.ctarget.build`); the binary's path.
    Skips the test where the target cannot be built (no C compiler or make); make's warnings fail it."""
    if c_compiler() is None or shutil.which("make") is None:
        pytest.skip("no C compiler (cc/gcc/clang) or make on this machine: the C target cannot be built")
    with open(TARGET_DIR / ".build.lock", "w") as lock:  # pytest-xdist workers build one at a time
        fcntl.flock(lock, fcntl.LOCK_EX)
        binary, out = ctarget.build(sanitize)  # a failed make raises, with its last line
    warnings = [ln for ln in out.splitlines() if "warning:" in ln]
    assert not warnings, "\n".join(warnings)
    return binary


# --------------------------------------------------------------------------
# the target as a process, its log parsed


@dataclass
class CRunRecord:
    """One run as the C target logged it (the fields of the emulator's RunRecord that its log gives)."""

    label: str
    status: str
    cause: str
    n_samples: int
    n_plan: int
    output_V: float
    done_sent: bool
    reason: str
    lateness: str = ""

    @property
    def safe_output(self) -> bool:
        return True  # the log line is written after the safe output was applied


_RUN_RE = re.compile(r"host \S+: run '(?P<label>.*)' (?P<status>complete|aborted|failed) \((?P<cause>\w+)\) "
                     r"after (?P<n>\d+) of (?P<N>\d+) samples(?P<late>.*?); output at the safe (?P<out>\S+) V; "
                     r"DONE (?P<done>sent|not sent \(the link is gone\))(?:: (?P<reason>.*))?$")
_ERR_RE = re.compile(r"host \S+: ERROR (?P<code>[A-Z_]+): (?P<text>.*)$")
_SAFE_RE = re.compile(r"output at the safe (\S+) V")
_CONNECTED_RE = re.compile(r"host \S+ connected$")
_DISCONNECTED_RE = re.compile(r"host \S+ disconnected")


class _EmulatorView:
    """What tests read of ``handle.emulator`` (output_V, refused, live), from the log."""

    def __init__(self, handle: CTarget) -> None:
        self._h = handle

    @property
    def output_V(self) -> float:
        for line in reversed(self._h.log_lines()):
            m = _SAFE_RE.search(line)
            if m:
                return float(m.group(1))
        return self._h.safe_output_V

    @property
    def refused(self) -> int:
        return sum("refused: busy" in ln for ln in self._h.log_lines())

    @property
    def live(self) -> dict[str, Any]:
        return {"state": "listening" if self._h.idle() else "connected"}


class _ThreadView:
    def __init__(self, handle: CTarget) -> None:
        self._h = handle

    def is_alive(self) -> bool:
        return self._h.proc.poll() is None


class CTarget:
    """``target/twomass-target --port 0 ...`` as a process; its log in a file (never an undrained pipe)."""

    def __init__(self, cfg: Config | None = None, *, config_paths: Iterable[str | Path] = (), realtime: bool = False,
                 faults: Iterable[Fault | str] = (), args: Iterable[str] = (), sanitize: bool = False,
                 env: dict[str, str] | None = None, timeout_s: float = 30.0) -> None:
        sanitize = sanitize or SANITIZE_ALL
        self.sanitize = sanitize
        self.binary = build(sanitize)
        self._tmp = tempfile.TemporaryDirectory(prefix="twomass-ctarget-")
        tmp = Path(self._tmp.name)
        cmd = [str(self.binary), "--port", "0"]
        if cfg is not None:
            (tmp / "target.toml").write_text(cfg.to_toml())
            cmd += ["--config", str(tmp / "target.toml")]
        for p in config_paths:
            cmd += ["--config", str(p)]
        if realtime:
            cmd.append("--realtime")
        for f in faults:
            cmd += ["--fault", f.spec if isinstance(f, Fault) else str(f)]
        cmd += list(args)
        self.cmd = cmd
        self.cfg = cfg or load_config()
        self.safe_output_V = self.cfg.rig.safe_output_V
        self.log_path = tmp / "target.log"
        self.err_path = tmp / "target.err"
        e = dict(os.environ)
        e.update(SANITIZER_ENV if sanitize else {})
        e.update(env or {})
        with open(self.log_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=e)
        end = time.monotonic() + timeout_s
        m = None
        while m is None and self.proc.poll() is None and time.monotonic() < end:
            m = re.search(r"listening on (\S+):(\d+)", self.log_path.read_text())
            if m is None:
                time.sleep(0.01)
        if m is None:
            self.stop()
            raise AssertionError(f"the C target did not start: {self.stderr().strip() or self.log().strip()}")
        self.host, self.port = m.group(1), int(m.group(2))
        self.target = f"{self.host}:{self.port}"
        self.emulator = _EmulatorView(self)
        self.thread = _ThreadView(self)
        self.returncode: int | None = None

    # ---------------------------------------------------------------- the log

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def log_lines(self) -> list[str]:
        return self.log().splitlines()

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    @property
    def runs(self) -> list[CRunRecord]:
        out = []
        for line in self.log_lines():
            m = _RUN_RE.search(line)
            if m:
                out.append(CRunRecord(m["label"], m["status"], m["cause"], int(m["n"]), int(m["N"]), float(m["out"]),
                                      m["done"] == "sent", m["reason"] or "", m["late"]))
        return out

    @property
    def errors(self) -> list[tuple[str, str]]:
        return [(m["code"], m["text"]) for ln in self.log_lines() if (m := _ERR_RE.search(ln))]

    def idle(self) -> bool:
        lines = self.log_lines()
        return sum(bool(_CONNECTED_RE.match(ln)) for ln in lines) == sum(bool(_DISCONNECTED_RE.match(ln)) for ln in lines)

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until no host is connected (every session logged its end); True if so."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.idle():
                return True
            time.sleep(0.01)
        return False

    def wait_for(self, pattern: str, timeout: float = 10.0, count: int = 1) -> re.Match:
        """The ``count``-th log line matching ``pattern`` (regex), waiting for it."""
        end = time.monotonic() + timeout
        while True:
            hits = [m for ln in self.log_lines() if (m := re.search(pattern, ln))]
            if len(hits) >= count:
                return hits[count - 1]
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(f"no {count} log lines match {pattern!r}:\n{self.log()}\n{self.stderr()}")
            time.sleep(0.01)

    # ---------------------------------------------------------------- ending

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Signal the target (SIGTERM), wait for it; its exit code (a hung target is killed: an error)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"the C target did not stop within {timeout} s of signal {sig}") from None
        self.returncode = self.proc.returncode
        return self.returncode

    def sanitizer_report(self) -> str | None:
        """The sanitizer's report on stderr, if any."""
        err = self.stderr()
        return err if any(w in err for w in SANITIZER_WORDS) else None

    def close(self) -> None:
        """Stop the target (its log stays readable until the handle is dropped); a sanitizer report fails the test."""
        with contextlib.suppress(AssertionError):
            self.stop()
        report = self.sanitizer_report()
        assert report is None, report[-4000:]

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_c_target(cfg: Config | None = None, host: str = "127.0.0.1", port: int = 0, realtime: bool = False,
                   faults: Iterable[Fault | str] = (), **opts: Any) -> CTarget:
    """The C target with :func:`~twomass.drivers.rig.start_emulator`'s signature (``host``, ``port`` as given
    there are ignored: the target listens on 127.0.0.1, port 0); ``block_s`` maps to ``--block-ms``."""
    args = []
    if "block_s" in opts:
        args += ["--block-ms", str(opts.pop("block_s") * 1e3)]
    if "rt_priority" in opts:
        args += ["--rt-priority", str(opts.pop("rt_priority"))]
    opts.pop("log", None)
    opts.pop("max_payload", None)
    return CTarget(cfg, realtime=realtime, faults=faults, args=args, **opts)


@contextlib.contextmanager
def start_target(kind: str, cfg: Config | None = None, **opts: Any) -> Iterator[Any]:
    """A target of ``kind`` (:data:`TARGET_KINDS`): the in-process emulator or the C target, as a context manager."""
    if kind == "emulator":
        from twomass.drivers.rig import start_emulator

        with start_emulator(cfg, **opts) as h:
            yield h
    elif kind == "c":
        with start_c_target(cfg, **opts) as h:
            yield h
    else:
        raise ValueError(kind)


# --------------------------------------------------------------------------
# a hand-written host on a plain socket


class RawHost:
    """A host on a plain socket: sends what it is told (also garbage), reads messages with a bound.

    ``flags`` go into its HELLO; with :data:`~twomass.drivers.rig.protocol.HOST_FLAG_DONE_STATS` it reads the
    statistics tail of the DONEs of a target whose HELLO offers it (and only then)."""

    def __init__(self, target: str, timeout: float = 5.0, flags: int = 0) -> None:
        host, port = target.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.dec = P.FrameDecoder()
        self.seq = 0
        self.timeout = timeout
        self.flags = flags
        self.target_flags = 0
        self.frames: list[P.Frame] = []

    def send(self, msg: Any) -> None:
        self.send_raw(P.encode_message(msg, self.seq))

    def send_raw(self, data: bytes, count: bool = True) -> None:
        self.sock.sendall(data)
        self.seq += int(count)

    def hello(self) -> P.Hello:
        self.send(P.Hello(flags=self.flags, name="test host"))
        got = self.messages(P.Hello)
        assert got and isinstance(got[-1], P.Hello), got
        return got[-1]

    def _decode(self, fr: P.Frame) -> Any:
        msg = P.decode_message(fr, with_stats=bool(self.flags & P.HOST_FLAG_DONE_STATS and self.target_flags & P.FLAG_DONE_STATS))
        if isinstance(msg, P.Hello):
            self.target_flags = msg.flags
        return msg

    def messages(self, until: type | None = None, timeout: float | None = None) -> list:
        """Messages until one of type ``until`` (or EOF / a reset / the timeout)."""
        end = time.monotonic() + (timeout or self.timeout)
        got: list = []
        while time.monotonic() < end:
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                data = self.sock.recv(1 << 16)
            except (TimeoutError, ConnectionResetError):
                break
            if not data:
                break
            frames = self.dec.feed(data)
            self.frames += frames
            got += [self._decode(f) for f in frames]
            if until is not None and any(isinstance(m, until) for m in got):
                break
        return got

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def error_codes(msgs: Iterable[Any]) -> list[int]:
    return [m.code for m in msgs if isinstance(m, P.Error)]


def samples_of(msgs: Iterable[Any]) -> int:
    return sum(len(m) for m in msgs if isinstance(m, P.Samples))


# --------------------------------------------------------------------------
# shared fixtures and shortcuts (imported by the test modules)


def overrides(*parts: dict) -> dict:
    """Nested config overrides merged table by table (later parts win)."""
    out: dict = {}
    for p in parts:
        for k, v in p.items():
            out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def sim_run(cfg: Config, plan: Any) -> tuple[np.ndarray, np.ndarray, Any]:
    """``plan`` on ``--driver sim``: y [m], u [V], the run's end."""
    from twomass.drivers.sim import SimDriver

    drv = SimDriver(cfg)
    drv.load(plan)
    bs = list(drv.run())
    return np.concatenate([b.y_m for b in bs]), np.concatenate([b.u_V for b in bs]), drv.end


def rig_run(cfg: Config, target: str, plan: Any) -> tuple[np.ndarray, np.ndarray, Any]:
    """``plan`` through the project's host (RigDriver) on ``target``: y [m], u [V], the run's end."""
    from twomass.drivers.rig import RigDriver

    drv = RigDriver(cfg, target)
    drv.load(plan)
    bs = list(drv.run())
    return np.concatenate([b.y_m for b in bs]), np.concatenate([b.u_V for b in bs]), drv.end


def cli_env() -> dict[str, str]:
    """The environment for a ``twomass`` process (no debug tracebacks)."""
    e = dict(os.environ)
    e.pop("TWOMASS_DEBUG", None)
    return e


def twomass_cli(*args: Any, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m twomass ARGS`` as a process, from the project's root."""
    import sys

    return subprocess.run([sys.executable, "-m", "twomass", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=cli_env(), cwd=ROOT)
