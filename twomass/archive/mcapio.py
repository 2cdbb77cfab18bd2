"""One run as one MCAP file: samples as JSON messages (Foxglove-ready), metadata, attachments.

Layout of a run file:

* channel ``/samples``, message encoding ``json`` with a ``jsonschema`` schema
  (:data:`SAMPLE_SCHEMA`): one message per sample, log time = publish time =
  sample time in ns, sequence = sample index ``k``;
* zstd-compressed chunks with CRCs;
* a metadata record ``run``: every value JSON-encoded (MCAP metadata values are
  strings) — protocol, controller, delay, repetition, seed, driver, status,
  reason, parameters, software version, host, start/end time, ...;
* attachments: ``controller.json``, ``config.toml`` and whatever else the
  engine adds.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import zstandard
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = [
    "SAMPLE_FIELDS",
    "SAMPLE_SCHEMA",
    "SAMPLE_TOPIC",
    "FileCheck",
    "McapRunWriter",
    "check_file",
    "read_attachments",
    "read_metadata",
    "read_samples",
]

SAMPLE_TOPIC = "/samples"
# message field -> meaning; every field is a number in SI units named by its suffix
SAMPLE_FIELDS = {
    "t_s": "time since the start of the run [s]",
    "r_m": "reference [m]",
    "y_m": "measured load position [m]",
    "u_V": "command after the limits [V]",
    "u_ff_V": "feedforward in model volts [V]",
    "d_V": "input disturbance [V]",
    "x1_m": "active-mass position [m] (only where the driver knows it)",
}
SAMPLE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "twomass.Sample",
    "type": "object",
    "properties": {k: {"type": "number", "description": v} for k, v in SAMPLE_FIELDS.items()},
    "required": [k for k in SAMPLE_FIELDS if k != "x1_m"],
}
_SCHEMA_NAME = "twomass.Sample"


def _json_lines(cols: Mapping[str, np.ndarray]) -> list[bytes]:
    """One compact JSON object per row, built column-wise in Arrow (C++) for speed.

    Floats are written in their shortest round-trip form; a column that is
    all-NaN is left out, single NaNs become JSON ``null``.
    """
    parts: list[Any] = []
    first = True
    for name in SAMPLE_FIELDS:
        if name not in cols:
            continue
        col = np.asarray(cols[name], dtype=np.float64)
        finite = np.isfinite(col)
        if not finite.any() and name == "x1_m":
            continue
        text = pc.cast(pa.array(col), pa.string())
        if not finite.all():
            text = pc.if_else(pa.array(finite), text, pa.scalar("null"))
        parts.append(("{" if first else ",") + f'"{name}":')
        parts.append(text)
        first = False
    parts.append("}")
    joined = pc.binary_join_element_wise(*parts, "")
    return joined.cast(pa.binary()).to_pylist()


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MESSAGE_OPCODE = 0x05


class _BulkWriter(Writer):
    """mcap's Writer with a batch path for messages of one channel.

    ``add_messages`` produces byte for byte what repeated ``add_message`` calls
    produce (same records, same chunk boundaries, same indexes and statistics;
    a test compares the two) while doing the per-message work in one pass.  It
    reaches into the Writer's private chunk state, so it falls back to the
    per-message path if that state is not there (another mcap version).
    """

    def add_messages(self, channel_id: int, log_times: list[int], sequences: list[int], datas: list[bytes]) -> None:
        cb = getattr(self, "_Writer__chunk_builder", None)
        stats = getattr(self, "_Writer__statistics", None)
        limit = getattr(self, "_Writer__chunk_size", None)
        finalize = getattr(self, "_Writer__finalize_chunk", None)
        if cb is None or stats is None or limit is None or finalize is None or not hasattr(cb, "record_writer"):
            for ts, seq, data in zip(log_times, sequences, datas, strict=True):
                self.add_message(channel_id=channel_id, log_time=ts, data=data, publish_time=ts, sequence=seq)
            return
        pack = _MESSAGE_HEADER.pack
        n = len(datas)
        i = 0
        while i < n:
            rw = cb.record_writer
            count = rw.count
            parts = []
            index = []
            j = i
            while j < n:  # the Writer closes a chunk right after the message that takes it past the limit
                data = datas[j]
                index.append((log_times[j], count))
                rec = pack(_MESSAGE_OPCODE, 22 + len(data), channel_id, sequences[j], log_times[j], log_times[j])
                parts.append(rec)
                parts.append(data)
                count += 31 + len(data)
                j += 1
                if count > limit:
                    break
            rw.write(b"".join(parts))
            lo, hi = min(log_times[i:j]), max(log_times[i:j])
            if cb.num_messages == 0:
                cb.message_start_time = lo
            else:
                cb.message_start_time = min(cb.message_start_time, lo)
            cb.message_end_time = max(cb.message_end_time, hi)
            if not cb.message_indices.get(channel_id):
                cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
            cb.message_indices[channel_id].records.extend(index)
            cb.num_messages += j - i
            if stats.message_count == 0:
                stats.message_start_time = lo
            else:
                stats.message_start_time = min(lo, stats.message_start_time)
            stats.message_end_time = max(hi, stats.message_end_time)
            stats.channel_message_counts[channel_id] += j - i
            stats.message_count += j - i
            if count > limit:
                finalize()
            i = j


class McapRunWriter:
    """Streams one run into an MCAP file (the caller owns the file object)."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 2 * 1024 * 1024) -> None:
        self._w = _BulkWriter(stream, compression=CompressionType.ZSTD, chunk_size=chunk_size, enable_crcs=True)
        self._w.start(profile="", library="twomass")
        sid = self._w.register_schema(name=_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(SAMPLE_SCHEMA).encode())
        self._cid = self._w.register_channel(topic=SAMPLE_TOPIC, message_encoding="json", schema_id=sid,
                                             metadata={"units": "SI (suffix of each field)"})
        self.count = 0

    def write_samples(self, k: np.ndarray, cols: Mapping[str, np.ndarray]) -> None:
        """Append samples: ``k`` sample indices, ``cols`` arrays named as :data:`SAMPLE_FIELDS`."""
        lines = _json_lines(cols)
        t_ns = np.round(np.asarray(cols["t_s"], dtype=np.float64) * 1e9).astype(np.int64).tolist()
        seqs = (np.asarray(k, dtype=np.int64) & 0xFFFFFFFF).tolist()
        self._w.add_messages(self._cid, t_ns, seqs, lines)
        self.count += len(lines)

    def add_attachment(self, name: str, media_type: str, data: bytes, time_ns: int = 0) -> None:
        self._w.add_attachment(create_time=time_ns, log_time=time_ns, name=name, media_type=media_type, data=data)

    def finish(self, metadata: Mapping[str, Any]) -> None:
        """Write the ``run`` metadata record (values JSON-encoded) and close the file's structure."""
        self._w.add_metadata("run", {k: json.dumps(v) for k, v in metadata.items()})
        self._w.finish()


def _open_reader(path: Path) -> tuple[BinaryIO, McapReader]:
    """The open file and its MCAP reader (CRCs validated); the caller closes the file."""
    f = open(path, "rb")  # noqa: SIM115  # handed to the caller, who closes it
    try:
        return f, make_reader(f, validate_crcs=True)
    except BaseException:
        f.close()
        raise


def read_metadata(path: Path) -> dict[str, Any]:
    """The ``run`` metadata record, values decoded from JSON."""
    f, reader = _open_reader(path)
    with f:
        for rec in reader.iter_metadata():
            if rec.name == "run":
                return {k: json.loads(v) for k, v in rec.metadata.items()}
    raise McapError(f"{path.name}: no run metadata record")


def read_attachments(path: Path) -> dict[str, bytes]:
    f, reader = _open_reader(path)
    with f:
        return {a.name: a.data for a in reader.iter_attachments()}


def read_samples(path: Path) -> dict[str, np.ndarray]:
    """Decode every sample message (slow path; the parquet copy is the fast one)."""
    f, reader = _open_reader(path)
    rows: list[dict] = []
    with f:
        for _, _, msg in reader.iter_messages(topics=[SAMPLE_TOPIC]):
            rows.append(json.loads(msg.data))
    out = {}
    for name in SAMPLE_FIELDS:
        out[name] = np.array([r.get(name, np.nan) if r.get(name) is not None else np.nan for r in rows], dtype=float)
    return out


@dataclass(frozen=True)
class FileCheck:
    """Result of checking one MCAP file."""

    ok: bool
    problem: str
    messages: int
    metadata: dict[str, Any] | None


def check_file(path: Path, deep: bool = False) -> FileCheck:
    """Read a run file completely: every record, the chunk CRCs (decompressing each
    chunk), the data-section CRC, the summary's schema and statistics, the message
    count (from the message indexes) and the metadata record.

    With ``deep=True`` every message is also decoded and checked for the
    schema's required fields.
    """
    messages = 0
    try:
        with open(path, "rb") as f:
            dctx = zstandard.ZstdDecompressor()
            for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
                if isinstance(rec, Chunk):
                    data = dctx.decompress(rec.data, max_output_size=rec.uncompressed_size) if rec.compression == "zstd" else rec.data
                    if rec.uncompressed_crc and zlib.crc32(data) != rec.uncompressed_crc:
                        return FileCheck(False, "chunk CRC mismatch", messages, None)
                elif isinstance(rec, MessageIndex):
                    messages += len(rec.records)
        fs, reader = _open_reader(path)
        with fs:
            summary = reader.get_summary()
        if summary is None or not any(sc.name == _SCHEMA_NAME and sc.encoding == "jsonschema" for sc in summary.schemas.values()):
            return FileCheck(False, "sample schema missing", messages, None)
        if not any(ch.topic == SAMPLE_TOPIC for ch in summary.channels.values()):
            return FileCheck(False, "sample channel missing", messages, None)
        if summary.statistics is not None and summary.statistics.message_count != messages:
            return FileCheck(False, f"message index counts {messages}, statistics {summary.statistics.message_count}", messages, None)
        meta = read_metadata(path)
        if deep:
            fd, reader = _open_reader(path)
            required = set(SAMPLE_SCHEMA["required"])
            n = 0
            with fd:
                for sch, _, msg in reader.iter_messages(topics=[SAMPLE_TOPIC]):
                    if sch is None or sch.name != _SCHEMA_NAME:
                        return FileCheck(False, "message without the sample schema", n, meta)
                    if not required <= json.loads(msg.data).keys():
                        return FileCheck(False, f"message {n} lacks required fields", n, meta)
                    n += 1
            if n != messages:
                return FileCheck(False, f"decoded {n} messages, indexes count {messages}", n, meta)
        return FileCheck(True, "", messages, meta)
    except (McapError, zstandard.ZstdError, ValueError, EOFError, OSError, KeyError, struct.error) as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return FileCheck(False, f"unreadable MCAP ({type(exc).__name__}: {text})", messages, None)
