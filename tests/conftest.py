"""Shared fixtures: the default configuration, designed controllers, a CLI runner."""

from __future__ import annotations

import contextlib
import functools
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
    """Mark ``slow`` every test that uses one of :data:`SLOW_FIXTURES` (the one place that marks them: such a
    test carries no mark of its own; ``test_fixtures`` checks that every name there is a fixture)."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def merge(*tables: dict) -> dict:
    """Configuration overrides merged, later tables winning key by key (tables nested as in the TOML)."""
    out: dict = {}
    for table in tables:
        for key, value in table.items():
            out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def short_protocol(horizon_s: float = 2.0, disturbance_start_s: float = 0.5, disturbance_horizon_s: float | None = None,
                   repetitions: int | None = None, **protocol) -> dict:
    """Overrides for a short protocol (the tests' runs take seconds, not the paper's 21 s): tracking over
    ``horizon_s`` after its start, the disturbance from ``disturbance_start_s`` over ``disturbance_horizon_s``
    (default ``horizon_s``); ``protocol`` adds further ``[protocol]`` keys.  Below a 2 s horizon the set-point
    move takes half of it (it must end inside the run)."""
    tracking: dict = {"horizon_s": horizon_s}
    if horizon_s < 2.0:  # the default 2 s move must end inside the run (issue 21): half the horizon
        tracking["transition_s"] = horizon_s / 2
    p: dict = {"tracking": tracking,
               "disturbance": {"start_s": disturbance_start_s,
                               "horizon_s": horizon_s if disturbance_horizon_s is None else disturbance_horizon_s}, **protocol}
    if repetitions is not None:
        p["repetitions"] = repetitions
    return {"protocol": p}


def make_cfg(*tables: dict):
    """The configuration of the defaults with ``tables`` (overrides, :func:`merge`-d) on top."""
    return load_config(overrides=merge(*tables))


def write_config(path: Path, *tables: dict) -> Path:
    """``tables`` (overrides, :func:`merge`-d) as a TOML file for ``--config``; returns ``path``."""
    from twomass.config import dumps_toml

    Path(path).write_text(dumps_toml(merge(*tables)), encoding="utf-8")
    return Path(path)


def make_context(archive, driver: str = "sim", target: str | None = None, workers: int = 1, **kw):
    """A :class:`~twomass.engine.RunContext` on the archive at ``archive`` (created if missing), or on an Archive."""
    from twomass.archive import Archive, open_archive
    from twomass.drivers import DriverSpec
    from twomass.engine import RunContext

    arch = archive if isinstance(archive, Archive) else open_archive(archive, create=True)
    return RunContext(arch, DriverSpec(driver, target), workers, **kw)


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


# --------------------------------------------------------------------------
# After every test: no archived complete run holds a non-finite or out-of-limits command (issue 14)

_CHECKED_ARCHIVES: set[Path] = set()


def _archive_roots(base: Path) -> list[Path]:
    """The archives under ``base`` (directories holding the marker); an archive's own tree is not searched."""
    from twomass.archive.layout import MARKER

    roots = []
    for d, dirs, files in os.walk(base):
        if MARKER in files:
            roots.append(Path(d))
            dirs[:] = []
    return roots


def _run_u_limits(root: Path, run_id: str, default: tuple[float, float]) -> tuple[float, float]:
    """The ``[rig]`` command limits [V] of the run's ``config.toml`` attachment (``default`` if it has none)."""
    import tomllib

    from twomass.archive import open_archive

    toml = open_archive(root).attachments(run_id).get("config.toml")
    if toml is None:
        return default
    rig = tomllib.loads(toml.decode()).get("rig", {})
    return float(rig.get("u_min_V", default[0])), float(rig.get("u_max_V", default[1]))


def complete_runs_with_bad_u(root: Path, default: tuple[float, float]) -> list[str]:
    """The complete runs of the archive at ``root`` whose ``u_V`` is not finite or leaves their ``[rig]`` limits.

    Reads the index and, per complete run, only the ``u_V`` column; the run's own limits (its
    ``config.toml``) only when the default ones [V] fail.  A damaged archive (a test's doing) is skipped, and so
    is a run without a driver (written straight through ``begin_run`` by a test, its ``u`` not recorded).
    """
    import numpy as np
    import pyarrow.parquet as pq

    from twomass.archive.layout import Layout

    index = Layout(root).index_path
    try:
        t = pq.read_table(index, columns=["run_id", "status", "driver", "samples_file"]).to_pydict()
    except Exception:  # no index yet, or one a test damaged on purpose
        return []
    bad = []
    for run_id, status, driver, rel in zip(t["run_id"], t["status"], t["driver"], t["samples_file"], strict=True):
        if status != "complete" or not rel or not driver:  # no driver: a test's hand-made run of a few columns, not a measurement
            continue
        try:
            u = pq.read_table(root / rel, columns=["u_V"]).column("u_V").to_numpy()
        except Exception:
            continue
        lo, hi = default
        if np.isfinite(u).all() and u.min(initial=lo) >= lo and u.max(initial=hi) <= hi:
            continue
        with contextlib.suppress(Exception):  # no readable config: the default limits stand
            lo, hi = _run_u_limits(root, run_id, default)
        if not (np.isfinite(u).all() and u.min(initial=lo) >= lo and u.max(initial=hi) <= hi):
            bad.append(f"{root}: complete run {run_id} has u outside [{lo:g}, {hi:g}] V or non-finite")
    return bad


@functools.cache
def _default_u_limits() -> tuple[float, float]:
    rig = load_config().rig
    return rig.u_min_V, rig.u_max_V


def _check_archives_under(base: Path) -> list[str]:
    default = _default_u_limits()
    bad = []
    for root in _archive_roots(base):
        if root not in _CHECKED_ARCHIVES:
            _CHECKED_ARCHIVES.add(root)
            bad += complete_runs_with_bad_u(root, default)
    return bad


@pytest.fixture(autouse=True)
def _no_bad_complete_runs(request: pytest.FixtureRequest):
    """After a test that used ``tmp_path``: its archives hold no complete run with a bad ``u`` (see above)."""
    if "tmp_path" not in request.fixturenames:
        yield
        return
    tmp_path = request.getfixturevalue("tmp_path")  # set up here: torn down (and perhaps removed) after this check
    yield
    bad = _check_archives_under(tmp_path)
    assert not bad, "\n".join(bad)


@pytest.fixture(autouse=True, scope="session")
def _no_bad_complete_runs_anywhere(tmp_path_factory: pytest.TempPathFactory):
    """At the end of the session: the same for every archive of the session (module fixtures' too)."""
    yield
    bad = _check_archives_under(tmp_path_factory.getbasetemp())
    assert not bad, "\n".join(bad)


@pytest.fixture(autouse=True, scope="session")
def _figure_store(tmp_path_factory: pytest.TempPathFactory):
    """The session's figure store (``TWOMASS_CACHE_DIR``, inherited by every twomass process the tests start):
    never the user's ``~/.cache``; shared by the session's reports as a user's reports share theirs.  Tests of
    the store itself give themselves an empty one (:func:`empty_store`)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TWOMASS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture()
def empty_store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty figure store for this test; returns its directory (``figures/`` under ``TWOMASS_CACHE_DIR``)."""
    monkeypatch.setenv("TWOMASS_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "figures"


def tree_digest(root: Path, skip: frozenset[str] = frozenset({".lock"})) -> dict[str, str]:
    """sha256 of every file under ``root`` by relative path (file names in ``skip`` left out): what a test
    compares before and after to show that nothing was lost or changed."""
    import hashlib

    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in skip}


def read_only_command(root: Path, args: list[str]) -> list[str] | None:
    """A command line that runs ``args`` with ``root`` mounted read-only (a private mount namespace),
    or with its permission bits cleared when not root; None if neither is possible here."""
    import shlex
    import shutil

    if os.geteuid() != 0:
        for p in [root, *root.rglob("*")]:
            if p.is_dir():
                p.chmod(0o555)
        return args
    if shutil.which("unshare") is None:
        return None
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    if probe.returncode != 0:
        return None
    q = shlex.quote(str(root))
    script = f"mount --bind {q} {q} && mount -o remount,ro,bind {q} && exec {' '.join(map(shlex.quote, args))}"
    return ["unshare", "-rm", "sh", "-c", script]


def run_read_only(root: Path, args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``args`` with ``root`` read-only (:func:`read_only_command`; skips the test where that is not
    possible), then make ``root``'s directories writable again."""
    cmd = read_only_command(root, args)
    if cmd is None:
        pytest.skip("no way to make a directory read-only for this user here")
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    finally:
        for p in [root, *root.rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)
