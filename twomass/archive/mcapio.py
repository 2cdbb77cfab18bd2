"""One run as one MCAP file, ready for Foxglove: the samples, the run's status, metadata, attachments.

Layout of a run file (format 2):

* channel ``/samples``, message encoding ``protobuf``, schema ``twomass.Sample``
  (:mod:`twomass.record`): one message per sample, seven doubles.  Log time is
  wall-clock time: the run's start (UTC, ns) plus ``k * Ts``; publish time is when
  the driver handed the sample over; sequence is 0 (``k`` is the log time's
  offset over ``Ts``, and ``t_s`` is a field).
* channel ``/run``, JSON ``twomass.RunStatus``: one message at the start
  (``running``) and one at the end (the final status).
* zstd-compressed chunks with CRCs, written whole from a numpy array of the
  message records (the encoding of a batch is one array operation, not one call
  per message).
* no message or chunk indexes.  A message index costs 16 bytes per message,
  uncompressed -- as much as the compressed sample itself -- and a chunk index
  without message indexes would hide the messages from indexed readers.  Without
  both, readers take their sequential path, which Foxglove and ``@mcap/core``
  both have: Foxglove loads a file without chunk indexes whole (a 21 s run is
  about 3.5 MB), and mcap's Python reader falls back to streaming.
* a summary with the schemas, channels, statistics (message counts and time
  range), and the attachment and metadata indexes, so that the metadata and
  attachments are read without reading the samples.
* a metadata record ``run`` whose values are plain strings
  (:func:`twomass.record.metadata_strings`): protocol, controller, delay,
  repetition, seed, driver, status, reason, parameters (JSON), plan (JSON),
  software version, host, start/end time, ...;
* attachments: ``controller.json``, ``config.toml``, ``plan.json``.

Format 1 (before December 2026) wrote JSON messages with message indexes, log time
from 0 and JSON-quoted metadata values; :func:`read_samples`,
:func:`read_metadata` and :func:`check_file` read both.

Sizes measured on the campaign (bytes per sample, MCAP + samples parquet):
see ``docs/design.md`` ("Run files").
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from collections import deque
from collections.abc import Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import McapReader, make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader

from .. import __version__
from ..record import (
    SAMPLE_DTYPE,
    SAMPLE_FIELDS,
    SAMPLE_SCHEMA_ENCODING,
    SAMPLE_SCHEMA_NAME,
    SAMPLE_TOPIC,
    STATUS_SCHEMA,
    STATUS_SCHEMA_NAME,
    STATUS_TOPIC,
    decode_samples,
    metadata_strings,
    metadata_values,
    sample_schema,
)
from ..status import RunStatus

__all__ = [
    "CHUNK_BYTES",
    "MAGIC",
    "SAMPLE_FIELDS",
    "SAMPLE_TOPIC",
    "FileCheck",
    "McapRunWriter",
    "RunRecords",
    "check_file",
    "file_format",
    "indexed_copy",
    "read_attachments",
    "read_metadata",
    "read_records",
    "read_samples",
    "read_status",
]

MAGIC = b"\x89MCAP0\r\n"
SAMPLE_CHANNEL, STATUS_CHANNEL = 1, 2
_SAMPLE_SCHEMA_ID, _STATUS_SCHEMA_ID = 1, 2
CHUNK_BYTES = 4 * 1024 * 1024
"""Uncompressed size at which a chunk is closed (about 45 000 samples)."""
ZSTD_LEVEL = 2
"""zstd level of the chunks: level 3 gives the same size (within 0.7 B/sample) in 1.5 times the time,
level 1 costs 2-4 B/sample more, level 9 saves under 1 B/sample at eight times the time (docs/design.md)."""

_MSG_HEADER = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
_MSG_HEADER_BYTES = _MSG_HEADER.itemsize
_RECORD_DTYPE = np.dtype(_MSG_HEADER.descr + SAMPLE_DTYPE.descr)
"""A whole sample message record of a chunk: MCAP's message header, then the protobuf message."""
_SAMPLE_RECORD_BYTES = _RECORD_DTYPE.itemsize
_SAMPLE_LENGTH = _SAMPLE_RECORD_BYTES - 9  # the record's length field: everything after opcode and length
_STATUS_HEADER = struct.Struct("<BQHIQQ")
_OLD_SCHEMA_NAME = "twomass.Sample"  # format 1: jsonschema, message encoding json

CORRUPT_FILE_ERRORS: tuple[type[Exception], ...] = (McapError, zstandard.ZstdError, ValueError, EOFError, KeyError, struct.error)
"""What reading a truncated or corrupt run file raises (mcap's CRC check raises a ValueError)."""
_UNREADABLE: tuple[type[Exception], ...] = (*CORRUPT_FILE_ERRORS, OSError)


def _compress_chunk(zstd: zstandard.ZstdCompressor, data: memoryview) -> tuple[bytes, int]:
    """A chunk's zstd payload and the CRC-32 of its uncompressed records (both release the GIL)."""
    return zstd.compress(data), zlib.crc32(data)


_COMPRESSOR: list[ThreadPoolExecutor] = []
os.register_at_fork(after_in_child=_COMPRESSOR.clear)  # a forked worker has not the parent's thread: it starts its own


def _compressor() -> ThreadPoolExecutor:
    """The thread that compresses the chunks of this process' run files (one, shared: zstd and the CRC
    release the GIL, so a chunk is compressed while the next block of samples is made and encoded)."""
    if not _COMPRESSOR:
        _COMPRESSOR.append(ThreadPoolExecutor(1, thread_name_prefix="twomass-zstd"))
    return _COMPRESSOR[0]


class McapRunWriter:
    """Streams one run into an MCAP file (the caller owns the file object).

    Chunks are compressed on a background thread (:func:`_compressor`), at most :attr:`IN_FLIGHT` at a
    time, and written in order; every other record waits for the chunks before it.  The SHA-256 of
    everything written is kept on the way (:attr:`sha256`), so the file need not be read back for it.

    Parameters
    ----------
    stream : binary file
        Written from its current position (the start of an empty file).
    chunk_bytes : int
        Uncompressed size at which a chunk is closed.
    level : int
        zstd level of the chunks.
    """

    IN_FLIGHT = 2
    """Chunks compressed at once, at most (their records are held until written: 2 x :data:`CHUNK_BYTES`)."""

    def __init__(self, stream: IO[bytes], chunk_bytes: int = CHUNK_BYTES, level: int = ZSTD_LEVEL) -> None:
        self._out = stream
        self._sha = hashlib.sha256()
        self._rb = RecordBuilder()
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._chunk_bytes = chunk_bytes
        self._pending: list[np.ndarray | bytes] = []
        self._pending_size = 0
        self._pending_times: list[tuple[int, int]] = []
        self._inflight: deque[tuple[Future[tuple[bytes, int]], int, int, int]] = deque()
        self._schemas = [
            Schema(id=_SAMPLE_SCHEMA_ID, name=SAMPLE_SCHEMA_NAME, encoding=SAMPLE_SCHEMA_ENCODING, data=sample_schema()),
            Schema(id=_STATUS_SCHEMA_ID, name=STATUS_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(STATUS_SCHEMA).encode()),
        ]
        self._channels = [
            Channel(id=SAMPLE_CHANNEL, schema_id=_SAMPLE_SCHEMA_ID, topic=SAMPLE_TOPIC, message_encoding=SAMPLE_SCHEMA_ENCODING,
                    metadata={"units": "SI (suffix of each field)"}),
            Channel(id=STATUS_CHANNEL, schema_id=_STATUS_SCHEMA_ID, topic=STATUS_TOPIC, message_encoding="json", metadata={}),
        ]
        self._counts = {SAMPLE_CHANNEL: 0, STATUS_CHANNEL: 0}
        self._time_range: tuple[int, int] | None = None
        self._chunks = 0
        self._attachments: list[AttachmentIndex] = []
        self._metadata: list[MetadataIndex] = []
        self._write(MAGIC)
        Header(profile="", library=f"twomass {__version__}").write(self._rb)
        for rec in (*self._schemas, *self._channels):
            rec.write(self._rb)
        self._flush()

    @property
    def count(self) -> int:
        """Samples written so far."""
        return self._counts[SAMPLE_CHANNEL]

    @property
    def sha256(self) -> str:
        """SHA-256 (hex) of the bytes written so far: of the whole file once :meth:`finish` returned."""
        return self._sha.hexdigest()

    def _write(self, data: bytes | memoryview) -> None:
        self._out.write(data)
        self._sha.update(data)

    def _flush(self) -> None:
        self._write(self._rb.end())

    def _queue(self, data: np.ndarray | bytes, lo: int, hi: int, channel: int, n: int) -> None:
        self._pending.append(data)
        self._pending_size += len(data) if isinstance(data, bytes) else data.nbytes
        self._pending_times.append((lo, hi))
        self._counts[channel] += n
        if self._pending_size >= self._chunk_bytes:
            self._write_chunk()

    def write_samples(self, cols: Mapping[str, np.ndarray], log_ns: np.ndarray, publish_ns: int) -> None:
        """Append samples.

        Parameters
        ----------
        cols : mapping
            The arrays of :data:`~twomass.record.SAMPLE_FIELDS`, one length.
        log_ns : numpy.ndarray
            Each sample's log time [ns since the epoch, UTC].
        publish_ns : int
            When the driver handed these samples over [ns since the epoch, UTC].
        """
        n = len(log_ns)
        if n == 0:
            return
        rec = np.empty(n, dtype=_RECORD_DTYPE)
        rec["opcode"] = Opcode.MESSAGE
        rec["length"] = _SAMPLE_LENGTH
        rec["channel"] = SAMPLE_CHANNEL
        rec["sequence"] = 0
        rec["log_time"] = log_ns
        rec["publish_time"] = publish_ns
        for i, name in enumerate(SAMPLE_FIELDS, start=1):
            rec[f"tag_{name}"] = (i << 3) | 1
            rec[name] = cols[name]
        log = np.asarray(log_ns, dtype=np.int64)
        self._queue(rec.view(np.uint8), int(log.min()), int(log.max()), SAMPLE_CHANNEL, n)

    def write_status(self, log_ns: int, data: bytes) -> None:
        """Append one ``/run`` status message (JSON) logged at ``log_ns``."""
        head = _STATUS_HEADER.pack(Opcode.MESSAGE, 22 + len(data), STATUS_CHANNEL, 0, log_ns, log_ns)
        self._queue(head + data, log_ns, log_ns, STATUS_CHANNEL, 1)

    def _write_chunk(self) -> None:
        """Hand the pending records to the compressor as one chunk (written in order by :meth:`_drain`)."""
        if not self._pending:
            return
        parts = [np.frombuffer(p, dtype=np.uint8) if isinstance(p, bytes) else p for p in self._pending]
        data = (parts[0] if len(parts) == 1 else np.concatenate(parts)).data  # one copy at most
        lo = min(t[0] for t in self._pending_times)
        hi = max(t[1] for t in self._pending_times)
        self._pending, self._pending_size, self._pending_times = [], 0, []
        self._drain(keep=self.IN_FLIGHT - 1)
        self._inflight.append((_compressor().submit(_compress_chunk, self._zstd, data), lo, hi, len(data)))

    def _drain(self, keep: int = 0) -> None:
        """Write the compressed chunks in order until at most ``keep`` are left in flight."""
        while len(self._inflight) > keep:
            fut, lo, hi, size = self._inflight.popleft()
            compressed, crc = fut.result()
            Chunk(compression="zstd", data=compressed, message_start_time=lo, message_end_time=hi,
                  uncompressed_crc=crc, uncompressed_size=size).write(self._rb)
            self._flush()
            self._chunks += 1
            self._time_range = (lo, hi) if self._time_range is None else (min(lo, self._time_range[0]), max(hi, self._time_range[1]))

    def _close_chunks(self) -> None:
        """Every record queued so far, in the file: before any record that is not a message."""
        self._write_chunk()
        self._drain()

    def add_attachment(self, name: str, media_type: str, data: bytes, time_ns: int = 0) -> None:
        """Store a file (the controller, the configuration, the plan) in the run file."""
        self._close_chunks()
        offset = self._out.tell()
        Attachment(create_time=time_ns, log_time=time_ns, name=name, media_type=media_type, data=data).write(self._rb)
        length = self._rb.count
        self._flush()
        self._attachments.append(AttachmentIndex(offset=offset, length=length, log_time=time_ns, create_time=time_ns,
                                                 data_size=len(data), name=name, media_type=media_type))

    def finish(self, metadata: Mapping[str, Any]) -> None:
        """Write the last chunk, the ``run`` metadata record (plain strings), the summary and the footer."""
        self._close_chunks()
        offset = self._out.tell()
        Metadata(name="run", metadata=metadata_strings(metadata)).write(self._rb)
        self._metadata.append(MetadataIndex(offset=offset, length=self._rb.count, name="run"))
        DataEnd(data_section_crc=0).write(self._rb)
        self._flush()
        summary_start = self._out.tell()
        sb = RecordBuilder()
        groups: list[SummaryOffset] = []
        lo, hi = self._time_range or (0, 0)
        stats = Statistics(message_count=sum(self._counts.values()), schema_count=len(self._schemas), channel_count=len(self._channels),
                           attachment_count=len(self._attachments), metadata_count=len(self._metadata), chunk_count=self._chunks,
                           message_start_time=lo, message_end_time=hi, channel_message_counts=dict(self._counts))
        for opcode, records in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels), (Opcode.STATISTICS, [stats]),
                                (Opcode.ATTACHMENT_INDEX, self._attachments), (Opcode.METADATA_INDEX, self._metadata)):
            if records:
                start = sb.count
                for rec in records:
                    rec.write(sb)
                groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=sb.count - start))
        offsets_start = summary_start + sb.count
        for g in groups:
            g.write(sb)
        summary = sb.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start), zlib.crc32(summary))
        self._write(summary)
        Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(self._rb)
        self._flush()
        self._write(MAGIC)


# ---------------------------------------------------------------------------- reading
def _open_reader(path: Path) -> tuple[BinaryIO, McapReader]:
    """The open file and its MCAP reader (CRCs validated); the caller closes the file."""
    f = open(path, "rb")  # noqa: SIM115  # handed to the caller, who closes it
    try:
        return f, make_reader(f, validate_crcs=True)
    except BaseException:
        f.close()
        raise


def _format(reader: McapReader) -> int:
    """2 for protobuf samples, 1 for the JSON samples of format 1."""
    summary = reader.get_summary()
    if summary is None:
        raise McapError("no summary section")
    for sc in summary.schemas.values():
        if sc.name == SAMPLE_SCHEMA_NAME and sc.encoding == SAMPLE_SCHEMA_ENCODING:
            return 2
        if sc.name == _OLD_SCHEMA_NAME and sc.encoding == "jsonschema":
            return 1
    raise McapError("no twomass.Sample schema")


def read_metadata(path: Path) -> dict[str, Any]:
    """The ``run`` metadata record, values decoded (numbers as numbers, the parameters as a dict)."""
    f, reader = _open_reader(path)
    with f:
        fmt = _format(reader)
        for rec in reader.iter_metadata():
            if rec.name == "run":
                if fmt == 1:
                    return {k: json.loads(v) for k, v in rec.metadata.items()}
                return metadata_values(rec.metadata)
    raise McapError(f"{path.name}: no run metadata record")


def read_attachments(path: Path) -> dict[str, bytes]:
    """Every attachment of a run file by name."""
    f, reader = _open_reader(path)
    with f:
        return {a.name: a.data for a in reader.iter_attachments()}


def _chunk_messages(data: bytes) -> Iterator[tuple[int, np.ndarray, bytes]]:
    """The message records of one decompressed chunk: ``(channel, log times [ns], payload)``.

    A run of consecutive sample records comes out as one item holding their
    :data:`~twomass.record.SAMPLE_DTYPE` bytes and one log time per message,
    found with one numpy comparison instead of one Python step per record; any
    other message comes out alone.

    Raises
    ------
    McapError
        If a record is truncated.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    pos, end = 0, len(data)
    while pos < end:
        if end - pos < 9:
            raise McapError("truncated record in chunk")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == Opcode.MESSAGE and length == _SAMPLE_LENGTH and end - pos >= _SAMPLE_RECORD_BYTES:
            m = (end - pos) // _SAMPLE_RECORD_BYTES
            recs = buf[pos:pos + m * _SAMPLE_RECORD_BYTES].view(_RECORD_DTYPE)
            ok = (recs["opcode"] == Opcode.MESSAGE) & (recs["length"] == _SAMPLE_LENGTH) & (recs["channel"] == SAMPLE_CHANNEL)
            run = int(m if ok.all() else np.argmin(ok))
            if run:
                payload = buf[pos:pos + run * _SAMPLE_RECORD_BYTES].reshape(run, _SAMPLE_RECORD_BYTES)[:, _MSG_HEADER_BYTES:].tobytes()
                yield SAMPLE_CHANNEL, recs["log_time"][:run].astype(np.int64), payload
                pos += run * _SAMPLE_RECORD_BYTES
                continue
        if end - pos < 9 + length or length < 22:
            raise McapError("truncated record in chunk")
        if opcode == Opcode.MESSAGE:
            channel, _seq, log_time, _pub = struct.unpack_from("<HIQQ", data, pos + 9)
            yield channel, np.array([log_time], dtype=np.int64), data[pos + 9 + 22:pos + 9 + length]
        pos += 9 + length


def _decompress(chunk: Chunk, dctx: zstandard.ZstdDecompressor) -> bytes:
    if chunk.compression == "zstd":
        data = dctx.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"unexpected chunk compression '{chunk.compression}'")
    if len(data) != chunk.uncompressed_size:
        raise McapError("chunk size mismatch")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError("chunk CRC mismatch")
    return data


@dataclass(frozen=True)
class RunRecords:
    """The messages of a run file: samples (by field), their log times, and the status messages."""

    samples: dict[str, np.ndarray]
    log_ns: np.ndarray
    status: list[dict[str, Any]]
    records: int
    """Every record read, chunked or not (for the check against the statistics)."""


def read_records(path: Path) -> RunRecords:
    """Read every message of a format-2 run file, in file order, with chunk CRCs checked.

    Raises
    ------
    McapError, zstandard.ZstdError, ValueError, OSError
        If the file is truncated, corrupt or holds sample messages of another layout.
    """
    dctx = zstandard.ZstdDecompressor()
    parts: list[bytes] = []
    times: list[np.ndarray] = []
    status: list[dict[str, Any]] = []
    messages = 0
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if not isinstance(rec, Chunk):
                continue
            for channel, log_ns, payload in _chunk_messages(_decompress(rec, dctx)):
                messages += len(log_ns)
                if channel == SAMPLE_CHANNEL:
                    parts.append(payload)
                    times.append(log_ns)
                elif channel == STATUS_CHANNEL:
                    status.append(json.loads(payload))
    blob = b"".join(parts)
    cols = decode_samples(blob) if blob else {name: np.zeros(0) for name in SAMPLE_FIELDS}
    log = np.concatenate(times) if times else np.zeros(0, dtype=np.int64)
    return RunRecords(cols, log, status, messages)


def indexed_copy(src: BinaryIO, out: IO[bytes]) -> int:
    """Write the run file read from ``src`` again with chunk and message indexes, for readers that seek.

    A run file has no indexes (see the module's docstring): Foxglove loads such a file whole before it
    shows it, and seeking readers stream it.  The copy holds the same schemas, channels, messages (in their
    order, with their log and publish times, sequence and payload bytes), attachments and metadata, in zstd
    chunks with a message index per channel and a chunk index per chunk -- what Foxglove and
    ``mcap.reader.SeekingReader`` use to read a time range without reading the rest.  It is written with
    mcap's own writer (``mcap.writer.Writer``, :class:`~mcap.writer.IndexType` ``ALL``), which places the
    attachments and metadata where it writes them and numbers schemas and channels in their order.

    What was copied is checked against the source's own statistics record (messages per channel,
    schemas, channels, attachments, metadata): a record the stream could not recognise (a damaged opcode)
    is not dropped silently.

    Parameters
    ----------
    src : binary stream
        A run file of the archive (format 1 or 2), at its start.
    out : binary stream
        Where the copy goes.

    Returns
    -------
    int
        The messages copied.

    Raises
    ------
    McapError
        If ``src`` is truncated or corrupt (CRCs are checked), refers to a schema or channel it does not
        hold, or holds other than its statistics say.
    OSError
        If a file cannot be read or written.
    """
    from mcap.records import Message
    from mcap.writer import CompressionType, IndexType, Writer

    w = Writer(out, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    counts: dict[int, int] = {}
    attachments = metadata = 0
    stats: Statistics | None = None
    started = False

    def corrupt(what: str) -> McapError:
        return McapError(f"unreadable MCAP ({what})")

    for rec in _records(src):
        if isinstance(rec, Header):
            w.start(rec.profile, rec.library)
            started = True
        elif not started:
            raise corrupt(f"a {type(rec).__name__} record before the header")
        elif isinstance(rec, Schema):
            if rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            if rec.schema_id != 0 and rec.schema_id not in schemas:
                raise corrupt(f"channel {rec.topic} names schema {rec.schema_id}, which the file does not hold")
            if rec.id not in channels:
                channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), dict(rec.metadata))
        elif isinstance(rec, Message):
            if rec.channel_id not in channels:
                raise corrupt(f"a message on channel {rec.channel_id}, which the file does not hold")
            w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
        elif isinstance(rec, Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            attachments += 1
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))
            metadata += 1
        elif isinstance(rec, Statistics):
            stats = rec
    if not started:
        raise corrupt("no header")
    if stats is None:
        raise corrupt("no statistics record")
    copied = (dict(sorted(counts.items())), len(schemas), len(channels), attachments, metadata)
    said = ({k: v for k, v in sorted(stats.channel_message_counts.items()) if v}, stats.schema_count, stats.channel_count,
            stats.attachment_count, stats.metadata_count)
    if copied != said:
        raise corrupt(f"read messages per channel, schemas, channels, attachments, metadata {copied}; its statistics say {said}")
    w.finish()
    return sum(counts.values())


def _records(f: BinaryIO) -> Iterator[Any]:
    """Every record of an MCAP stream, chunks opened, CRCs checked; a corrupt stream raises McapError."""
    try:
        yield from StreamReader(f, validate_crcs=True).records
    except CORRUPT_FILE_ERRORS as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise McapError(f"unreadable MCAP ({type(exc).__name__}: {text})") from None


def file_format(path: Path) -> int:
    """The run file's format: 2 (protobuf samples) or 1 (JSON samples)."""
    f, reader = _open_reader(path)
    with f:
        return _format(reader)


def read_samples(path: Path) -> dict[str, np.ndarray]:
    """Decode every sample message (the parquet copy is the fast path): the fields of
    :data:`~twomass.record.SAMPLE_FIELDS`, NaN where a sample holds none."""
    if file_format(path) == 2:
        return read_records(path).samples
    f, reader = _open_reader(path)
    rows: list[dict] = []
    with f:
        for _, _, msg in reader.iter_messages(topics=[SAMPLE_TOPIC]):
            rows.append(json.loads(msg.data))
    return {name: np.array([np.nan if r.get(name) is None else r[name] for r in rows], dtype=float) for name in SAMPLE_FIELDS}


def read_status(path: Path) -> list[dict[str, Any]]:
    """The ``/run`` status messages of a run file, in order (none in format 1)."""
    return read_records(path).status if file_format(path) == 2 else []


@dataclass(frozen=True)
class FileCheck:
    """Result of checking one MCAP file: ``messages`` counts the sample messages."""

    ok: bool
    problem: str
    messages: int
    metadata: dict[str, Any] | None


def _check_v1(path: Path, deep: bool) -> tuple[str, int]:
    """Format 1: count the messages from the message indexes; with ``deep`` decode every one."""
    messages = 0
    dctx = zstandard.ZstdDecompressor()
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(rec, Chunk):
                _decompress(rec, dctx)
            elif isinstance(rec, MessageIndex):
                messages += len(rec.records)
    if deep:
        fd, reader = _open_reader(path)
        required = set(SAMPLE_FIELDS) - {"x1_m"}
        n = 0
        with fd:
            for _, _, msg in reader.iter_messages(topics=[SAMPLE_TOPIC]):
                if not required <= json.loads(msg.data).keys():
                    return f"message {n} lacks required fields", n
                n += 1
        if n != messages:
            return f"decoded {n} messages, indexes count {messages}", n
    return "", messages


def _check_v2(path: Path, reader: McapReader, deep: bool) -> tuple[str, int]:
    """Format 2: read every record; the counts and time range must match the statistics."""
    recs = read_records(path)
    summary = reader.get_summary()
    stats = summary.statistics if summary is not None else None
    n = len(recs.log_ns)
    if stats is None:
        return "no statistics record", n
    if stats.message_count != recs.records:
        return f"{recs.records} messages in the chunks, statistics say {stats.message_count}", n
    if stats.channel_message_counts.get(SAMPLE_CHANNEL, 0) != n:
        return f"{n} sample messages, statistics say {stats.channel_message_counts.get(SAMPLE_CHANNEL, 0)}", n
    if deep and n > 1:
        step = np.diff(recs.log_ns)
        if not (step > 0).all() or not (step == step[0]).all():
            return "sample log times are not one period apart", n
        if not recs.status or recs.status[-1].get("status") == RunStatus.RUNNING:
            return "no final status message", n
    return "", n


def check_file(path: Path, deep: bool = False) -> FileCheck:
    """Read a run file completely: every record, the chunk CRCs (decompressing each
    chunk), the summary's schema and statistics, the message count and the metadata record.

    With ``deep=True`` the samples' log times (one period apart) and the final
    status message are checked too (format 1: every message decoded for the
    schema's required fields).
    """
    messages = 0
    try:
        fs, reader = _open_reader(path)
        with fs:
            summary = reader.get_summary()
            if summary is None:
                return FileCheck(False, "no summary section", 0, None)
            if not any(ch.topic == SAMPLE_TOPIC for ch in summary.channels.values()):
                return FileCheck(False, "sample channel missing", 0, None)
            try:
                fmt = _format(reader)
            except McapError:
                return FileCheck(False, "sample schema missing", 0, None)
            problem, messages = _check_v1(path, deep) if fmt == 1 else _check_v2(path, reader, deep)
        meta = read_metadata(path)
        return FileCheck(not problem, problem, messages, meta)
    except _UNREADABLE as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return FileCheck(False, f"unreadable MCAP ({type(exc).__name__}: {text})", messages, None)
