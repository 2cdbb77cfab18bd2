"""Every process the project starts ends with its parent (issue 21): SIGKILL the command in each phase that has
children, and after 10 s nothing of its session is left -- figure workers, campaign workers, the H-infinity
synthesis child, sweep workers, emulators of the calibration benchmark.

Each command runs in a session of its own, so its descendants are found by their session id even after they
were reparented to init.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from .conftest import ROOT, SMALL_TOML
from .killing import session as _session

pytestmark = pytest.mark.slow  # each starts real processes and waits for them: CI runs them


def _kill_when(cmd: list[str], ready, env: dict | None = None, timeout_s: float = 120.0) -> list[psutil.Process]:
    """Start ``cmd`` in a new session, wait until ``ready(children)`` holds, SIGKILL it; the survivors after 10 s."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, cwd=ROOT,
                            env={**os.environ, **(env or {})})
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            assert proc.poll() is None, f"{cmd} ended (code {proc.returncode}) before the phase was reached"
            kids = [p for p in _session(proc.pid) if p.pid != proc.pid]
            if ready(kids):
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"{cmd}: the phase was not reached in {timeout_s:g} s")
        proc.kill()
        proc.wait(timeout=10)
        end = time.monotonic() + 10.0
        left = _session(proc.pid)
        while left and time.monotonic() < end:
            time.sleep(0.2)
            left = _session(proc.pid)
        return left
    finally:
        for p in _session(proc.pid):  # never leave one behind for the next test
            with contextlib.suppress(psutil.Error):
                p.kill()


def _twomass(*args: str) -> list[str]:
    return [sys.executable, "-m", "twomass", *map(str, args)]


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("life")
    toml = base / "small.toml"
    toml.write_text(SMALL_TOML)
    arch = base / "A"
    res = subprocess.run(_twomass("--config", toml, "campaign", "--archive", arch, "--json"), capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    return toml, arch


def test_figure_workers_end_with_a_killed_report(small, tmp_path):
    toml, arch = small
    left = _kill_when(_twomass("--config", toml, "report", "--archive", arch, "--out", tmp_path / "r"),
                      lambda kids: len(kids) >= 1, env={"TWOMASS_CACHE_DIR": str(tmp_path / "empty-store")})
    assert left == [], left


def test_campaign_workers_end_with_a_killed_campaign(small, tmp_path):
    toml, _ = small
    left = _kill_when(_twomass("--config", toml, "campaign", "--archive", tmp_path / "B"), lambda kids: len(kids) >= 2)
    assert left == [], left


def test_the_hinf_synthesis_child_ends_with_a_killed_design(tmp_path):
    slow = tmp_path / "slow.toml"
    slow.write_text("[design.hinf]\nw1_gain = 1e10\n")  # slycot's gamma iteration takes minutes with weights decades apart
    left = _kill_when(_twomass("--config", slow, "design", "--controller", "hinf", "--out", tmp_path / "d"), lambda kids: len(kids) >= 1)
    assert left == [], left


def test_sweep_workers_end_with_a_killed_sweep(small, tmp_path):
    toml, _ = small
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nname = "life"\ncontrollers = ["fo"]\nprotocols = ["tracking"]\n'
                    "delay_factors = { start = 0.5, stop = 2.0, num = 40 }\ndraws = 40\nseed = 0\n[sweep.verdict]\nwindow_s = 0.4\n")
    left = _kill_when(_twomass("--config", toml, "sweep", spec, "--archive", tmp_path / "C", "--workers", "2"),
                      lambda kids: len(kids) >= 2, timeout_s=180)
    assert left == [], left


def test_the_benchmarks_emulator_ends_with_a_killed_benchmark(tmp_path):
    left = _kill_when(_twomass("bench", "--calibration", "--rig", "D"),
                      lambda kids: any("serve" in " ".join(k.cmdline()) for k in kids if k.is_running()), timeout_s=180)
    assert left == [], left


def test_the_c_target_a_command_started_ends_with_it(tmp_path):
    """The C target started for a benchmark (listening_process, child_env): SIGKILL its parent while it serves, and
    the kernel's SIGTERM ends it (it applies the safe output and exits), also when it was started by a command
    that never stops it."""
    from .test_c_target_harness import build

    target = build()
    script = tmp_path / "parent.py"
    script.write_text("import time\nfrom twomass.drivers.rig.emulator import listening_process\n"
                      f"with listening_process([{str(target)!r}, '--port', '0'], name='the C target') as where:\n"
                      "    print(where, flush=True)\n    time.sleep(600)\n")
    left = _kill_when([sys.executable, str(script)],
                      lambda kids: any(Path(k.exe()).name == target.name for k in kids if k.is_running()), timeout_s=60)
    assert left == [], left
