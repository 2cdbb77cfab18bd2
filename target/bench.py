"""Benchmark of the C reference target beside the Python emulator (numbers, not a timed test).

    python target/bench.py [--json] [--horizon-s 20]

* ``c_target_lateness_p99_us``, ``c_target_lateness_max_us``: per-sample lateness of a paced
  (``--realtime``) 21 s tracking run (release ``t0 + k Ts`` to the end of the command's write;
  docs/protocol.md section 8.1), with ``c_target_late_samples`` (over Ts/2),
  ``c_target_deadline_misses`` (over Ts) and ``c_target_scheduling``;
* ``c_target_block_lateness_max_us``: the same run's SAMPLES frames, handed to the socket after
  the end of their last sample period (section 8's block lateness: comparable to the emulator's);
* ``c_target_stream_samples_per_s``: an unpaced 21 s run through the project's host (RigDriver);
* ``emulator_block_lateness_max_us``, ``emulator_deadline_misses`` (per 10 ms block): the same paced
  run on ``twomass rig serve --realtime``; ``emulator_stream_samples_per_s``: unpaced, in-process
  (as ``twomass bench``'s ``rig_stream_samples_per_s``). The emulator has no per-sample lateness;
* ``machine_cyclictest_p99_us``, ``machine_cyclictest_max_us``: rt-tests' cyclictest at the same
  period and priority for as long, if installed: what the machine allows (it skips the cycles it
  missed, the target computes every sample late instead, so a stall counts once there and
  stall/Ts times here).

DONE carries the maximum and the misses; p99 and the count over Ts/2 are in DONE's statistics tail,
which the project's host does not ask for yet, so this script reads them from the target's log line.
Meant to be wired into ``twomass bench`` as :func:`c_target_numbers`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
BINARY = HERE / "twomass-target"
_LATE_RE = re.compile(r"lateness max (?P<max>[\d.]+) us, p99 (?P<p99>[\d.]+) us, (?P<late>\d+) of (?P<count>\d+) samples over "
                      r"Ts/2, (?P<misses>\d+) deadline misses \(stream: max block lateness (?P<block>-?[\d.]+) ms\)")


def build() -> Path:
    """``make -C target`` (quietly); the binary."""
    r = subprocess.run(["make", "-C", str(HERE)], check=False, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"make -C target failed: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
    return BINARY


@contextlib.contextmanager
def c_target(*args: str, timeout_s: float = 30.0) -> Iterator[tuple[str, Path]]:
    """``twomass-target --port 0 ARGS`` as a process: yields its ``HOST:PORT`` and its log file; SIGTERM at the end."""
    with tempfile.TemporaryDirectory(prefix="twomass-ctarget-bench-") as td:
        log = Path(td) / "target.log"
        with open(log, "w") as out:
            proc = subprocess.Popen([str(build()), "--port", "0", *args], stdout=out, stderr=subprocess.STDOUT)
        try:
            end = time.monotonic() + timeout_s
            hit = None
            while hit is None and proc.poll() is None and time.monotonic() < end:
                hit = re.search(r"listening on (\S+:\d+)", log.read_text())
                time.sleep(0.02)
            if hit is None:
                raise RuntimeError(f"the C target did not start: {log.read_text().strip()[-300:]}")
            yield hit.group(1), log
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _run_line(log: Path, timeout_s: float = 5.0) -> re.Match:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        hits = list(_LATE_RE.finditer(log.read_text()))
        if hits:
            return hits[-1]
        time.sleep(0.05)
    raise RuntimeError(f"no lateness in the target's log: {log.read_text()[-500:]}")


def c_target_numbers(cfg: Any = None, horizon_s: float = 20.0) -> dict[str, Any]:
    """The C target's numbers (and the emulator's beside them) for a ``start_s + horizon_s`` tracking run."""
    from twomass.bench.link import measure_stream
    from twomass.config import load_config
    from twomass.drivers.rig.emulator import serve_process

    cfg = cfg or load_config()
    out: dict[str, Any] = {}
    with c_target("--realtime") as (target, log):
        m = measure_stream(cfg, target=target, horizon_s=horizon_s)
        line = _run_line(log)
        sched = re.search(r"scheduling ([^,]+(?:\([^)]*\))?)", log.read_text())
        net = re.search(r"network thread ([^,)]+)", log.read_text())
    out.update({
        "c_target_lateness_p99_us": float(line["p99"]), "c_target_lateness_max_us": float(line["max"]),
        "c_target_late_samples": int(line["late"]), "c_target_deadline_misses": int(line["misses"]),
        "c_target_realtime_samples": int(line["count"]), "c_target_block_lateness_max_us": float(line["block"]) * 1e3,
        "c_target_done_max_lateness_us": m["max_lateness_s"] * 1e6, "c_target_realtime_run_s": m["run_s"],
        "c_target_host_busy_fraction": m["host_busy_fraction"], "c_target_scheduling": sched.group(1) if sched else None,
        "c_target_network_scheduling": net.group(1) if net else None,
    })
    with c_target() as (target, _):
        m = measure_stream(cfg, target=target, horizon_s=horizon_s)
    out["c_target_stream_samples_per_s"] = m["samples_per_s"]
    with serve_process(realtime=True) as target:
        m = measure_stream(cfg, target=target, horizon_s=horizon_s)
    out.update({"emulator_block_lateness_max_us": m["max_lateness_s"] * 1e6, "emulator_deadline_misses": m["deadline_misses"],
                "emulator_blocks": m["blocks"], "emulator_realtime_run_s": m["run_s"]})
    out["emulator_stream_samples_per_s"] = measure_stream(cfg, realtime=False, horizon_s=horizon_s)["samples_per_s"]
    out.update(cyclictest_numbers(cfg.rig.Ts_s, cfg.protocol.tracking.start_s + horizon_s))
    return out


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print the numbers as JSON")
    ap.add_argument("--horizon-s", type=float, default=20.0, help="tracking horizon [s] (the run is 1 s longer)")
    a = ap.parse_args(argv)
    nums = c_target_numbers(horizon_s=a.horizon_s)
    if a.json:
        print(json.dumps(nums, indent=2))
    else:
        for k, v in nums.items():
            print(f"{k:34s} {v:.6g}" if isinstance(v, float) else f"{k:34s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
