"""The run files of format 2: exact values (NaN included), wall-clock log times, plain metadata,
readable by mcap's own reader and by protobuf, and archives of format 1 still read."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from twomass.archive import open_archive
from twomass.archive.mcapio import check_file, read_metadata, read_records, read_samples
from twomass.archive.schemas import FORMAT_VERSION, SAMPLES_ENCODING
from twomass.record import SAMPLE_FIELDS, SAMPLE_SCHEMA_NAME, decode_samples, encode_samples, metadata_strings, metadata_values, sample_schema

from .conftest import run_twomass

FORMAT1 = Path(__file__).parent / "data" / "archive-format1"

# values a float64 codec gets wrong first: NaN (two payloads), infinities, signed zero, subnormals, extremes
AWKWARD = np.array([np.nan, -np.nan, np.inf, -np.inf, -0.0, 0.0, 5e-324, -5e-324, 2.2250738585072014e-308,
                    1.7976931348623157e308, 0.1 + 0.2, 1 / 3, -1e-300, np.float64(np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")[0])])


def _bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.int64)


def _awkward_cols(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    k = np.arange(n)
    cols = {"k": k, "t_s": k * 2e-4}
    for i, name in enumerate(list(SAMPLE_FIELDS)[1:]):
        v = rng.standard_normal(n) * 10.0 ** -(i + 1)
        v[i::17][: AWKWARD.size] = AWKWARD[: v[i::17].size]
        cols[name] = v
    return cols


def test_codec_is_protobuf_and_exact():
    """The vectorised encoder writes what protobuf writes for all-present doubles, and protobuf decodes it."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    rng = np.random.default_rng(3)
    cols = _awkward_cols(200, rng)
    enc = encode_samples(cols)
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(sample_schema()).file:
        pool.Add(fd)
    Sample = message_factory.GetMessageClass(pool.FindMessageTypeByName(SAMPLE_SCHEMA_NAME))
    for i in (0, 1, 17, 18, 199):
        msg = Sample.FromString(enc[i].tobytes())
        for name in SAMPLE_FIELDS:
            assert _bits(getattr(msg, name)) == _bits(cols[name][i]), (name, i)
    dec = decode_samples(enc.tobytes())
    for name in SAMPLE_FIELDS:
        assert np.array_equal(_bits(dec[name]), _bits(cols[name])), name
    with pytest.raises(ValueError):
        decode_samples(enc.tobytes()[:-1])


def test_metadata_are_plain_strings_and_come_back_typed():
    meta = {"protocol": "tracking", "delay_factor": 0.9, "repetition": 2, "tau_s": float("nan"), "parameters": {"plant": {"k": 200.0}},
            "run_id": "x", "flag": True, "plan_key": "1"}
    s = metadata_strings(meta)
    assert s["protocol"] == "tracking" and s["delay_factor"] == "0.9" and s["repetition"] == "2" and s["tau_s"] == "nan"
    assert s["plan_key"] == "1" and s["flag"] == "true"
    back = metadata_values(s)
    assert back["delay_factor"] == 0.9 and back["repetition"] == 2 and np.isnan(back["tau_s"])
    assert back["parameters"] == {"plant": {"k": 200.0}} and back["plan_key"] == "1"


def test_awkward_values_round_trip_exactly_in_mcap_and_parquet(tmp_path):
    a = open_archive(tmp_path / "a", create=True)
    rng = np.random.default_rng(5)
    cols = _awkward_cols(50_000, rng)  # more than one chunk
    with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 1, "Ts_s": 2e-4}) as w:
        for lo in range(0, 50_000, 7_000):
            w.append({c: v[lo:lo + 7_000] for c, v in cols.items()})
    rid = w.run_id
    df = a.samples(rid)
    recs = read_records(a.mcap_path(rid))
    assert np.array_equal(df["k"].to_numpy(), cols["k"])
    for name in SAMPLE_FIELDS:
        assert np.array_equal(_bits(df[name].to_numpy()), _bits(cols[name])), f"parquet {name}"
        assert np.array_equal(_bits(recs.samples[name]), _bits(cols[name])), f"mcap {name}"
    assert a.verify(deep=True).ok
    md = pq.ParquetFile(a.root / a.row(rid)["samples_file"]).metadata
    encodings = {md.row_group(0).column(i).path_in_schema: md.row_group(0).column(i).encodings for i in range(md.num_columns)}
    assert "DELTA_BINARY_PACKED" in encodings["k"] and "BYTE_STREAM_SPLIT" in encodings["y_m"]
    assert set(SAMPLES_ENCODING) == {"k", *SAMPLE_FIELDS}


@pytest.mark.slow  # 2.5 s: every message through mcap's Python reader on 2 cores: CI runs it
def test_mcap_read_with_the_mcap_reader(tmp_path):
    """mcap's own reader: protobuf schema and channel, wall-clock log times, status messages, plain metadata."""
    before_ns = datetime.now(UTC).timestamp() * 1e9
    res = run_twomass("--config", _short_config(tmp_path), "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1",
                      "--archive", tmp_path / "a")
    assert res.returncode == 0, res.stderr
    a = open_archive(tmp_path / "a")
    row = a.index().iloc[0]
    path = a.mcap_path(row["run_id"])
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert schemas[SAMPLE_SCHEMA_NAME].encoding == "protobuf" and schemas[SAMPLE_SCHEMA_NAME].data == sample_schema()
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics["/samples"].message_encoding == "protobuf" and topics["/run"].message_encoding == "json"
        assert summary.chunk_indexes == [] and summary.statistics.message_count == row["samples"] + 2
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["run"]
        assert meta["protocol"] == "tracking" and meta["controller"] == "fo" and meta["repetition"] == "1"
        assert meta["delay_factor"] == "1.0" and meta["status"] == "complete"
        logs, n = [], 0
        for _sch, ch, msg in reader.iter_messages():
            if ch.topic == "/samples":
                logs.append(msg.log_time)
                n += 1
        assert n == row["samples"]
    started_ns = row["started_utc"].value  # pandas: ns since the epoch
    logs = np.array(logs, dtype=np.int64)
    # wall clock: the run's start plus k Ts, not 1970
    assert before_ns - 1e9 < logs[0] < before_ns + 60e9
    assert abs(int(logs[0]) - started_ns) < 1000  # the index keeps microseconds
    assert np.all(np.diff(logs) == 200_000)
    recs = read_records(path)
    assert [s["status"] for s in recs.status] == ["running", "complete"]
    assert recs.status[0]["run_id"] == row["run_id"] and recs.status[1]["samples"] == row["samples"]
    m = read_metadata(path)
    assert m["delay_factor"] == 1.0 and m["repetition"] == 1 and isinstance(m["parameters"], dict)


def _short_config(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text("[protocol.tracking]\nhorizon_s = 2.0\n")
    return p


def test_index_timestamps_are_timestamps(tmp_path):
    a = open_archive(tmp_path / "a", create=True)
    with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 1, "Ts_s": 2e-4}) as w:
        w.append({"k": np.arange(10), "t_s": np.arange(10) * 2e-4})
    t = pq.read_table(a.index_path)
    assert str(t.schema.field("started_utc").type) == "timestamp[us, tz=UTC]"
    row = a.index().iloc[0]
    assert row["finished_utc"] >= row["started_utc"]


def test_format1_archive_still_reads_and_takes_new_runs(tmp_path):
    root = tmp_path / "old"
    shutil.copytree(FORMAT1, root)
    a = open_archive(root)
    assert a.format == 1
    idx = a.index()
    assert list(idx["status"]) == ["complete", "aborted"]
    rep = a.verify(deep=True)
    assert rep.ok, rep.problems
    rid = idx["run_id"][0]
    meta = a.metadata(rid)
    assert meta["protocol"] == "tracking" and meta["repetition"] == 1 and meta["config_digest"] == "format1"
    mcap_vals = read_samples(a.mcap_path(rid))
    df = a.samples(rid)
    for name in SAMPLE_FIELDS:
        assert np.array_equal(mcap_vals[name], df[name].to_numpy(), equal_nan=True), name
    assert np.isnan(df["y_m"][123])
    # a new run goes in in format 2; the marker says so, the old runs still verify
    with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 0.9, "repetition": 1, "Ts_s": 2e-4}) as w:
        w.append({"k": np.arange(10), "t_s": np.arange(10) * 2e-4})
    b = open_archive(root)
    assert b.format == FORMAT_VERSION == 2
    assert len(b.index()) == 3 and str(pq.read_table(b.index_path).schema.field("started_utc").type).startswith("timestamp")
    rep = b.verify(deep=True)
    assert rep.ok and rep.checked == 3, rep.problems
    assert check_file(b.mcap_path(w.run_id), deep=True).ok
    res = run_twomass("archive", "list", "--archive", root, "--json")
    assert res.returncode == 0 and len(json.loads(res.stdout)["runs"]) == 3


NODE_PACKAGES = ("@mcap/core@2.2.2", "protobufjs@7", "@foxglove/wasm-zstd@1.0")
"""The independent TypeScript reader Foxglove is built on, protobuf's JavaScript decoder, and Foxglove's zstd."""


@pytest.fixture(scope="session")
def node_modules(tmp_path_factory) -> Path:
    """The npm packages of :data:`NODE_PACKAGES`, installed once per session from the npm registry."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed")
    root = tmp_path_factory.mktemp("node")
    res = subprocess.run([npm, "install", "--silent", "--no-audit", "--no-fund", "--prefix", str(root), *NODE_PACKAGES],
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    return root / "node_modules"


@pytest.mark.slow  # installs three npm packages (a few seconds); CI runs it
def test_read_by_the_typescript_reader_foxglove_uses(tmp_path, node_modules):
    """@mcap/core reads the summary, metadata and attachments through its indexed reader, finds no chunk
    index (so Foxglove takes its sequential path), and its stream reader with protobufjs gives back every
    sample bit for bit, NaN and infinities included."""
    a = open_archive(tmp_path / "a", create=True)
    cols = _awkward_cols(30_000, np.random.default_rng(11))
    with a.begin_run({"protocol": "disturbance", "controller": "hinf", "delay_factor": 0.9, "repetition": 2, "Ts_s": 2e-4},
                     {"note.txt": ("text/plain", b"hello")}) as w:
        w.append(cols)
    res = subprocess.run(["node", str(Path(__file__).parent / "js" / "read_mcap.js"), str(a.mcap_path(w.run_id))],
                         capture_output=True, text=True, timeout=120, check=False, env={**os.environ, "NODE_PATH": str(node_modules)})
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert got["done"] and got["chunkIndexes"] == 0 and got["messageCount"] == 30_002
    assert {c["topic"]: c["messageEncoding"] for c in got["channels"]} == {"/samples": "protobuf", "/run": "json"}
    assert got["metadata"]["protocol"] == "disturbance" and got["metadata"]["delay_factor"] == "0.9" and got["metadata"]["repetition"] == "2"
    assert "note.txt" in got["attachments"]
    for name in SAMPLE_FIELDS:
        want = [format(int(b) & 0xFFFFFFFFFFFFFFFF, "x") for b in _bits(cols[name])]
        assert got["samples"][name] == want, name
    logs = np.array([int(t) for t in got["logTimes"]], dtype=np.int64)
    assert np.all(np.diff(logs) == 200_000)
    assert [s["status"] for s in got["status"]] == ["running", "complete"]
