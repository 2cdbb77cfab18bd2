"""The C reference target's numbers beside the emulator's (``twomass bench``; was target/bench.py).

The target is built from the checkout's ``target/`` with ``make`` where a C compiler is there
(:func:`build`), and runs as a process of its own.  Where it cannot be built -- no C compiler or
``make``, no ``target/`` beside the package (an installed copy, not a checkout), a failed build --
:func:`c_target_numbers` says why in ``c_target_error`` and measures nothing else: the bench goes on.

* ``c_target_stream_samples_per_s``: an unpaced 21 s tracking run through the project's host
  (RigDriver), as ``rig_stream_samples_per_s`` is for the emulator (in this process);
* without ``quick``, a paced (``--realtime``) 21 s run: ``c_target_lateness_p99_us``,
  ``c_target_lateness_max_us``, per sample (release ``t0 + k Ts`` to the end of the command's
  write, docs/protocol.md 8.1: DONE's maximum and statistics tail), ``c_target_late_samples`` (over
  Ts/2), ``c_target_deadline_misses`` (over Ts), ``c_target_lateness_count`` (the samples measured),
  ``c_target_scheduling`` and ``c_target_network_scheduling`` (from its HELLO);
  and the emulator as a process of its own beside it: ``emulator_stream_samples_per_s`` (unpaced);
* ``machine_cyclictest_p99_us``, ``machine_cyclictest_max_us``: rt-tests' cyclictest at the same
  period and priority for as long, if installed (not with ``quick``): what the machine allows (it
  skips the cycles it missed, the target computes every sample late instead, so a stall counts once
  there and stall/Ts times here).

The emulator's paced numbers (``emulator_lateness_p99_us``, ``emulator_lateness_max_us``) come from
its 21 s run of :func:`twomass.bench.link.rig_numbers`: the lateness of its 10 ms blocks
(docs/protocol.md 8), the emulator has no per-sample lateness.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..config import Config
from ..drivers.rig.emulator import listening_process, serve_process
from ..errors import DriverError
from .link import measure_stream

__all__ = ["TARGET_DIR", "CTargetUnavailable", "build", "c_compiler", "c_target", "c_target_numbers", "cyclictest_numbers"]

TARGET_DIR = Path(__file__).resolve().parents[2] / "target"
"""The C target's sources: ``target/`` of the checkout this package is in."""
BINARIES = {False: "twomass-target", True: "twomass-target-sanitize"}  # make's goals: all, sanitize


class CTargetUnavailable(Exception):
    """The C target cannot be built here; the message says why."""


def c_compiler() -> str | None:
    """The C compiler ``make`` will use (``$CC``, else cc, gcc or clang), if there is one."""
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")


def build(sanitize: bool = False, target_dir: Path = TARGET_DIR) -> tuple[Path, str]:
    """``make -C target [sanitize]``: the binary and make's output (make rebuilds only what changed).

    Raises
    ------
    CTargetUnavailable
        Without the sources, a C compiler or make, or if make fails (its last line).
    """
    if not (target_dir / "Makefile").is_file():
        raise CTargetUnavailable(f"no C target sources at {target_dir} (not a source checkout of twomass)")
    if c_compiler() is None:
        raise CTargetUnavailable("no C compiler (cc, gcc or clang) on this machine: the C target cannot be built")
    if shutil.which("make") is None:
        raise CTargetUnavailable("no make on this machine: the C target cannot be built")
    r = subprocess.run(["make", "-C", str(target_dir), *(["sanitize"] if sanitize else [])], capture_output=True,
                       text=True, timeout=600, check=False)
    out = r.stdout + r.stderr
    if r.returncode != 0:
        raise CTargetUnavailable(f"make -C {target_dir} failed: {(out.strip().splitlines() or ['no output'])[-1]}")
    return target_dir / BINARIES[sanitize], out


@contextlib.contextmanager
def c_target(*args: str, binary: Path | None = None) -> Iterator[str]:
    """``twomass-target --port 0 ARGS`` as a process (built first unless ``binary`` is given); yields its ``HOST:PORT``."""
    exe = binary or build()[0]
    with listening_process([str(exe), "--port", "0", *args], name="the C target") as target:
        yield target


def c_target_numbers(cfg: Config, quick: bool = False, horizon_s: float = 20.0) -> dict[str, Any]:
    """The C target's numbers for ``start_s + horizon_s`` tracking runs (see the module docstring)."""
    try:
        binary = build()[0]
        with c_target(binary=binary) as target:
            out: dict[str, Any] = {"c_target_stream_samples_per_s": measure_stream(cfg, target=target, horizon_s=horizon_s)["samples_per_s"]}
        if quick:
            return out
        with c_target("--realtime", binary=binary) as target:
            m = measure_stream(cfg, target=target, horizon_s=horizon_s)
    except (CTargetUnavailable, DriverError, OSError, subprocess.SubprocessError) as exc:
        return {"c_target_error": str(exc)}
    info = m.get("target_info") or {}
    out.update({
        "c_target_lateness_p99_us": _us(m["p99_lateness_s"]), "c_target_lateness_max_us": _us(m["max_lateness_s"]),
        "c_target_late_samples": m["late_samples"], "c_target_deadline_misses": m["deadline_misses"],
        "c_target_lateness_count": m["lateness_count"], "c_target_realtime_run_s": m["run_s"],
        "c_target_host_busy_fraction": m["host_busy_fraction"], "c_target_scheduling": info.get("scheduling"),
        "c_target_network_scheduling": info.get("network_scheduling"),
    })
    try:
        with serve_process() as target:
            out["emulator_stream_samples_per_s"] = measure_stream(cfg, target=target, horizon_s=horizon_s)["samples_per_s"]
    except DriverError as exc:
        out["emulator_stream_error"] = str(exc)
    out.update(cyclictest_numbers(cfg.rig.Ts_s, cfg.protocol.tracking.start_s + horizon_s))
    return out


def _us(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e6


def cyclictest_numbers(Ts_s: float, duration_s: float, priority: int = 10) -> dict[str, Any]:
    """p99 and max wake-up latency [us] of ``cyclictest`` at period Ts (empty if it is not installed)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return {}
    r = subprocess.run([exe, "--mlockall", f"--priority={priority}", f"--interval={round(Ts_s * 1e6)}",
                        f"--duration={math.ceil(duration_s)}", "-q", "-t", "1", "-h", "20000"],
                       check=False, capture_output=True, text=True)
    hist = {int(a): int(b) for a, b in re.findall(r"^(\d+)\s+(\d+)$", r.stdout, re.M)}
    mx = re.search(r"Max Latencies: (\d+)", r.stdout)
    total = sum(hist.values())
    if r.returncode != 0 or not total or mx is None:
        return {"machine_cyclictest_error": (r.stderr or r.stdout).strip()[-200:]}
    cum, p99 = 0, None
    for us in sorted(hist):
        cum += hist[us]
        if cum >= 0.99 * total:
            p99 = us
            break
    return {"machine_cyclictest_p99_us": p99, "machine_cyclictest_max_us": int(mx.group(1)),
            "machine_cyclictest_cycles": total}
