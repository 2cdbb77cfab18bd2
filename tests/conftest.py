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
