"""Commands at the same time on one archive (issue 21, "Concurrency was not covered this round"): real
processes, started together, on an archive that already holds runs.

* a campaign while ``archive gc`` and ``archive verify`` run again and again;
* a campaign while ``report`` runs again and again (into the campaign's own report directory);
* two sweeps of the same name: one refuses with one line naming the sweep's lock, or both finish with one
  result;
* ``identify all`` and a campaign.

After each: every command exited 0, or with exactly one ``error:`` line (the exit code README documents for
it) and no traceback; ``archive verify --deep`` exits 0 with no leftover; no run that was there is lost or
changed; no plan has two complete runs, and every plan of the campaign has exactly one.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from .conftest import write_config
from .killing import (
    IDENTIFY,
    SHORT,
    SWEEP_POINTS,
    SWEEP_SPEC,
    Started,
    duplicated_plans,
    gc_then_verify,
    kill_session,
    lost_or_changed,
    one_error_line_or_nothing,
    run,
    run_states,
    runs,
    start,
    twomass_argv,
    wait_done,
)

pytestmark = pytest.mark.slow  # real commands side by side, about two minutes on 2 cores: CI runs them

CAMPAIGN_PLANS = 12
"""2 controllers x 2 protocols x 3 delays x 1 repetition."""


@pytest.fixture(scope="module")
def seeded(tmp_path_factory) -> tuple[Path, Path]:
    """A configuration file and an archive that holds runs already (a ``run tracking`` of another seed):
    each test works on a copy."""
    base = tmp_path_factory.mktemp("concurrency")
    cfg = write_config(base / "short.toml", SHORT, IDENTIFY)
    arch = base / "A"
    res = run("--config", cfg, "run", "tracking", "--seed", 500, "--workers", 2, "--archive", arch)
    assert res.returncode == 0, res.stderr
    assert len(runs(arch)) == 6
    return cfg, arch


def _copy(seeded: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path, dict]:
    cfg, arch = seeded
    mine = tmp_path / "A"
    shutil.copytree(arch, mine)
    return cfg, mine, run_states(mine)


def _ended(s: Started, what: str, timeout_s: float = 300) -> tuple[int, str]:
    """Wait for ``s``; its exit code and stderr, which may hold no traceback and at most one ``error:`` line."""
    rc = wait_done(s, timeout_s)
    err = s.stderr()
    problem = one_error_line_or_nothing(err)
    assert problem is None, f"{what}: {problem}:\n{err[-3000:]}"
    return rc, err


def _ok(s: Started, what: str) -> dict:
    """``s`` exited 0 with no error line; its ``--json`` document."""
    rc, err = _ended(s, what)
    assert rc == 0 and "error:" not in err, f"{what} exited {rc}:\n{err[-3000:]}"
    return json.loads(s.stdout())


def _completed(proc_result, what: str) -> None:
    """A command run to its end beside the others exited 0, with nothing on stderr that is an error."""
    problem = one_error_line_or_nothing(proc_result.stderr)
    assert proc_result.returncode == 0 and problem is None and "error:" not in proc_result.stderr, \
        f"{what} exited {proc_result.returncode}: {proc_result.stderr[-3000:]}"


def _archive_sound(arch: Path, before: dict) -> pd.DataFrame:
    """gc + verify --deep clean, nothing lost or changed, no plan twice; the index."""
    assert gc_then_verify(arch) == []
    assert lost_or_changed(before, run_states(arch)) == []
    assert duplicated_plans(arch) == {}
    return runs(arch)


def _campaign_once(df: pd.DataFrame, doc: dict) -> None:
    """Every plan of the campaign has exactly one complete run: the one its ``--json`` names."""
    assert len(doc["runs"]) == CAMPAIGN_PLANS and all(r["status"] == "complete" for r in doc["runs"]), doc["runs"]
    ids = {r["run_id"] for r in doc["runs"]}
    mine = df[df["run_id"].isin(ids)]
    keys = set(mine["plan_key"])
    assert len(keys) == CAMPAIGN_PLANS
    done = df[(df["status"] == "complete") & df["plan_key"].isin(keys) & df["config_digest"].isin(set(mine["config_digest"]))]
    assert sorted(done["run_id"]) == sorted(ids)


def test_campaign_while_gc_and_verify_run_again_and_again(seeded, tmp_path):
    cfg, arch, before = _copy(seeded, tmp_path)
    camp = start(twomass_argv("--config", cfg, "campaign", "--workers", 2, "--archive", arch, "--json"), tmp_path / "logs", "campaign")
    try:
        gcs, verifies = [], []
        while camp.proc.poll() is None:
            gcs.append(run("archive", "gc", "--json", "--archive", arch))
            verifies.append(run("archive", "verify", "--json", "--archive", arch))
        doc = _ok(camp, "the campaign")
    finally:
        kill_session(camp.sid)
    print(f"{len(gcs)} gc and {len(verifies)} verify beside the campaign")
    assert gcs, "the campaign ended before gc could run beside it"
    for i, r in enumerate(gcs):
        _completed(r, f"gc {i} beside the campaign")
    for i, r in enumerate(verifies):  # a run being written or committed is neither a problem nor garbage
        _completed(r, f"verify {i} beside the campaign")
        assert json.loads(r.stdout)["problems"] == [], r.stdout
    removed = [p for r in gcs for p in json.loads(r.stdout)["removed"]]
    assert removed == []  # nobody was killed: nothing is garbage, least of all a file of a run being written
    _campaign_once(_archive_sound(arch, before), doc)


def test_campaign_while_report_runs_again_and_again(seeded, tmp_path):
    cfg, arch, before = _copy(seeded, tmp_path)
    camp = start(twomass_argv("--config", cfg, "campaign", "--workers", 2, "--archive", arch, "--json"), tmp_path / "logs", "campaign")
    try:
        reports = []
        while camp.proc.poll() is None:
            reports.append(run("--config", cfg, "report", "--archive", arch, "--json"))
        doc = _ok(camp, "the campaign")
    finally:
        kill_session(camp.sid)
    print(f"{len(reports)} reports beside the campaign")
    assert reports, "the campaign ended before a report could run beside it"
    for i, r in enumerate(reports):
        _completed(r, f"report {i} beside the campaign")
    df = _archive_sound(arch, before)
    _campaign_once(df, doc)
    metrics = pq.read_table(arch / "index" / "metrics.parquet").to_pandas()
    assert metrics["run_id"].is_unique and set(metrics["run_id"]) <= set(df["run_id"])
    assert set(df.loc[df["status"] == "complete", "run_id"]) <= set(metrics["run_id"])  # the last report evaluated every run
    final = run("--config", cfg, "report", "--archive", arch, "--json")  # and a report after both agrees with the campaign's
    _completed(final, "the report after the campaign")
    assert json.loads(final.stdout)["cells"] == doc["report"]["cells"]


def test_two_sweeps_of_one_name_one_refuses_or_both_finish_alike(seeded, tmp_path):
    cfg, arch, before = _copy(seeded, tmp_path)
    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP_SPEC.format(name="twice"))
    argv = twomass_argv("--config", cfg, "sweep", spec, "--workers", 2, "--batch-points", 8, "--keep-samples", 1, "--archive", arch, "--json")
    both = [start(argv, tmp_path / "logs", f"sweep-{i}") for i in range(2)]
    try:
        ended = [_ended(s, f"sweep {i}") for i, s in enumerate(both)]
    finally:
        for s in both:
            kill_session(s.sid)
    docs = [json.loads(s.stdout()) for s, (rc, _) in zip(both, ended, strict=True) if rc == 0]
    for rc, err in ended:
        if rc != 0:
            assert rc == 2 and "sweep 'twice' is being run by another process" in err and "sweeps/twice/.lock" in err, (rc, err)
    print(f"sweeps ended {[rc for rc, _ in ended]}")
    assert docs, ended  # one at least ran it
    table = pq.read_table(arch / "sweeps" / "twice" / "points.parquet").to_pandas()
    assert len(table) == SWEEP_POINTS and table["key"].is_unique
    for doc in docs:
        assert doc["points"] == SWEEP_POINTS and len(doc["kept"]) == 2
    if len(docs) == 2:  # one after the other: the second found every point and kept run stored
        assert sorted(d["ran"] for d in docs) == [0, SWEEP_POINTS]
        assert docs[0]["kept"] == docs[1]["kept"] and docs[0]["boundaries"] == docs[1]["boundaries"]
    df = _archive_sound(arch, before)
    assert len(df) == len(before) + 2  # the two kept runs, once


def test_identify_all_beside_a_campaign(seeded, tmp_path):
    cfg, arch, before = _copy(seeded, tmp_path)
    logs = tmp_path / "logs"
    ident = start(twomass_argv("--config", cfg, "identify", "all", "--archive", arch, "--out", tmp_path / "identified.toml", "--json"),
                  logs, "identify")
    time.sleep(0.5)
    camp = start(twomass_argv("--config", cfg, "campaign", "--workers", 2, "--archive", arch, "--json"), logs, "campaign")
    try:
        idoc = _ok(ident, "identify all")
        cdoc = _ok(camp, "the campaign")
    finally:
        kill_session(ident.sid)
        kill_session(camp.sid)
    df = _archive_sound(arch, before)
    _campaign_once(df, cdoc)
    mine = df[df["run_id"].isin(set(idoc["runs"]))]
    assert len(mine) == len(idoc["runs"]) == 13 and (mine["status"] == "complete").all() and mine["plan_key"].is_unique
    assert len(df) == len(before) + CAMPAIGN_PLANS + 13
    assert (tmp_path / "identified.toml").is_file()
