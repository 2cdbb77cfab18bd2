"""Issue 14: nothing lost beside gc or a second campaign, verify without blind spots, clean errors.

1. ``gc`` beside a committing writer never removes a file of a run that may still commit;
2. campaigns started on one archive at the same time split its plans (plan claims);
7. ``verify`` finds a damaged ``run_id`` column, a damaged index footer, duplicated index rows,
   every index field that differs from the MCAP's metadata, and a deleted index row;
8. ``gc`` on a read-only archive, a samples file missing a column: one-line errors;
10. an archive inside another archive's files, ``identify --out`` into an archive's ``index/``: refused.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from datetime import timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from twomass.archive import INDEX_SCHEMA, open_archive
from twomass.archive.integrity import INDEX_METADATA_FIELDS
from twomass.errors import ArchiveError

from .conftest import assert_one_line_error, make_context, run_read_only, run_twomass, tree_digest

DIGEST = "0123456789abcdef"


def _meta(controller: str, rep: int) -> dict:
    """Run metadata as the engine records it (the fields verify compares with the index)."""
    return {"protocol": "tracking", "controller": controller, "delay_factor": 1.0, "tau_s": 0.384, "repetition": rep, "seed": rep,
            "driver": "sim", "Ts_s": 2e-4, "eval_start_s": 0.01, "eval_stop_s": 0.05, "plan_key": f"tracking/{controller}/1/{rep}/{rep}",
            "config_digest": DIGEST}


def _samples(n: int = 300) -> dict:
    ks = np.arange(n)
    return {"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0 + 0.005, "y_m": 0.005 + ks * 1e-8, "u_V": ks * 0.0 + 4.3, "u_ff_V": ks * 0.0,
            "d_V": ks * 0.0, "x1_m": ks * 0.0 + 0.005}


def _commit(a, controller: str = "fo", rep: int = 1) -> dict:
    with a.begin_run(_meta(controller, rep)) as w:
        w.append(_samples())
    assert w.finished is not None
    return w.finished


@pytest.fixture(scope="module")
def small_archive(tmp_path_factory):
    """Two complete runs, written without simulating; tests work on copies."""
    root = tmp_path_factory.mktemp("small") / "A"
    a = open_archive(root, create=True)
    _commit(a, "fo", 1)
    _commit(a, "hinf", 1)
    assert a.verify(deep=True).ok
    return root


@pytest.fixture()
def A(small_archive, tmp_path):
    root = tmp_path / "A"
    shutil.copytree(small_archive, root)
    return root


def _write_index(root: Path, table: pa.Table) -> None:
    """Rewrite the run index as the archive writes it (zstd, page checksums): only its content changes."""
    pq.write_table(table, root / "index" / "runs.parquet", compression="zstd", write_page_checksum=True)


# ---------------------------------------------------------------------------- 1. gc beside a committing writer
_COMMITTER = textwrap.dedent("""
    import sys, numpy as np
    from twomass.archive import open_archive
    a = open_archive(sys.argv[1], create=True)
    ks = np.arange(200)
    for i in range(int(sys.argv[2])):
        with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": i + 1}) as w:
            w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 1e-6, "u_V": ks * 0.0 + 4.0, "u_ff_V": ks * 0.0,
                      "d_V": ks * 0.0})
""")
_GC_LOOP = textwrap.dedent("""
    import os, sys
    from twomass.archive import open_archive
    n = 0
    while not os.path.exists(sys.argv[2]):
        open_archive(sys.argv[1]).gc()
        n += 1
    print(n)
""")


@pytest.mark.slow  # 2 s of real processes on 2 cores: CI runs it
def test_gc_in_a_loop_beside_a_committing_writer_removes_nothing_of_its_runs(tmp_path):
    """Before the fix gc removed a committing run's samples in about one commit in 25."""
    root = tmp_path / "a"
    open_archive(root, create=True)
    stop = tmp_path / "stop"
    n = 60
    gc = subprocess.Popen([sys.executable, "-c", _GC_LOOP, str(root), str(stop)], stdout=subprocess.PIPE, text=True)
    try:
        writer = subprocess.run([sys.executable, "-c", _COMMITTER, str(root), str(n)], capture_output=True, text=True, timeout=300)
    finally:
        stop.touch()
        loops = gc.communicate(timeout=120)[0]
    assert writer.returncode == 0, writer.stderr
    assert gc.returncode == 0 and int(loops) > n  # gc really ran beside the commits
    a = open_archive(root)
    df = a.index()
    assert len(df) == n and set(df["status"]) == {"complete"}
    assert all((root / f).is_file() for f in df["samples_file"]) and all((root / f).is_file() for f in df["mcap"])
    rep = a.verify(deep=True)
    assert rep.ok and rep.leftovers == [], rep


def test_gc_works_under_the_archive_lock(A):
    """gc waits for a commit under way (the index row and the MCAP's rename are made under the lock)."""
    import fcntl
    import threading

    a = open_archive(A)
    w = a.begin_run(_meta("fo", 7))
    w.append(_samples())
    fd = os.open(A / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    done: list[list[str]] = []
    t = threading.Thread(target=lambda: done.append(open_archive(A).gc()))
    t.start()
    t.join(0.5)
    assert t.is_alive() and not done  # waiting for the lock
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    t.join(30)
    assert done == [[]]  # the live writer's files are kept
    w.finish("complete")
    assert open_archive(A).verify(deep=True).ok


# ---------------------------------------------------------------------------- 2. concurrent campaigns, plan claims
CAMPAIGN_TOML = """
[protocol]
delay_factors = [1.0]
repetitions = 2
[protocol.tracking]
horizon_s = 1.0
transition_s = 0.5
[protocol.disturbance]
start_s = 0.5
horizon_s = 1.0
"""


@pytest.mark.slow  # two small campaigns with their reports on 2 cores: 10-45 s
def test_two_concurrent_campaigns_run_every_plan_once(tmp_path):
    """Two ``twomass campaign --archive SAME`` at once: 8 plans, 8 complete runs (not 16).

    The archive exists already, so that this is about the runs (two creators of a new
    archive: :func:`test_concurrent_creators_of_one_archive_all_succeed`)."""
    cfg = tmp_path / "small.toml"
    cfg.write_text(CAMPAIGN_TOML)
    root = tmp_path / "A"
    open_archive(root, create=True)
    e = dict(os.environ)
    procs = [subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(cfg), "campaign", "--archive", str(root),
                               "--out", str(tmp_path / f"report{i}"), "--workers", "1"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e) for i in (1, 2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-2000:] + err[-2000:]
    a = open_archive(root)
    df = a.index()
    counts = df["plan_key"].value_counts()
    assert len(counts) == 8 and set(counts) == {1}, counts.to_dict()
    assert len(df) == 8 and set(df["status"]) == {"complete"}
    rep = a.verify(deep=True)
    assert rep.ok and rep.leftovers == [], rep  # no claim left behind


_HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from twomass.archive.claims import PlanClaims
    root, key, digest, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    with PlanClaims(Path(root), digest, "sim").hold(key, wait=False) as mine:
        print("held" if mine else "busy", flush=True)
        time.sleep(seconds)
""")


def _hold(root: Path, key: str, digest: str = DIGEST, seconds: float = 600) -> subprocess.Popen:
    """A process that claims a plan and holds the claim for ``seconds``; returns once it holds it."""
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(root), key, digest, str(seconds)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    return holder


@pytest.mark.slow  # 3 s of real processes on 2 cores: CI runs it
def test_a_resuming_pool_leaves_a_claimed_plan_for_last_and_runs_it_once_free(tmp_path):
    """``run_plans(resume=True, workers=2)``: the plan another process holds waits; when that process lets
    go without a complete run, this one runs it; every plan ends with one complete run."""
    import time

    from twomass.config import load_config
    from twomass.design import build_controller
    from twomass.engine import RunSummary, run_plans
    from twomass.experiments import tracking_plan

    cfg = load_config(overrides={"protocol": {"tracking": {"horizon_s": 0.5, "transition_s": 0.25}}})
    ctrl = build_controller(cfg, "fo")
    plans = [tracking_plan(cfg, ctrl, 1.0, rep, rep) for rep in (1, 2, 3)]
    a = open_archive(tmp_path / "a", create=True)
    holder = _hold(a.root, plans[0].key, cfg.digest(), seconds=3)
    t0 = time.monotonic()
    try:
        order: list[str] = []
        results = run_plans(plans, cfg, make_context(a, workers=2), resume=True, on_result=lambda r: order.append(getattr(r, "run_id", "")))
    finally:
        holder.wait(timeout=60)
    assert time.monotonic() - t0 >= 2.5  # it waited for the claim
    assert all(isinstance(r, RunSummary) and r.status == "complete" and not r.skipped for r in results), results
    df = a.index()
    assert sorted(df["plan_key"]) == sorted(p.key for p in plans)
    assert order[-1] == df[df["plan_key"] == plans[0].key]["run_id"].iloc[0]  # the claimed plan came last
    rep = a.verify()
    assert rep.ok and rep.leftovers == [], rep


def test_a_dead_claimants_claim_is_released_and_gc_removes_what_it_left(A):
    from twomass.archive.claims import PlanClaims

    key = "tracking/fo/1/1/1"
    claims = PlanClaims(A, DIGEST, "sim")
    holder = _hold(A, key)
    try:
        with claims.hold(key, wait=False) as mine:
            assert not mine  # a live claimant holds it
        with claims.hold("tracking/fo/1/2/2", wait=False) as other:
            assert other  # other plans are free
        rep = open_archive(A).verify()
        assert rep.ok and [x["problem"] for x in rep.leftovers] == ["plan claimed by a running campaign"], rep
        assert open_archive(A).gc() == []  # a live claim stays
        assert claims.path(key).exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    rep = open_archive(A).verify()  # its file stays, stale
    assert rep.ok and rep.leftovers == [{"file": f".claims/{claims.path(key).name}", "problem": "stale plan claim (its campaign is gone)",
                                               "removable": True}]
    with claims.hold(key, wait=True) as mine:  # free at once: the kernel let go with the process
        assert mine
    assert not claims.path(key).exists()  # a claimant removes its claim when done
    holder = _hold(A, key)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert open_archive(A).gc() == [f".claims/{claims.path(key).name}"]
    rep = open_archive(A).verify()
    assert rep.ok and rep.leftovers == []


def test_claims_cannot_be_an_output(A):
    from twomass.errors import InputError

    with pytest.raises(InputError, match="plan claims"):
        open_archive(A).check_output_path(A / ".claims" / "x.csv")


_CREATOR = textwrap.dedent("""
    import os, sys, time
    from twomass.archive import open_archive
    while not os.path.exists(sys.argv[2]):
        time.sleep(0.001)
    open_archive(sys.argv[1], create=True)
""")


@pytest.mark.slow  # 3 s of real processes on 2 cores: CI runs it
def test_concurrent_creators_of_one_archive_all_succeed(tmp_path):
    """Two campaigns on a new archive both create it: they used to race on the marker's temporary file."""
    for trial in range(3):
        root, go = tmp_path / f"a{trial}", tmp_path / f"go{trial}"
        procs = [subprocess.Popen([sys.executable, "-c", _CREATOR, str(root), str(go)], stderr=subprocess.PIPE, text=True) for _ in range(4)]
        go.touch()
        for p in procs:
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
        assert open_archive(root).verify().ok


# ---------------------------------------------------------------------------- 7. verify's blind spots
def _chunk_span(path: Path, column: str) -> tuple[int, int]:
    """Where a column's pages lie in a parquet file: (start, length)."""
    md = pq.ParquetFile(path).metadata
    c = md.row_group(0).column(md.schema.to_arrow_schema().get_field_index(column))
    start = c.dictionary_page_offset if c.has_dictionary_page else c.data_page_offset
    return start, c.total_compressed_size


def test_a_flipped_byte_in_the_samples_run_id_column_is_found(A):
    a = open_archive(A)
    row = a.index().iloc[0]
    path = A / row["samples_file"]
    start, size = _chunk_span(path, "run_id")
    data = bytearray(path.read_bytes())
    data[start + size - 3] ^= 0x01
    path.write_bytes(bytes(data))
    rep = a.verify()
    assert not rep.ok and [p["run_id"] for p in rep.problems] == [row["run_id"]], rep
    assert "samples" in rep.problems[0]["problem"]


def test_a_samples_file_naming_another_run_is_found(A):
    """Without page checksums (an old file) a changed run id still reads: its value is compared."""
    a = open_archive(A)
    rows = a.index()
    path = A / rows.iloc[0]["samples_file"]
    t = pq.ParquetFile(path).read()
    other = pa.DictionaryArray.from_arrays(pa.array(np.zeros(t.num_rows, dtype=np.int32)), pa.array([rows.iloc[1]["run_id"]]))
    pq.write_table(t.set_column(0, "run_id", other), path, compression="zstd", write_page_checksum=False)
    rep = a.verify()
    assert not rep.ok and "run_id column names" in rep.problems[0]["problem"], rep


@pytest.mark.slow  # 2 s on 2 cores: CI runs it
def test_a_corrupted_index_footer_is_found(A):
    """A bit flipped anywhere in the index's footer (which has no checksum) is found; only the writer's
    name (``created_by``, which no reader uses) cannot be judged."""
    path = A / "index" / "runs.parquet"
    orig = path.read_bytes()
    n = struct.unpack("<I", orig[-8:-4])[0]
    start = len(orig) - 8 - n
    writer = pq.ParquetFile(path).metadata.created_by.encode()
    skip = range(orig.rindex(writer), orig.rindex(writer) + len(writer))
    positions = [p for p in range(start, len(orig), max(1, n // 150)) if p not in skip] + [len(orig) - 6, len(orig) - 2]
    missed = []
    for pos in positions:
        data = bytearray(orig)
        data[pos] ^= 0x04
        path.write_bytes(bytes(data))
        rep = open_archive(A).verify()
        if rep.ok:
            missed.append(pos - start)
    path.write_bytes(orig)
    assert missed == [], f"footer offsets {missed} of {n} went unnoticed"
    assert open_archive(A).verify().ok


def test_a_duplicated_index_row_is_reported(A):
    t = pq.ParquetFile(A / "index" / "runs.parquet").read()
    _write_index(A, pa.concat_tables([t, t.slice(1, 1)]))
    rep = open_archive(A).verify()
    rid = t.column("run_id")[1].as_py()
    assert not rep.ok and {"file": "index/runs.parquet", "problem": f"run {rid} has 2 index rows (duplicated)"} in rep.problems, rep


def _edited(value, typ: pa.DataType):
    if pa.types.is_floating(typ):
        return value + 0.5
    if pa.types.is_integer(typ):
        return value + 1
    if pa.types.is_timestamp(typ):
        return value + timedelta(seconds=1)
    return value + "x"


@pytest.mark.parametrize("field", INDEX_SCHEMA.names)
def test_every_index_field_edited_is_found(A, field):
    """Every index field is checked: against the MCAP's metadata where it holds the field, else against the files."""
    t = pq.ParquetFile(A / "index" / "runs.parquet").read()
    typ = INDEX_SCHEMA.field(field).type
    values = t.column(field).to_pylist()
    values[0] = _edited(values[0], typ)
    _write_index(A, t.set_column(t.schema.get_field_index(field), field, pa.array(values, type=typ)))
    rep = open_archive(A).verify()
    assert not rep.ok, rep
    if field in INDEX_METADATA_FIELDS and field != "samples":  # samples: the message count disagrees first
        assert f"{field} is" in rep.problems[0]["problem"], rep.problems


def test_the_fields_the_issue_names_are_compared_with_the_metadata():
    assert {"plan_key", "config_digest", "tau_s", "eval_start_s", "eval_stop_s", "Ts_s", "reason", "samples"} <= set(INDEX_METADATA_FIELDS)


def test_a_deleted_index_row_is_a_problem_and_gc_keeps_the_run(A):
    """A complete MCAP at its final name without an index row only arises from a lost row (a writer commits
    its row before the rename): verify reports it, gc keeps it."""
    t = pq.ParquetFile(A / "index" / "runs.parquet").read()
    rid = t.column("run_id")[1].as_py()
    _write_index(A, t.slice(0, 1))
    rep = open_archive(A).verify()
    assert not rep.ok and [p["file"] for p in rep.problems] == [f"runs/{rid}.mcap"], rep
    assert "without an index row" in rep.problems[0]["problem"]
    before = tree_digest(A)
    assert open_archive(A).gc() == []
    assert tree_digest(A) == before


def test_the_untouched_archives_still_verify(A):
    assert open_archive(A).verify(deep=True).ok
    fmt1 = Path(__file__).parent / "data" / "archive-format1"
    rep = open_archive(fmt1).verify(deep=True)
    assert rep.ok and rep.leftovers == [], rep


# ---------------------------------------------------------------------------- 8. one-line errors
def test_a_samples_file_missing_a_column_is_a_finding_and_a_clean_error(A):
    a = open_archive(A)
    rid = a.index().iloc[0]["run_id"]
    path = A / a.row(rid)["samples_file"]
    pq.write_table(pq.ParquetFile(path).read().drop_columns(["x1_m"]), path, compression="zstd", write_page_checksum=True)
    for deep in (False, True):
        rep = a.verify(deep=deep)
        assert not rep.ok and rep.problems == [{"run_id": rid, "problem": rep.problems[0]["problem"]}], rep
        assert "x1_m missing" in rep.problems[0]["problem"]
    with pytest.raises(ArchiveError, match="x1_m"):
        a.samples(rid)
    with pytest.raises(ArchiveError, match="x1_m"):
        a.samples(rid, columns=["k", "x1_m"])
    assert len(a.samples(rid, columns=["k", "y_m"])) == 300  # the columns it has still read
    res = run_twomass("archive", "verify", "--deep", "--archive", A)
    assert res.returncode == 1 and "x1_m missing" in res.stdout and res.stderr == "", res.stdout + res.stderr


def test_gc_on_a_read_only_archive_is_a_one_line_error(A):
    w = open_archive(A).begin_run(_meta("fo", 5))
    w.append(_samples())
    w._file.close()  # the writer dies: a leftover for gc
    before = tree_digest(A)
    res = run_read_only(A, [sys.executable, "-m", "twomass", "archive", "gc", "--archive", str(A)], timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert_one_line_error(res.stderr)
    assert "read-only" in res.stderr or "Permission denied" in res.stderr
    assert tree_digest(A) == before


# ---------------------------------------------------------------------------- 10. misplaced archives and outputs
@pytest.mark.parametrize("where", ["runs", "samples", "index", "samples/protocol=tracking", ".claims"])
def test_an_archive_inside_another_archives_files_is_refused(A, where):
    before = tree_digest(A)
    with pytest.raises(ArchiveError, match="inside the"):
        open_archive(A / where / "B", create=True)
    assert tree_digest(A) == before and not (A / where / "B").exists()


def test_cli_refuses_an_archive_inside_another_archives_files(A):
    before = tree_digest(A)
    for args in (["archive", "list"], ["archive", "verify"], ["archive", "gc"]):
        res = run_twomass(*args, "--archive", A / "index" / "B")
        assert res.returncode == 2, res.stdout + res.stderr
        assert_one_line_error(res.stderr)
        assert "inside the index tables (index/)" in res.stderr, res.stderr
    assert tree_digest(A) == before


@pytest.mark.parametrize("stage", [*(pytest.param(s, marks=pytest.mark.slow) for s in ("ku", "eigen", "gain")), "all"])  # 1.3 s each: CI runs all
def test_identify_out_into_an_archives_index_is_refused(A, stage):
    before = tree_digest(A)
    res = run_twomass("identify", stage, "--archive", A, "--out", A / "index" / "identified.toml")
    assert res.returncode == 2, res.stdout + res.stderr
    assert_one_line_error(res.stderr)
    assert "refusing to write" in res.stderr and "index tables" in res.stderr
    assert tree_digest(A) == before  # nothing written, nothing run


def test_plots_into_another_archives_runs_are_refused(A, tmp_path):
    from twomass.errors import InputError
    from twomass.outputs import ensure_out_dir, ensure_out_file

    with pytest.raises(InputError, match="run files"):
        ensure_out_dir(A / "runs" / "plots", "--plots")
    with pytest.raises(InputError, match="marker file"):
        ensure_out_file(A / "twomass-archive.json")
    assert ensure_out_dir(tmp_path / "plots") == tmp_path / "plots"
    assert ensure_out_file(A / "beside.toml") == A / "beside.toml"  # beside the managed files is fine


# ---------------------------------------------------------------------------- verify's gc hint is what gc does
def test_verify_says_gc_removes_a_leftover_only_when_gc_does(A, cli):
    """Each leftover line of ``archive verify`` says whether gc removes it or keeps it, and gc then removes
    exactly the ones said to go: a killed write and a stale claim go; a live writer's file, a live campaign's
    claim and the samples of a complete run that lost its index row stay."""
    from twomass.archive.claims import PlanClaims

    a = open_archive(A)
    t = pq.ParquetFile(A / "index" / "runs.parquet").read()
    lost = t.column("run_id")[1].as_py()
    lost_samples = t.column("samples_file")[1].as_py()
    _write_index(A, t.slice(0, 1))  # a complete run without its index row: its MCAP a problem, its samples kept
    dead = a.begin_run(_meta("fo", 5))
    dead.append(_samples())
    dead._file.close()  # its writer died: a leftover of a killed write
    live = a.begin_run(_meta("fo", 6))  # a writer still at work (in this process: its lock is held)
    live.append(_samples())
    claims = PlanClaims(A, DIGEST, "sim")
    stale = claims.path("tracking/fo/1/7/7")
    stale.parent.mkdir(exist_ok=True)
    stale.write_text("{}\n")  # no process holds it
    try:
        with claims.hold("tracking/fo/1/8/8", wait=False) as mine:
            assert mine
            held = claims.path("tracking/fo/1/8/8")
            code, out, err = cli("archive", "verify", "--archive", A)
            assert code == 1 and err == "", out + err  # the lost row is a problem
            hints = {}
            for line in out.splitlines():
                if line.startswith("  leftover "):
                    f, _, rest = line.removeprefix("  leftover ").partition(": ")
                    assert rest.endswith((" (twomass archive gc removes it)", " (twomass archive gc keeps it)")), line
                    assert "(gc keeps it)" not in rest, line  # said once
                    hints[f] = rest.endswith("removes it)")
            code, doc, _ = cli("archive", "verify", "--json", "--archive", A)
            assert {x["file"]: x["removable"] for x in json.loads(doc)["leftovers"]} == hints

            def rel(p: Path) -> str:
                return str(p.relative_to(A))

            dead_files = {rel(p) for p in a.run_files()[dead.run_id].values()}
            live_files = {rel(p) for p in a.run_files()[live.run_id].values()}
            assert dead_files and live_files
            expected = (dict.fromkeys(dead_files, True) | dict.fromkeys(live_files, False)
                        | {rel(stale): True, rel(held): False, lost_samples: False})
            assert hints == expected
            code, out, err = cli("archive", "gc", "--archive", A)
            assert code == 0, err
            removed = {ln.removeprefix("removed ") for ln in out.splitlines() if ln.startswith("removed ")}
            assert removed == {f for f, gone in hints.items() if gone}
            assert all((A / f).exists() for f, gone in hints.items() if not gone)
    finally:
        live.__exit__(None, None, None)
    assert (A / "runs" / f"{lost}.mcap").exists()
