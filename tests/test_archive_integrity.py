"""The archive keeps what it holds: outputs cannot land in it, a lost or damaged index is a problem
(never a reason to delete runs), corrupt parquet is found, bad imports are refused before writing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from twomass.archive import open_archive
from twomass.config import MAX_REPETITIONS, dumps_toml, load_config
from twomass.errors import ArchiveError, InputError

from .conftest import assert_one_line_error, run_twomass, short_protocol, tree_digest

SHORT = short_protocol(2.0, disturbance_horizon_s=1.5)
SHORT_TOML = dumps_toml(SHORT)


@pytest.fixture(scope="module")
def good_archive(tmp_path_factory):
    """An archive with two good runs and a metrics table, built once; tests work on copies."""
    from twomass.design import build_controller
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.evaluate.evaluation import evaluate_archive
    from twomass.experiments import tracking_plan

    cfg = load_config(overrides=SHORT)
    root = tmp_path_factory.mktemp("good") / "A"
    a = open_archive(root, create=True)
    for name in ("fo", "hinf"):
        execute(tracking_plan(cfg, build_controller(cfg, name), 1.0, 1, 1), SimDriver(cfg), a, cfg)
    evaluate_archive(a)
    assert (root / "index" / "metrics.parquet").is_file()
    return root


@pytest.fixture()
def A(good_archive, tmp_path):
    root = tmp_path / "A"
    shutil.copytree(good_archive, root)
    return root


def _run_ids(root: Path) -> list[str]:
    return sorted(open_archive(root).index()["run_id"])


def _flip_middle(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def _flip_in_data(path: Path) -> None:
    """Flip one bit in the last page of the file's largest column chunk (page data, not the footer)."""
    md = pq.ParquetFile(path).metadata
    chunks = [md.row_group(g).column(c) for g in range(md.num_row_groups) for c in range(md.num_columns)]
    col = max(chunks, key=lambda c: c.total_compressed_size)
    start = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
    data = bytearray(path.read_bytes())
    data[start + col.total_compressed_size - 2] ^= 0x01
    path.write_bytes(bytes(data))


# ---------------------------------------------------------------------------- 1. outputs never land in the archive
@pytest.mark.parametrize("where", ["index/runs.parquet", "index/metrics.parquet", "index/new.parquet", "runs/RID.mcap",
                                   "runs/new.csv", "SAMPLES", "twomass-archive.json", ".lock", "index/../runs/x.csv"])
@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_export_refuses_the_archives_own_files(A, where):
    rid = _run_ids(A)[0]
    if where == "SAMPLES":
        where = str(open_archive(A).row(rid)["samples_file"])
    before = tree_digest(A)
    res = run_twomass("archive", "export", rid, "--format", "parquet", "--out", A / where.replace("RID", rid), "--archive", A)
    assert res.returncode == 2, res.stderr
    assert_one_line_error(res.stderr)
    assert "refusing to write" in res.stderr
    assert tree_digest(A) == before
    assert open_archive(A).verify().ok


def test_export_refuses_a_symlink_into_the_archive_and_allows_other_places(A, tmp_path):
    a = open_archive(A)
    rid = _run_ids(A)[0]
    (tmp_path / "link").symlink_to(A / "index")
    before = tree_digest(A)
    with pytest.raises(InputError, match="index tables"):
        a.check_output_path(tmp_path / "link" / "runs.parquet")
    with pytest.raises(InputError, match="same file"):
        (tmp_path / "hard.mcap").hardlink_to(A / a.row(rid)["mcap"])
        a.check_output_path(tmp_path / "hard.mcap")
    assert tree_digest(A) == before
    # beside the managed areas and outside the archive is fine
    assert a.check_output_path(A / "export.csv") == A / "export.csv"
    res = run_twomass("archive", "export", rid, "--format", "csv", "--out", A / "export.csv", "--archive", A)
    assert res.returncode == 0, res.stderr
    assert (A / "export.csv").is_file() and a.verify().ok


# ---------------------------------------------------------------------------- 2. a lost index is a problem, never garbage
@pytest.mark.parametrize("how", ["rm-file", "rm-dir", "truncate", "empty"])
@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_lost_or_damaged_index_fails_verify_and_gc_deletes_nothing(A, how):
    idx = A / "index" / "runs.parquet"
    if how == "rm-file":
        idx.unlink()
    elif how == "rm-dir":
        shutil.rmtree(A / "index")
    elif how == "truncate":
        idx.write_bytes(idx.read_bytes()[: idx.stat().st_size // 2])
    else:
        idx.write_bytes(b"")
    before = tree_digest(A)
    res = run_twomass("archive", "verify", "--archive", A, "--json")
    assert res.returncode == 1, res.stdout + res.stderr
    doc = json.loads(res.stdout)
    assert doc["ok"] is False and any(p.get("file") == "index/runs.parquet" for p in doc["problems"])
    assert doc["leftovers"] == []  # the runs are not offered to gc as leftovers
    for args in (["--dry-run"], []):
        res = run_twomass("archive", "gc", *args, "--archive", A)
        assert res.returncode == 2, res.stdout + res.stderr
        assert_one_line_error(res.stderr)
        assert "removed nothing" in res.stderr
    assert tree_digest(A) == before


def test_gc_still_removes_the_leftovers_of_a_killed_first_run(tmp_path):
    """No index yet (the first run of a new archive was killed): its temporary file is a leftover."""
    a = open_archive(tmp_path / "a", create=True)
    w = a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 1})
    ks = np.arange(50)
    w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 0.0, "u_V": ks * 0.0, "u_ff_V": ks * 0.0, "d_V": ks * 0.0})
    w._file.close()  # the writer dies: its lock goes, its .partial stays
    rep = a.verify()
    assert rep.ok and len(rep.leftovers) == 1
    assert a.gc() == [f"runs/.{w.run_id}.mcap.partial"]
    assert a.verify().ok and a.verify().leftovers == []


def test_gc_removes_what_a_write_of_the_index_killed_midway_left(A):
    """A command killed while it committed a run (its process group by SIGKILL) left index/.runs.parquet.partial:
    verify did not list it and gc kept it for good (issue 21, found by test_kill_property).  It is written under the
    archive's lock only: a leftover whenever nobody holds that lock."""
    from twomass.archive.lock import archive_lock

    a = open_archive(A)
    index, metrics = A / "index" / "runs.parquet", A / "index" / "metrics.parquet"
    left = [A / "index" / ".runs.parquet.partial", A / "index" / ".metrics.parquet.partial", A / ".twomass-archive.json.partial"]
    left[0].write_bytes(index.read_bytes()[:100])  # the first bytes of the next index, then the kill
    left[1].write_bytes(b"PAR1")
    left[2].write_bytes(b'{"format": ')
    before = {p: p.read_bytes() for p in (index, metrics, A / "twomass-archive.json")}
    rels = sorted(str(p.relative_to(A)) for p in left)
    with archive_lock(a):  # another process updating the index: maybe being written, and gc would wait for the lock
        rep = a.verify()
    assert rep.ok and sorted((x["file"], x["removable"]) for x in rep.leftovers) == [(r, False) for r in rels]
    rep = a.verify()
    assert rep.ok and sorted((x["file"], x["removable"]) for x in rep.leftovers) == [(r, True) for r in rels]
    assert sorted(a.gc(dry_run=True)) == rels and all(p.exists() for p in left)
    assert sorted(a.gc()) == rels
    assert not any(p.exists() for p in left) and {p: p.read_bytes() for p in before} == before
    rep = open_archive(A).verify(deep=True)
    assert rep.ok and rep.leftovers == [] and rep.checked == 2


# ---------------------------------------------------------------------------- 3. corruption verify must find
def test_bit_flip_in_samples_parquet_is_found(A):
    a = open_archive(A)
    rid = _run_ids(A)[0]
    _flip_middle(A / a.row(rid)["samples_file"])
    rep = a.verify()
    assert not rep.ok and [p["run_id"] for p in rep.problems] == [rid], rep.problems
    with pytest.raises(ArchiveError, match="archive verify"):
        a.samples(rid)


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_samples_that_differ_from_the_mcap_are_found_by_deep_verify(A):
    """A rewritten samples file with valid checksums passes the shallow check; --deep compares it with the MCAP."""
    a = open_archive(A)
    rid = _run_ids(A)[0]
    path = A / a.row(rid)["samples_file"]
    t = pq.ParquetFile(path).read()
    u = t.column("u_V").to_numpy().copy()
    u[len(u) // 2] += 1e-3
    pq.write_table(t.set_column(t.schema.get_field_index("u_V"), "u_V", pa.array(u)), path, write_page_checksum=True)
    assert a.verify().ok
    rep = a.verify(deep=True)
    assert not rep.ok and "u_V differs from the MCAP" in rep.problems[0]["problem"]
    res = run_twomass("archive", "verify", "--deep", "--archive", A)
    assert res.returncode == 1


def test_bit_flip_in_index_is_found_and_evaluate_says_so_in_one_line(A):
    _flip_in_data(A / "index" / "runs.parquet")
    rep = open_archive(A).verify()
    assert not rep.ok and rep.problems[0]["file"] == "index/runs.parquet"
    res = run_twomass("evaluate", "--all", "--force", "--archive", A)
    assert res.returncode == 2, res.stderr
    assert_one_line_error(res.stderr)
    assert "runs.parquet" in res.stderr and "twomass archive verify" in res.stderr


@pytest.mark.parametrize("how", ["truncate", "bitflip"])
def test_damaged_metrics_table_is_found(A, how):
    path = A / "index" / "metrics.parquet"
    if how == "truncate":
        path.write_bytes(path.read_bytes()[:-20])
    else:
        _flip_in_data(path)
    rep = open_archive(A).verify()
    assert not rep.ok and [p.get("file") for p in rep.problems] == ["index/metrics.parquet"]
    with pytest.raises(ArchiveError, match="metrics"):
        open_archive(A).read_table("metrics")


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_parquet_written_without_checksums_still_reads_and_verifies(A):
    """Archives written before page checksums stay readable."""
    a = open_archive(A)
    files = [A / "index" / "runs.parquet", A / "index" / "metrics.parquet"] + [A / f for f in a.index()["samples_file"]]
    for f in files:
        pq.write_table(pq.ParquetFile(f).read(), f, compression="zstd", write_page_checksum=False)
    rep = open_archive(A).verify(deep=True)
    assert rep.ok, rep.problems
    rid = _run_ids(A)[0]
    assert len(open_archive(A).samples(rid)) > 0 and not open_archive(A).read_table("metrics").empty


def test_new_parquet_files_carry_page_checksums(A):
    a = open_archive(A)
    files = [A / "index" / "runs.parquet", A / "index" / "metrics.parquet"] + [A / f for f in a.index()["samples_file"]]
    for f in files:  # a flip in a data page must fail the checked read
        _flip_in_data(f)
        with pytest.raises(OSError, match="CRC"):
            pq.ParquetFile(f, page_checksum_verification=True).read()


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_index_edited_without_checksums_is_found_against_the_mcap_metadata(A):
    """An old-style index (no checksums) whose values changed: verify compares each row with its MCAP's metadata."""
    path = A / "index" / "runs.parquet"
    t = pq.ParquetFile(path).read()
    status = t.column("status").to_pylist()
    status[0] = "failed"
    pq.write_table(t.set_column(t.schema.get_field_index("status"), "status", pa.array(status)), path, write_page_checksum=False)
    rep = open_archive(A).verify()
    assert not rep.ok and "status" in rep.problems[0]["problem"], rep.problems


# ---------------------------------------------------------------------------- 4. writing into a damaged archive
@pytest.mark.parametrize("how", ["truncate", "empty", "rm-file"])
@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_run_into_an_archive_with_a_damaged_index_refuses_before_simulating(A, tmp_path, how):
    idx = A / "index" / "runs.parquet"
    if how == "truncate":
        idx.write_bytes(idx.read_bytes()[:100])
    elif how == "empty":
        idx.write_bytes(b"")
    else:
        idx.unlink()
    (tmp_path / "short.toml").write_text(SHORT_TOML)
    before = tree_digest(A)
    res = run_twomass("-c", tmp_path / "short.toml", "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                      "--archive", A)
    assert res.returncode == 2, res.stderr
    assert_one_line_error(res.stderr)
    assert "runs.parquet" in res.stderr and "twomass archive verify" in res.stderr
    assert tree_digest(A) == before  # nothing simulated into it, no orphan files


# ---------------------------------------------------------------------------- 5. imports are checked before writing
def _good_csv(path: Path, n: int = 10000, Ts: float = 2e-4) -> Path:
    t = np.arange(n) * Ts
    y = 0.005 + 0.001 * np.sin(t)
    pd.DataFrame({"t": t, "r": np.full(n, 0.005), "y": y, "u": 3.0 + 0.1 * np.cos(t)}).to_csv(path, index=False)
    return path


def _csv_variant(path: Path, change: str) -> Path:
    df = pd.read_csv(path)
    if change == "t_scaled":
        df["t"] = df["t"] * 1e12
    elif change == "y_bool":
        df["y"] = df.index % 2 == 0
    elif change == "y_huge":
        df.loc[5, "y"] = 1e308
    elif change == "y_mm":
        df["y"] = df["y"] * 1000  # millimetres, not metres
    elif change == "u_kV":
        df["u"] = df["u"] * 1000
    elif change == "two_rows":
        df = df.iloc[:2]
    elif change == "d_nan":
        df["d"] = 0.0
        df.loc[3, "d"] = np.nan
    elif change == "t_ms":
        df["t"] = df["t"] * 1000
    out = path.with_name(f"{change}.csv")
    df.to_csv(out, index=False)
    return out


WINDOW = ["--eval-start", "0.5", "--eval-stop", "1.5"]


@pytest.mark.parametrize("change, args, msg", [
    ("t_scaled", WINDOW, "Ts"),
    ("t_ms", WINDOW, "Ts"),
    ("y_bool", WINDOW, "boolean"),
    ("y_huge", WINDOW, "plausible range"),
    ("y_mm", WINDOW, "plausible range"),
    ("u_kV", WINDOW, "plausible range"),
    ("d_nan", WINDOW, "non-finite"),
    ("two_rows", [], "at least 10 samples"),
    (None, [*WINDOW, "--rep", "99999999999999999999"], "repetition"),
    (None, [*WINDOW, "--rep", "0"], "repetition"),
    (None, [*WINDOW, "--rep", "-1"], "repetition"),
    (None, [*WINDOW, "--rep", str(MAX_REPETITIONS + 1)], "repetition"),
    (None, ["--eval-start", "nan"], "finite"),
    (None, ["--eval-start", "-5"], "not inside the record"),
    (None, ["--eval-start", "2", "--eval-stop", "1"], "before its stop"),
    (None, ["--eval-start", "5", "--eval-stop", "6"], "not inside the record"),
    (None, [], "not inside the record"),  # the protocol's default window is longer than this 2 s record
    (None, ["--eval-stop", "inf"], "finite"),
    (None, ["--eval-start", "1", "--eval-stop", "1"], "before its stop"),
    (None, ["--eval-start", "1", "--eval-stop", "1.001"], "fewer than 10"),
])
def test_bad_imports_are_refused_before_anything_is_written(A, tmp_path, cli, change, args, msg):
    csv = _good_csv(tmp_path / "m.csv")
    if change:
        csv = _csv_variant(csv, change)
    before = tree_digest(A)
    for root in (A, tmp_path / "new-archive"):
        code, _, err = cli("archive", "import", csv, "--protocol", "tracking", "--controller", "fo", "--delay", "1", *args,
                           "--archive", root)
        assert code == 2, err
        assert_one_line_error(err)
        assert msg in err, err
    assert tree_digest(A) == before
    assert not (tmp_path / "new-archive").exists()  # not even created


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_a_good_import_still_works(A, tmp_path, cli):
    csv = _good_csv(tmp_path / "m.csv")
    code, out, err = cli("archive", "import", csv, "--protocol", "tracking", "--controller", "fo", "--delay", "1",
                         *WINDOW, "--rep", "2", "--archive", A, "--json")
    assert code == 0, err
    row = open_archive(A).row(json.loads(out)["run_id"])
    assert row["repetition"] == 2 and (row["eval_start_s"], row["eval_stop_s"]) == (0.5, 1.5) and row["samples"] == 10000
    code, out, err = cli("archive", "import", csv, "--protocol", "tracking", "--controller", "fo", "--delay", "1",
                         "--eval-start", "0.5", "--archive", A, "--json")
    assert code == 0, err
    assert open_archive(A).row(json.loads(out)["run_id"])["eval_stop_s"] == pytest.approx(2.0)
    assert open_archive(A).verify(deep=True).ok


# ---------------------------------------------------------------------------- 6. wording
def test_archive_path_that_is_a_file_says_so(tmp_path):
    f = tmp_path / "file.csv"
    f.write_text("x\n")
    for args in (["archive", "list"], ["archive", "verify"]):
        res = run_twomass(*args, "--archive", f)
        assert res.returncode == 2
        assert_one_line_error(res.stderr)
        assert "not a directory" in res.stderr and "does not exist" not in res.stderr
    with pytest.raises(ArchiveError, match="not a directory"):
        open_archive(f, create=True)


def test_lock_that_is_a_directory_says_so(A):
    (A / ".lock").unlink(missing_ok=True)
    (A / ".lock").mkdir()
    with pytest.raises(ArchiveError, match=r"lock file .* is a directory") as exc:
        open_archive(A).upsert_table("metrics", open_archive(A).read_table("metrics"))
    assert "read-only" not in str(exc.value)


def test_export_to_a_path_under_a_file_gives_the_reason(A):
    rid = _run_ids(A)[0]
    res = run_twomass("archive", "export", rid, "--format", "csv", "--out", "/dev/null/x", "--archive", A)
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    assert "not a directory" in res.stderr and "None" not in res.stderr
