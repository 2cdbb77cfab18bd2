"""Helpers of the tests that start real twomass commands, kill them and look at what they left (issue 21):
``test_kill_property`` and ``test_concurrency``.

Each command runs in a session of its own, so its descendants are found by their session id even after they
were reparented to init (as in ``test_process_lifetime``).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil

from .conftest import ROOT, merge, short_protocol

SHORT = merge(short_protocol(2.0, repetitions=1), {"protocol": {"tracking": {"transition_s": 1.0}}})
"""Runs of 2.5-3 s (12 500-15 000 samples): a command's writes come thick and fast (the move over 1 s, so that a
sweep's verdict windows fit after it)."""

IDENTIFY = {"identify": {"ku_grid_mm": [2.0, 18.0, 4.0], "ku_transition_s": 1.0, "settle_max_s": 8.0, "settle_tolerance_m": 1e-4,
                         "settle_tolerance_V": 2e-2, "gain_record_s": 3.0, "validate_record_s": 3.0}}
"""``identify all`` in about 8 s: five grid points from each end in 9 s runs (at least 7 of the 10 settle, 6 are needed;
the twin is deterministic), shorter records."""

SWEEP_SPEC = """[sweep]
name = "{name}"
controllers = ["fo", "hinf"]
protocols = ["tracking"]
delay_factors = {{ start = 0.8, stop = 1.6, num = 8 }}
draws = 4
seed = 0
[sweep.uncertainty]
k = {{ dist = "normal", rel_std = 0.05 }}
[sweep.verdict]
window_s = 0.4
"""
"""A small sweep (``.format(name=...)``): both controllers, 8 delays, 4 draws of k -- in tasks of 8 points
(``--batch-points 8``), so that it writes 8 chunks."""
SWEEP_POINTS = 2 * 8 * 4
"""The points of :data:`SWEEP_SPEC`."""

SURVIVOR_WAIT_S = 10.0
"""How long the processes of a killed command may take to end (the issue's bound)."""


def twomass_argv(*args: object) -> list[str]:
    """``python -m twomass ARGS`` as an argument list."""
    return [sys.executable, "-m", "twomass", *map(str, args)]


def session(sid: int) -> list[psutil.Process]:
    """The live (not zombie) processes of session ``sid``."""
    out = []
    for p in psutil.process_iter():
        try:
            if os.getsid(p.pid) == sid and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except (OSError, psutil.Error):
            continue
    return out


def describe(procs: list[psutil.Process]) -> list[str]:
    """``pid: command line`` of each process (for a failure's message)."""
    out = []
    for p in procs:
        try:
            out.append(f"{p.pid}: {' '.join(p.cmdline())[:200]}")
        except psutil.Error:
            out.append(f"{p.pid}: (gone)")
    return out


@dataclass
class Started:
    """A twomass command started in a session of its own, its output going to files."""

    proc: subprocess.Popen
    out: Path
    err: Path
    t0: float

    @property
    def sid(self) -> int:
        return self.proc.pid

    def stdout(self) -> str:
        return self.out.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err.read_text(errors="replace")


def start(argv: list[str], logs: Path, name: str) -> Started:
    """Start ``argv`` in a new session (cwd: the repository), stdout and stderr into ``logs/name.out|.err``."""
    logs.mkdir(parents=True, exist_ok=True)
    out, err = logs / f"{name}.out", logs / f"{name}.err"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen(argv, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL, start_new_session=True, cwd=ROOT)
    return Started(proc, out, err, time.monotonic())


def survivors_after(sid: int, timeout_s: float = SURVIVOR_WAIT_S) -> list[psutil.Process]:
    """Wait until session ``sid`` has no live process, at most ``timeout_s``; the processes still there then."""
    end = time.monotonic() + timeout_s
    left = session(sid)
    while left and time.monotonic() < end:
        time.sleep(0.1)
        left = session(sid)
    return left


def kill_session(sid: int) -> None:
    """SIGKILL whatever is left of session ``sid`` (a failed test leaves nothing behind for the next)."""
    for p in session(sid):
        with contextlib.suppress(psutil.Error):
            p.kill()


def wait_done(s: Started, timeout_s: float) -> int:
    """Wait for a started command to end by itself (at most ``timeout_s``); its exit code."""
    try:
        return s.proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        kill_session(s.sid)
        s.proc.wait()
        raise AssertionError(f"{' '.join(map(str, s.proc.args))} did not end within {timeout_s:g} s:\n{s.stderr()[-2000:]}") from None


def run(*args: object, timeout_s: float = 300) -> subprocess.CompletedProcess:
    """Run a twomass command to its end (cwd: the repository)."""
    return subprocess.run(twomass_argv(*args), capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)


def one_error_line_or_nothing(stderr: str) -> str | None:
    """What is wrong with a command's stderr for an exit 0 or a one-line error: a traceback, or more than one
    ``error:`` line (None if nothing is)."""
    if "Traceback" in stderr:
        return "a traceback on stderr"
    errors = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    if len(errors) > 1:
        return f"{len(errors)} error lines"
    return None


# ---------------------------------------------------------------------------- the archive after a command

def runs(root: Path) -> Any:
    """The archive's index (a DataFrame), read in this process (read only)."""
    from twomass.archive import open_archive

    return open_archive(root).index()


def run_states(root: Path) -> dict[str, tuple[str, str, int]]:
    """``run_id -> (status, sha256 of its MCAP, samples)`` of every indexed run: what must never be lost or changed."""
    df = runs(root)
    return {r.run_id: (r.status, r.sha256, int(r.samples)) for r in df.itertuples(index=False)}


def lost_or_changed(before: dict[str, tuple[str, str, int]], after: dict[str, tuple[str, str, int]]) -> list[str]:
    """The runs of ``before`` that ``after`` lacks or holds otherwise (one line each)."""
    out = []
    for rid, state in before.items():
        if rid not in after:
            out.append(f"{rid} ({state[0]}) is gone")
        elif after[rid] != state:
            out.append(f"{rid} changed from {state} to {after[rid]}")
    return out


def duplicated_plans(root: Path) -> dict[tuple[str, str, str], int]:
    """The (driver, configuration digest, plan key) that have more than one complete run: a plan run twice."""
    df = runs(root)
    df = df[df["status"] == "complete"]
    counts = collections.Counter(zip(df["driver"], df["config_digest"], df["plan_key"], strict=True))
    return {k: n for k, n in counts.items() if n > 1}


def gc_then_verify(root: Path) -> list[str]:
    """``archive gc`` then ``archive verify --deep``: what is wrong (empty if both exit 0, with no traceback, and
    verify finds no problem and -- nothing being alive -- no leftover either)."""
    bad = []
    gc = run("archive", "gc", "--archive", root)
    if gc.returncode != 0 or "Traceback" in gc.stderr:
        bad.append(f"gc exited {gc.returncode}: {gc.stderr.strip()[-1500:]}")
    ver = run("archive", "verify", "--deep", "--json", "--archive", root)
    if ver.returncode != 0 or "Traceback" in ver.stderr:
        bad.append(f"verify --deep exited {ver.returncode}: {ver.stdout.strip()[-3000:]} {ver.stderr.strip()[-1500:]}")
    else:
        rep = json.loads(ver.stdout)
        if rep["problems"] or rep["leftovers"]:
            bad.append(f"verify --deep after gc: problems {rep['problems']}, leftovers {rep['leftovers']}")
    left = temporaries(root)
    if left:
        bad.append(f"temporary files of killed writes that gc left (and verify did not list): {left}")
    return bad


def temporaries(root: Path) -> list[str]:
    """The temporary files of writes under the archive (``.NAME.partial``, ``.NAME.*.tmp``), relative to it."""
    return sorted(str(p.relative_to(root)) for p in root.rglob(".*")
                  if p.is_file() and (p.name.endswith(".partial") or p.name.endswith(".tmp")))
