"""Signals and process hygiene (issue 14, items 3, 4 and 10): real processes, no mocks.

- SIGTERM is handled like Ctrl-C: the running plan is stopped safely (the rig
  target too) and archived as ``aborted``; the command exits 143.
- A terminated campaign forwards SIGTERM to its pool workers; a killed one
  (SIGKILL) takes them along (``PR_SET_PDEATHSIG``): no worker outlives it.
- ``--workers`` is capped at the plans and the cores.
- Exit codes: 0 ok, 1 some runs did not complete, 2 bad input, 130 interrupted, 143 terminated.

Every wait is bounded.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil
import pytest

from twomass.archive import open_archive
from twomass.config import load_config
from twomass.drivers.rig import start_emulator
from twomass.engine import pool_size

from .conftest import ROOT, SMALL_TOML, assert_one_line_error

TERMINATED = 143


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e.pop("TWOMASS_DEBUG", None)
    return e


@contextmanager
def _twomass(tmp_path: Path, *args: str | Path) -> Iterator[subprocess.Popen]:
    """``python -m twomass ARGS`` as a process (output into files: no pipe to fill); killed if the test leaves it running."""
    out = (tmp_path / "stdout").open("w")
    err = (tmp_path / "stderr").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "twomass", *map(str, args)], stdout=out, stderr=err, env=_env(), cwd=ROOT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            for child in _children(proc.pid):
                child.kill()
            proc.kill()
        proc.wait(timeout=30)
        out.close()
        err.close()


def _stderr(tmp_path: Path) -> str:
    return (tmp_path / "stderr").read_text()


def _children(pid: int) -> list[psutil.Process]:
    """The twomass worker processes under ``pid`` (not multiprocessing's resource tracker)."""
    try:
        kids = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []
    out = []
    for k in kids:
        try:
            if "resource_tracker" not in " ".join(k.cmdline()):
                out.append(k)
        except psutil.NoSuchProcess:
            pass
    return out


def _wait(cond: Callable[[], bool], timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert proc is None or proc.poll() is None, f"the process ended before {what}"
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def _partials(root: Path) -> list[Path]:
    return sorted(root.rglob("*.partial"))


def _started(root: Path, n: int, proc: subprocess.Popen, settle_s: float) -> None:
    """Wait until ``n`` runs are open (their ``.partial`` files), then ``settle_s`` more for samples to flow.

    The writer keeps a run's samples in memory until it ends, so the partial
    file's size tells nothing; the plan's load (kernel compilation) is short.
    """
    _wait(lambda: len(_partials(root)) >= n, 90, f"{n} runs to start", proc)
    time.sleep(settle_s)
    assert proc.poll() is None, "the process ended before it was signalled"


def _verify(root: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "twomass", "archive", "verify", "--archive", str(root)], capture_output=True,
                       text=True, timeout=120, env=_env(), cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def _all_indexed(root: Path) -> None:
    """No partial run left, and every run file in ``runs/`` has its index row."""
    assert _partials(root) == []
    runs = open_archive(root).runs()
    files = {p.name.removesuffix(".mcap") for p in (root / "runs").glob("*.mcap")}
    assert files == set(runs["run_id"]), (files, list(runs["run_id"]))


def test_pool_size_is_capped_at_the_plans_and_the_cores():
    cores = os.cpu_count() or 1
    assert pool_size(60, 2) == min(2, cores)
    assert pool_size(60, 1000) == cores
    assert pool_size(1, 10) == 1
    assert pool_size(4, 0) == 1


@pytest.mark.slow
def test_sigterm_archives_the_run_as_aborted_with_its_samples(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text("[protocol.tracking]\nhorizon_s = 6.0\n")
    arch = tmp_path / "A"
    with _twomass(tmp_path, "--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                  "--realtime", "--archive", arch) as proc:
        _started(arch, 1, proc, 2.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == TERMINATED, _stderr(tmp_path)
    err = _stderr(tmp_path)
    assert [ln for ln in err.splitlines() if ln.startswith("error")] == ["error: terminated (SIGTERM)"], err
    assert "Traceback" not in err
    runs = open_archive(arch).runs()
    assert list(runs["status"]) == ["aborted"] and "SIGTERM" in runs["reason"].iloc[0]
    assert 0 < runs["samples"].iloc[0] < 6.0 / load_config().rig.Ts_s  # partial: a complete run has (start_s + 6 s) / Ts
    samples = open_archive(arch).samples(runs["run_id"].iloc[0], columns=["t_s"])
    assert len(samples) == runs["samples"].iloc[0]
    _all_indexed(arch)
    _verify(arch)


@pytest.mark.slow
def test_sigterm_stops_the_rig_target_at_once(tmp_path):
    short = load_config(overrides={"protocol": {"tracking": {"horizon_s": 2.0}}, "link": {"reply_timeout_s": 0.5}})
    toml = tmp_path / "long.toml"
    toml.write_text("[protocol.tracking]\nhorizon_s = 30.0\n[link]\nreply_timeout_s = 0.5\n")
    arch = tmp_path / "A"
    with start_emulator(short, realtime=True) as emu:
        with _twomass(tmp_path, "--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                      "--driver", "rig", "--target", emu.target, "--archive", arch) as proc:
            _wait(lambda: emu.emulator.live.get("k", 0) >= 2000, 60, "the target run to start", proc)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == TERMINATED, _stderr(tmp_path)
        assert emu.wait_idle()
        rec = emu.runs[-1]
        assert rec.cause == "host_abort" and rec.safe_output
        assert rec.reason == "aborted by the host: host terminated (SIGTERM)"  # not "interrupted (Ctrl-C)"
        assert rec.n_samples < 150_000
    assert "Traceback" not in _stderr(tmp_path)
    runs = open_archive(arch).runs()
    assert list(runs["status"]) == ["aborted"] and "SIGTERM" in runs["reason"].iloc[0]
    assert 0 < runs["samples"].iloc[0] < 150_000
    _all_indexed(arch)


def test_aborted_target_run_exits_1_and_bad_input_exits_2(tmp_path, cli):
    short = load_config(overrides={"protocol": {"tracking": {"horizon_s": 2.0}}, "link": {"reply_timeout_s": 0.5}})
    with start_emulator(short, faults=["drop-after=2000"]) as emu:
        code, _out, err = cli("run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--driver", "rig",
                              "--target", emu.target, "--archive", tmp_path / "a")
    assert code == 1, err
    assert [ln for ln in err.splitlines() if ln.startswith("error")] == [
        next(ln for ln in err.splitlines() if "did not complete" in ln)], err
    assert list(open_archive(tmp_path / "a").runs()["status"]) == ["aborted"]
    code, _out, err = cli("run", "tracking", "--workers", "0", "--archive", tmp_path / "a")
    assert code == 2
    assert_one_line_error(err)


def _campaign(tmp_path: Path) -> tuple[Path, Path]:
    toml = tmp_path / "small.toml"
    toml.write_text(SMALL_TOML)
    return toml, tmp_path / "A"


@contextmanager
def _campaign_with_two_workers(tmp_path: Path) -> Iterator[tuple[subprocess.Popen, list, Path]]:
    """A paced campaign on 2 workers, both running a plan: yields (process, its workers, archive)."""
    toml, arch = _campaign(tmp_path)
    with _twomass(tmp_path, "--config", toml, "campaign", "--workers", "2", "--realtime", "--archive", arch) as proc:
        _started(arch, 2, proc, 1.5)
        workers = _children(proc.pid)
        assert len(workers) == 2, workers
        yield proc, workers, arch


@pytest.mark.slow
def test_sigterm_ends_the_campaign_and_its_workers(tmp_path):
    with _campaign_with_two_workers(tmp_path) as (proc, workers, arch):
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == TERMINATED, _stderr(tmp_path)
        _gone, alive = psutil.wait_procs(workers, timeout=5)
        assert alive == [], alive
    err = _stderr(tmp_path)
    assert "Traceback" not in err and "error: terminated (SIGTERM)" in err, err
    runs = open_archive(arch).runs()
    aborted = runs[runs["status"] == "aborted"]
    # the runs in flight (two, unless a worker was between runs) are aborted, named SIGTERM
    assert 1 <= len(aborted) <= 2 and all("SIGTERM" in r for r in aborted["reason"]), runs
    assert set(runs["status"]) <= {"aborted", "complete"}
    _all_indexed(arch)
    _verify(arch)


@pytest.mark.slow
def test_sigkill_of_the_campaign_takes_its_workers_along(tmp_path):
    with _campaign_with_two_workers(tmp_path) as (proc, workers, arch):
        proc.kill()
        proc.wait(timeout=10)
        _gone, alive = psutil.wait_procs(workers, timeout=5)
        assert alive == [], alive
    # the workers archived their in-flight runs (SIGTERM from the kernel); gc and verify are clean
    runs = open_archive(arch).runs()
    aborted = runs[runs["status"] == "aborted"]
    assert 1 <= len(aborted) <= 2 and all("SIGTERM" in r for r in aborted["reason"]), runs
    r = subprocess.run([sys.executable, "-m", "twomass", "archive", "gc", "--archive", str(arch)], capture_output=True,
                       text=True, timeout=120, env=_env(), cwd=ROOT)
    assert r.returncode == 0, r.stderr
    _all_indexed(arch)
    _verify(arch)


@pytest.mark.slow
def test_workers_60_for_2_plans_starts_at_most_2(tmp_path):
    toml, arch = _campaign(tmp_path)
    cap = min(2, os.cpu_count() or 1)
    most = 0
    with _twomass(tmp_path, "--config", toml, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "2",
                  "--seed", "1", "--workers", "60", "--realtime", "--archive", arch) as proc:
        end = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < end:
            most = max(most, len(_children(proc.pid)))
            time.sleep(0.05)
        assert proc.wait(timeout=30) == 0, _stderr(tmp_path)
    assert 1 <= most <= cap if cap > 1 else most <= 1
    runs = open_archive(arch).runs()
    assert len(runs) == 2 and set(runs["status"]) == {"complete"}
