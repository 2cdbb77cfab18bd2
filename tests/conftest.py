"""Shared fixtures: the default configuration, designed controllers, a CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from twomass.config import load_config
from twomass.design import build_controller

ROOT = Path(__file__).resolve().parents[1]

# A short protocol (one repetition, 3-4 s runs) for tests that run through the CLI.
SMALL_TOML = """
[protocol]
repetitions = 1
[protocol.tracking]
horizon_s = 3.0
[protocol.disturbance]
start_s = 1.0
horizon_s = 3.0
"""

# Module fixtures that run campaigns or identification chains (10-25 s each on 2 cores): every
# test that uses one is slow, whatever it does itself, so the default run stays under 90 s.
# CI runs them all (-m "slow or not slow").
SLOW_FIXTURES = frozenset({
    "archives",          # test_report_compare: two small campaign archives
    "report",            # test_report_compare: the report over them
    "campaign_archive",  # test_report: a small campaign
    "runs",              # test_cli_conventions: runs through the CLI
    "exported",          # test_cli_conventions: exports of those runs
    "designed",          # test_cli_conventions: design through the CLI
    "calibrated",        # test_calibration: identify all on an emulated rig
    "chain",             # test_identify: the ku -> eigen -> gain chain
    "ku_cli",            # test_identify: identify ku through the CLI
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test that uses one of :data:`SLOW_FIXTURES`."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def cfg():
    return load_config()


@pytest.fixture(scope="session")
def ctrls(cfg):
    return {n: build_controller(cfg, n) for n in ("fo", "hinf")}


@pytest.fixture()
def cli(capsys):
    """Run the CLI in-process: returns (exit code, stdout, stderr)."""
    from twomass.cli.main import main

    def run(*args: str):
        code = main([str(a) for a in args])
        out = capsys.readouterr()
        return code, out.out, out.err

    return run


def run_twomass(*args: str, env: dict | None = None, timeout: float = 600, cwd: str | Path | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m twomass`` as a real process."""
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "twomass", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=e, cwd=cwd)


def assert_one_line_error(stderr: str) -> None:
    lines = stderr.splitlines()  # blank lines count: an error is exactly one line
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
