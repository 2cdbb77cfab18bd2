"""The archive: round trip, the MCAP read with mcap's own reader, integrity under kills and concurrency."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pyarrow.dataset as ds
import pytest

from twomass.archive import check_run_id, open_archive
from twomass.archive.exchange import export_run, import_measurement
from twomass.config import load_config
from twomass.drivers.sim import SimDriver
from twomass.engine import execute
from twomass.errors import ArchiveError, InputError
from twomass.experiments import disturbance_plan, tracking_plan

from .conftest import assert_one_line_error, run_read_only, run_twomass, short_protocol

SHORT = short_protocol(2.0, disturbance_horizon_s=1.5)


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def short_ctrls(short_cfg):
    from twomass.design import build_controller

    return {n: build_controller(short_cfg, n) for n in ("fo", "hinf")}


def _archive_one(root, cfg, ctrl, protocol="tracking", f=1.0, rep=1):
    a = open_archive(root, create=True)
    plan = tracking_plan(cfg, ctrl, f, rep, rep) if protocol == "tracking" else disturbance_plan(cfg, ctrl, f, rep, rep)
    s = execute(plan, SimDriver(cfg), a, cfg)
    return a, plan, s


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_round_trip(tmp_path, short_cfg, short_ctrls):
    a, plan, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    df = a.samples(s.run_id)
    assert len(df) == plan.n_samples
    assert np.array_equal(df["r_m"].to_numpy(), plan.r_m)
    assert np.array_equal(df["u_ff_V"].to_numpy(), plan.u_ff_V)
    assert df["t_s"].to_numpy() == pytest.approx(plan.t_s, abs=1e-12)
    # the same run in-memory gives the same samples
    drv = SimDriver(short_cfg)
    drv.load(plan)
    y = np.concatenate([b.y_m for b in drv.run()])
    assert np.array_equal(df["y_m"].to_numpy(), y)
    meta = a.metadata(s.run_id)
    for key in ("protocol", "controller", "delay_factor", "tau_s", "repetition", "seed", "driver", "parameters",
                "software_version", "host", "started_utc", "finished_utc", "status"):
        assert key in meta, key
    assert meta["status"] == "complete" and meta["parameters"]["plant"]["k"] == 200.0
    att = a.attachments(s.run_id)
    assert {"controller.json", "config.toml", "plan.json"} <= set(att)
    assert json.loads(att["controller.json"])["name"] == "fo"
    row = a.runs(protocol="tracking", controller="fo").iloc[0]
    assert row["run_id"] == s.run_id and row["samples"] == plan.n_samples


def test_parquet_is_readable_without_twomass(tmp_path, short_cfg, short_ctrls):
    root = tmp_path / "a"
    _archive_one(root, short_cfg, short_ctrls["fo"], "tracking")
    _archive_one(root, short_cfg, short_ctrls["hinf"], "disturbance")
    idx = pd.read_parquet(root / "index" / "runs.parquet")
    assert set(idx["protocol"]) == {"tracking", "disturbance"}
    dset = ds.dataset(root / "samples", format="parquet", partitioning="hive")
    only = dset.to_table(filter=ds.field("protocol") == "tracking")
    assert set(only.column("controller").to_pylist()) == {"fo"}
    files = [f for f in dset.files if "protocol=tracking" in f]
    assert len(files) == 1  # a query for one protocol reads only its files
    con = duckdb.connect()
    n = con.execute(f"select count(*) from read_parquet('{root}/samples/*/*/*.parquet', hive_partitioning=true) where controller = 'hinf'").fetchone()[0]
    assert n == idx[idx.controller == "hinf"]["samples"].sum()
    rms = con.execute(f"select sqrt(avg((r_m - y_m)^2)) from read_parquet('{root}/samples/protocol=tracking/*/*.parquet')").fetchone()[0]
    assert 0 < rms < 1e-3


_SLOW_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from twomass.archive import open_archive
    a = open_archive(sys.argv[1], create=True)
    w = a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 9})
    k = 0
    while True:
        ks = np.arange(k, k + 200)
        w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 0.0, "u_V": ks * 0.0 + 4.0, "u_ff_V": ks * 0.0, "d_V": ks * 0.0})
        k += 200
        if k == 2000:
            print("writing", flush=True)
        time.sleep(0.01)
""")


def test_sigkill_mid_run_leaves_a_clean_archive(tmp_path, short_cfg, short_ctrls):
    root = tmp_path / "a"
    _a, _, good = _archive_one(root, short_cfg, short_ctrls["fo"])
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    partials = list((root / "runs").glob(".*.partial"))
    assert len(partials) == 1
    # while it is alive, gc must not touch it
    assert open_archive(root).gc() == []
    assert partials[0].exists()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    rep = open_archive(root).verify()
    assert rep.ok, rep.problems
    assert rep.checked == 1 and len(rep.leftovers) == 1
    runs = open_archive(root).runs()
    assert list(runs["run_id"]) == [good.run_id]  # the killed run never shows up
    removed = open_archive(root).gc()
    assert len(removed) == 1 and not partials[0].exists()
    rep = open_archive(root).verify()
    assert rep.ok and rep.leftovers == []


_WRITER = textwrap.dedent("""
    import sys, numpy as np
    from twomass.archive import open_archive
    a = open_archive(sys.argv[1], create=True)
    for i in range(int(sys.argv[2])):
        with a.begin_run({"protocol": "disturbance", "controller": sys.argv[3], "delay_factor": 1.0, "repetition": i}) as w:
            ks = np.arange(500)
            w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 1e-6, "u_V": ks * 0.0, "u_ff_V": ks * 0.0, "d_V": ks * 0.0})
""")


@pytest.mark.slow  # 1.2 s of real processes on 2 cores: CI runs it
def test_two_concurrent_writers_lose_nothing(tmp_path):
    root = tmp_path / "a"
    open_archive(root, create=True)
    n = 12
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(root), str(n), c]) for c in ("fo", "hinf")]
    for p in procs:
        assert p.wait(timeout=120) == 0
    a = open_archive(root)
    df = a.runs()
    assert len(df) == 2 * n and df["run_id"].is_unique
    assert sorted(df["controller"].value_counts().to_dict().items()) == [("fo", n), ("hinf", n)]
    assert a.verify().ok


def test_aborted_run_keeps_status_reason_and_partial_samples(tmp_path):
    a = open_archive(tmp_path / "a", create=True)
    with pytest.raises(RuntimeError), a.begin_run({"protocol": "tracking", "controller": "hinf", "delay_factor": 0.9, "repetition": 1}) as w:
        ks = np.arange(300)
        w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 0.0, "u_V": ks * 0.0, "u_ff_V": ks * 0.0, "d_V": ks * 0.0})
        raise RuntimeError("link lost")
    (row,) = a.runs().itertuples()
    assert row.status == "failed" and "link lost" in row.reason and row.samples == 300
    assert len(a.samples(row.run_id)) == 300
    assert a.metadata(row.run_id)["status"] == "failed"
    assert a.verify().ok


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    else:
        data[len(data) // 3] ^= 0x40
        path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "bitflip"])
def test_damaged_mcap_is_reported_and_list_keeps_working(tmp_path, short_cfg, short_ctrls, how, cli):
    root = tmp_path / "a"
    a, _, s1 = _archive_one(root, short_cfg, short_ctrls["fo"])
    _, _, s2 = _archive_one(root, short_cfg, short_ctrls["hinf"])
    _damage(a.mcap_path(s1.run_id), how)
    rep = a.verify()
    assert not rep.ok
    assert [p["run_id"] for p in rep.problems] == [s1.run_id]
    code, out, _err = cli("archive", "list", "--archive", root, "--json")
    assert code == 0
    assert {r["run_id"] for r in json.loads(out)["runs"]} == {s1.run_id, s2.run_id}
    code, out, _ = cli("archive", "verify", "--archive", root, "--json")
    assert code == 1
    doc = json.loads(out)
    assert doc["ok"] is False and doc["checked"] == 2 and doc["problems"][0]["run_id"] == s1.run_id
    # the good run is untouched and readable
    assert len(a.samples(s2.run_id)) > 0 and a.metadata(s2.run_id)["run_id"] == s2.run_id


@pytest.mark.parametrize("bad", ["../etc/passwd", "a/b", "20261213T000000000000Z-x/../y", "..", ""])
def test_bad_run_ids_are_refused(tmp_path, bad, cli):
    with pytest.raises(InputError):
        check_run_id(bad)
    open_archive(tmp_path / "a", create=True)
    code, _, err = cli("archive", "show", bad, "--archive", tmp_path / "a")
    assert code == 2
    assert_one_line_error(err)


def test_missing_archive_one_line_exit_2(tmp_path):
    res = run_twomass("archive", "list", "--archive", tmp_path / "nowhere")
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    with pytest.raises(ArchiveError):
        open_archive(tmp_path / "nowhere")


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_read_only_archive_one_line_exit_2(tmp_path):
    ro = tmp_path / "arch"
    open_archive(ro, create=True)
    args = [sys.executable, "-m", "twomass", "run", "tracking", "--controller", "fo", "--reps", "1", "--delay", "1", "--archive", str(ro)]
    res = run_read_only(ro, args)
    assert res.returncode == 2, res.stderr
    assert_one_line_error(res.stderr)
    assert "read-only" in res.stderr or "not writable" in res.stderr
    assert open_archive(ro).runs().empty and open_archive(ro).verify().ok


def test_export_and_import_round_trip(tmp_path, short_cfg, short_ctrls, cli):
    a, plan, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    for fmt in ("csv", "parquet", "mat"):
        out = export_run(a, s.run_id, fmt, tmp_path / f"x.{fmt}")
        assert out.exists() and out.stat().st_size > 0
    back = pd.read_csv(tmp_path / "x.csv")
    assert np.array_equal(back["y_m"].to_numpy(), a.samples(s.run_id)["y_m"].to_numpy())
    row = import_measurement(a, tmp_path / "x.csv", "tracking", "fo", 1.0, eval_window_s=(1.0, 3.0))
    imp = a.row(row["run_id"])
    assert imp["driver"] == "import" and imp["status"] == "complete" and imp["samples"] == plan.n_samples
    assert np.array_equal(a.samples(row["run_id"])["y_m"].to_numpy(), back["y_m"].to_numpy())
    import scipy.io

    mat = scipy.io.loadmat(tmp_path / "x.mat")  # as MATLAB sees it: every column an N x 1 vector (iddata, timeseries)
    assert mat["y_m"].shape == (plan.n_samples, 1) and np.array_equal(mat["y_m"][:, 0], back["y_m"].to_numpy())
    mrow = import_measurement(a, tmp_path / "x.mat", "tracking", "fo", 1.0)
    assert a.row(mrow["run_id"])["samples"] == plan.n_samples
    assert a.verify().ok


@pytest.mark.parametrize("content, msg", [
    ("t,r,y\n0,0,0\n1,0,0\n", "missing column"),
    ("t,r,y,u\n0,0,0,1\n0,0,0,1\n", "increase"),
    ("t,r,y,u\n0,0,0,1\n1,x,0,1\n", "numeric"),
    ("t,r,y,u\n0,0,0,1\n", "two samples"),
])
def test_import_bad_files_one_line(tmp_path, cli, content, msg):
    f = tmp_path / "m.csv"
    f.write_text(content)
    code, _, err = cli("archive", "import", f, "--protocol", "tracking", "--controller", "fo", "--delay", "1.0", "--archive", tmp_path / "a")
    assert code == 2
    assert_one_line_error(err)
    assert msg in err


def test_cli_list_show_export_json(tmp_path, short_cfg, short_ctrls, cli):
    a, plan, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["hinf"], "disturbance", 1.1, 2)
    code, out, _ = cli("archive", "list", "--archive", a.root, "--protocol", "disturbance", "--delay", "1.1", "--json")
    assert code == 0
    (r,) = json.loads(out)["runs"]
    assert set(r) == {"run_id", "protocol", "controller", "delay_factor", "repetition", "seed", "driver", "status", "samples", "mcap"}
    assert r["samples"] == plan.n_samples and Path(r["mcap"]).is_file() and r["repetition"] == 2
    code, out, _ = cli("archive", "list", "--archive", a.root, "--controller", "fo", "--json")
    assert json.loads(out)["runs"] == []
    code, out, _ = cli("archive", "show", s.run_id, "--archive", a.root, "--json")
    assert json.loads(out)["metadata"]["repetition"] == 2
    code, out, _ = cli("archive", "export", s.run_id, "--format", "csv", "--out", tmp_path / "e.csv", "--archive", a.root)
    assert code == 0 and (tmp_path / "e.csv").exists()
    code, _, err = cli("archive", "export", s.run_id, "--format", "xls", "--archive", a.root)
    assert code == 2
    assert_one_line_error(err)


def _die_at(point):
    """A writer's fault hook (:attr:`RunWriter.fault`) that interrupts the commit exactly at ``point``."""
    def hook(at):
        if at == point:
            raise KeyboardInterrupt
    return hook


def _unfinished(a, rep):
    w = a.begin_run({"protocol": "tracking", "controller": "hinf", "delay_factor": 1.0, "repetition": rep})
    ks = np.arange(100)
    w.append({"k": ks, "t_s": ks * 2e-4, "r_m": ks * 0.0, "y_m": ks * 0.0, "u_V": ks * 0.0, "u_ff_V": ks * 0.0, "d_V": ks * 0.0})
    return w


def test_killed_before_its_index_row_the_run_never_finished(tmp_path, short_cfg, short_ctrls):
    """The window after the samples, before the index row (the commit): the run never finished, so verify
    passes and lists its files, list does not show it, and gc removes them."""
    root = tmp_path / "a"
    a, _, good = _archive_one(root, short_cfg, short_ctrls["fo"])
    w = _unfinished(a, 3)
    w.fault = _die_at("samples_written")
    with pytest.raises(KeyboardInterrupt):
        w.finish("complete")
    rep = open_archive(root).verify()
    assert rep.ok and rep.checked == 1 and len(rep.leftovers) == 2, rep  # the temporary MCAP and the samples
    assert list(open_archive(root).runs()["run_id"]) == [good.run_id]
    res = run_twomass("archive", "gc", "--archive", root)
    assert res.returncode == 0, res.stderr
    assert not list((root / "runs").glob(f"*{w.run_id}*")) and not list((root / "samples").rglob(f"*{w.run_id}*"))
    rep = open_archive(root).verify()
    assert rep.ok and rep.leftovers == []


def test_killed_between_index_row_and_rename_the_commit_is_completed(tmp_path, short_cfg, short_ctrls):
    """The window after the index row, before the MCAP's rename (both under the archive's lock): the run is
    committed and readable; verify says the rename is missing, gc (or the next writer) completes it."""
    root = tmp_path / "a"
    a, _, _good = _archive_one(root, short_cfg, short_ctrls["fo"])
    for opener in ("gc", "writer"):
        w = _unfinished(a, 3 if opener == "gc" else 4)
        w.fault = _die_at("index_written")
        with pytest.raises(KeyboardInterrupt):
            w.finish("complete")
        mcap = root / "runs" / f"{w.run_id}.mcap"
        assert not mcap.exists() and (root / "runs" / f".{w.run_id}.mcap.partial").exists()
        assert w.run_id in set(open_archive(root).runs()["run_id"])
        assert open_archive(root).metadata(w.run_id)["status"] == "complete"  # read from its temporary file meanwhile
        rep = open_archive(root).verify()
        assert [p["run_id"] for p in rep.problems] == [w.run_id] and "during its commit" in rep.problems[0]["problem"], rep
        if opener == "gc":
            res = run_twomass("archive", "gc", "--archive", root)
            assert res.returncode == 0 and res.stdout.strip().endswith("0 file(s)"), res.stdout + res.stderr
        else:
            open_archive(root, create=True)
        assert mcap.exists()
        rep = open_archive(root).verify(deep=True)
        assert rep.ok and rep.leftovers == [], rep



def test_mcap_export_is_indexed_and_reads_by_time_range(tmp_path, short_cfg, short_ctrls, cli):
    """``--format mcap``: the run file with chunk and message indexes, read with mcap's seeking reader by a time
    range; every message, attachment and metadata record of the run file, the samples equal to the archive's."""
    from mcap.reader import SeekingReader, make_reader

    from twomass.archive.mcapio import read_attachments, read_metadata
    from twomass.record import decode_samples

    a, plan, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    out = tmp_path / "x.mcap"
    code, stdout, err = cli("archive", "export", s.run_id, "--format", "mcap", "--out", out, "--archive", a.root, "--json")
    assert code == 0, err
    assert json.loads(stdout)["files"] == [str(out)]
    samples = a.samples(s.run_id)
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)  # a message index in every chunk
        assert summary.statistics.channel_message_counts[1] == plan.n_samples
        t0 = summary.statistics.message_start_time
        lo_ns, hi_ns = t0 + 500_000_000, t0 + 1_500_000_000  # t_s in [0.5, 1.5)
        msgs = list(reader.iter_messages(topics=["/samples"], starting_at=lo_ns, ending_before=hi_ns))
    got = decode_samples(b"".join(m.data for _, _, m in msgs))
    k = (samples["t_s"] >= 0.5 - 1e-9) & (samples["t_s"] < 1.5 - 1e-9)
    assert len(msgs) == int(k.sum()) == round(1.0 / short_cfg.rig.Ts_s)
    for col in ("t_s", "r_m", "y_m", "u_V", "x1_m"):
        assert np.array_equal(got[col], samples.loc[k, col].to_numpy()), col
    src = a.mcap_path(s.run_id)
    assert read_metadata(out) == read_metadata(src) and read_attachments(out) == read_attachments(src)
    assert a.verify(deep=True).ok  # the archive is untouched


def test_mcap_export_of_a_damaged_run_is_refused_and_writes_nothing(tmp_path, short_cfg, short_ctrls, cli):
    a, _, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    _damage(a.mcap_path(s.run_id), "flip")
    code, _, err = cli("archive", "export", s.run_id, "--format", "mcap", "--out", tmp_path / "x.mcap", "--archive", a.root)
    assert code != 0
    assert_one_line_error(err)
    assert "cannot be read" in err and not list(tmp_path.glob("*x.mcap*"))


def _retag_first(path: Path, opcode: int, to: int = 0x7F) -> None:
    """Give the first record of ``opcode`` an opcode no reader knows (which stream readers skip)."""
    data = bytearray(path.read_bytes())
    pos = 8  # after the magic
    while pos + 9 <= len(data):
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        if data[pos] == opcode:
            data[pos] = to
            path.write_bytes(bytes(data))
            return
        pos += 9 + length
    raise AssertionError(f"no record of opcode {opcode:#x}")


@pytest.mark.parametrize("opcode, what", [(0x06, "a chunk"), *(pytest.param(o, w, marks=pytest.mark.slow)  # CI runs them
                                                  for o, w in ((0x04, "the sample channel"), (0x09, "an attachment")))])
def test_mcap_export_refuses_a_run_file_that_holds_less_than_it_says(tmp_path, short_cfg, short_ctrls, cli, opcode, what):
    """A record the stream skips (a damaged opcode) is not dropped silently: the copy is checked against the
    source's statistics (or its references), and nothing is written."""
    a, _, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    _retag_first(a.mcap_path(s.run_id), opcode)
    code, _, err = cli("archive", "export", s.run_id, "--format", "mcap", "--out", tmp_path / "x.mcap", "--archive", a.root)
    assert code == 2, (what, err)
    assert_one_line_error(err)
    assert "cannot be read" in err and "archive verify" in err, err
    assert not list(tmp_path.glob("*x.mcap*"))


def test_mcap_export_of_a_missing_run_file_names_the_run_file(tmp_path, short_cfg, short_ctrls, cli):
    a, _, s = _archive_one(tmp_path / "a", short_cfg, short_ctrls["fo"])
    src = a.mcap_path(s.run_id)
    src.unlink()
    code, _, err = cli("archive", "export", s.run_id, "--format", "mcap", "--out", tmp_path / "x.mcap", "--archive", a.root)
    assert code == 2
    assert_one_line_error(err)
    assert f"cannot read its MCAP file {src}" in err and "cannot write" not in err, err


def test_mcap_export_of_a_format_1_run_holds_its_messages(tmp_path):
    """Runs of the earlier format (JSON messages, with message indexes) export too: every message is in the copy."""
    import shutil

    from mcap.reader import make_reader

    from twomass.archive.mcapio import read_samples

    shutil.copytree(Path(__file__).parent / "data" / "archive-format1", tmp_path / "a")
    a = open_archive(tmp_path / "a")
    for rid in a.runs()["run_id"]:
        out = export_run(a, rid, "mcap", tmp_path / f"{rid}.mcap")
        with open(out, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            copied = sum(1 for _ in reader.iter_messages(topics=["/samples"]))
        n = len(read_samples(a.mcap_path(rid))["t_s"])
        assert summary is not None and summary.chunk_indexes and copied == n > 0
