"""Many repetitions (issue 22): runs per second and peak memory of ``run --reps N``, and how soon the first run of
900 plans is archived -- each as a ``twomass`` process of its own, as a user types it.

* ``reps_100_runs_per_s``: ``twomass run tracking --controller fo --delay 1.0 --reps 100`` -- 100 runs, every
  sample archived -- over the process's wall time (start-up, plans, runs, commits);
* ``reps_100_peak_rss_MB``, ``reps_10_peak_rss_MB``: the largest resident set of that command's processes (its
  own and its workers', as GNU time's ``%M``), with 100 and with 10 repetitions: flat memory means the two agree;
* ``first_run_latency_900_plans_s``: ``twomass run tracking --controller fo --reps 300`` over the three default
  delays (900 plans): from the start of the process until the first run is in the archive (then it is stopped).

The processes share the bench's cache root (its designs stored by the steps before, as a user's are after their
first ``twomass design`` or campaign).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from ..processes import PARENT_PID_VARIABLE, child_env

__all__ = ["first_run_latency_s", "reps_numbers", "run_reps"]

_PEAK = ("import ctypes, os, resource, signal, subprocess, sys\n"
         "prctl = getattr(ctypes.CDLL(None), 'prctl', None)  # Linux\n"
         "if prctl is not None: prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: end with the bench\n"
         "if os.getppid() != int(os.environ.pop(sys.argv[1])): sys.exit(125)\n"
         "env = {**os.environ, sys.argv[1]: str(os.getpid())}  # the command ends with this wrapper\n"
         "r = subprocess.run(sys.argv[2:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)\n"
         "sys.stderr.buffer.write(r.stderr[-2000:])\n"
         "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
"""A wrapper that runs a command and prints its exit code and the largest resident set of its process tree [kB].

It ends with the bench, and the command (told its parent by :data:`~twomass.processes.PARENT_PID_VARIABLE`, the
wrapper's pid, not the bench's) ends with it."""


def _twomass(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "twomass", *map(str, args)]


def run_reps(archive: Path, reps: int, env: Mapping[str, str] | None = None) -> dict[str, float]:
    """``twomass run tracking --controller fo --delay 1.0 --reps REPS`` into ``archive``: its wall time [s], runs per
    second and peak resident set [MB].

    Raises
    ------
    RuntimeError
        If the command failed (with its exit code and last line on stderr): a failed step is no number.
    """
    cmd = [sys.executable, "-c", _PEAK, PARENT_PID_VARIABLE, *_twomass("run", "tracking", "--controller", "fo", "--delay", "1.0", "--reps", str(reps),
                                                  "--archive", archive)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, errors="replace",  # its tail of stderr may cut a character
                       env=child_env(dict(env or os.environ)), check=False)
    wall = time.perf_counter() - t0
    try:
        rc, kb = (int(v) for v in r.stdout.split()[-2:])
    except ValueError:
        rc, kb = r.returncode, 0
    if rc != 0:
        last = (r.stderr.strip().splitlines() or ["(nothing on stderr)"])[-1]
        raise RuntimeError(f"bench: run --reps {reps} exited {rc}: {last}")
    return {"wall_s": wall, "runs_per_s": reps / wall, "peak_rss_MB": kb / 1024.0}


def first_run_latency_s(archive: Path, reps: int = 300, env: Mapping[str, str] | None = None,
                        timeout_s: float = 120.0) -> float | None:
    """Seconds from starting ``twomass run tracking --controller fo --reps REPS`` (three delays: 3 x REPS plans) until
    its first run is archived (a final run file in ``runs/``); the command is then stopped.  None if none came."""
    runs = archive / "runs"
    t0 = time.perf_counter()
    proc = subprocess.Popen(_twomass("run", "tracking", "--controller", "fo", "--reps", str(reps), "--archive", archive),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env(dict(env or os.environ)))
    try:
        while time.perf_counter() - t0 < timeout_s and proc.poll() is None:
            if runs.is_dir() and any(p.suffix == ".mcap" and not p.name.startswith(".") for p in runs.iterdir()):
                return time.perf_counter() - t0
            time.sleep(0.005)
        return None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def reps_numbers(root: Path, env: Mapping[str, str] | None = None) -> dict[str, float | str | None]:
    """The numbers of the module docstring, measured under ``root``; a failed command gives ``reps_error`` (its
    exit code and last line) instead of them, and the bench goes on."""
    out: dict[str, float | str | None] = {}
    try:
        ten = run_reps(root / "reps-10", 10, env)
        hundred = run_reps(root / "reps-100", 100, env)
    except RuntimeError as exc:
        return {"reps_error": str(exc)}
    out["reps_10_peak_rss_MB"] = ten.get("peak_rss_MB")
    out["reps_100_runs_per_s"] = hundred.get("runs_per_s")
    out["reps_100_peak_rss_MB"] = hundred.get("peak_rss_MB")
    out["first_run_latency_900_plans_s"] = first_run_latency_s(root / "reps-900", 300, env)
    return out


if __name__ == "__main__":  # python -m twomass.bench.scale DIR: the numbers as JSON (e.g. for another checkout)
    print(json.dumps(reps_numbers(Path(sys.argv[1])), indent=1))
