"""The archive on disk: a directory of immutable runs, readable without twomass.

Layout::

    <root>/twomass-archive.json                 marker and format version
    <root>/runs/<run_id>.mcap                   one MCAP file per run (immutable)
    <root>/runs/.<run_id>.mcap.partial          a run being written (flock-ed by its writer)
    <root>/samples/protocol=<p>/controller=<c>/<run_id>.parquet   samples, hive-partitioned
    <root>/index/runs.parquet                   the run index, one row per finished run
    <root>/index/<table>.parquet                further tables (metrics)
    <root>/.lock                                serialises index updates between processes
    <root>/.claims/<hash>.claim                 a plan a campaign is running (flock-ed by it; see claims.py)

A run is *finished* once its index row exists: the commit.  A writer holds an
exclusive ``flock`` on its MCAP from its creation (under the archive's lock)
until after its commit.  It flushes the MCAP, writes the samples whole, and
then, under the archive's lock, appends its index row and renames the MCAP
into place.  Aborted and failed runs are finished too, with their status,
reason and partial samples.  A leftover of a killed write is what a writer
leaves before its commit: the temporary ``.partial`` files, and samples or a
damaged MCAP without an index row.  ``verify`` lists leftovers, ``gc`` removes
them under the archive's lock (so never a file of a run whose writer may still
commit).  A writer killed between its index row and the rename leaves a
committed run whose MCAP still has its temporary name: ``gc`` and the next
writer complete the rename.  So a *complete* MCAP at its final name without an
index row is damage (its index row was deleted or lost): ``verify`` reports it
and ``gc`` keeps it.  A new archive starts with an empty index, so a missing or
unreadable index is always damage: ``verify`` reports it, ``gc`` and writers
refuse to work on it.  An archive never lies inside another archive's managed
files (:func:`enclosing_archive`).

Every parquet file is written with page checksums; ``verify`` reads each one
completely with checksum verification (files written without checksums are
still read, just without that check), and checks that its footer is the one
its content gives (:func:`encoding_problem`: the footer has no checksum).

This module holds the names and formats of that layout (:class:`Layout`, the
schemas, the marker) and the parquet helpers every other module of the archive
reads and writes with.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..files import atomic_write, atomic_write_bytes
from .ids import check_name

__all__ = [
    "CLAIMS",
    "FORMAT_VERSION",
    "INDEX_REL",
    "INDEX_SCHEMA",
    "LOCK",
    "MARKER",
    "PARQUET_ERRORS",
    "READABLE_FORMATS",
    "SAMPLES_ENCODING",
    "SAMPLES_FILE_SCHEMA",
    "SAMPLE_COLUMNS",
    "TEMPORARY_KINDS",
    "VERIFY_HINT",
    "Layout",
    "enclosing_archive",
    "encoding_problem",
    "mcap_rel",
    "parse_utc",
    "partial_path",
    "read_parquet",
    "reason",
    "resolved",
    "samples_rel",
    "samples_table",
    "utc_from_ns",
    "utc_now",
    "write_marker",
    "write_parquet",
]

FORMAT_VERSION = 2
"""The archive format this version of twomass writes (the marker's ``format``).

Format 2 (December 2026) stores runs as protobuf MCAP files with wall-clock log
times and plain-string metadata, samples byte-stream split, and timestamps in the
index as timestamps.  Format 1 archives are read as they are; the first write
into one raises its marker to 2 (its old runs stay as they are and still read:
see :mod:`twomass.archive.mcapio`).
"""
READABLE_FORMATS = (1, 2)
"""The archive formats this version reads."""
MARKER = "twomass-archive.json"
"""The marker file at the root: it makes a directory an archive and names its format."""
LOCK = ".lock"
"""The lock file at the root, flock-ed while the index or a table is updated."""
CLAIMS = ".claims"
"""The directory of plan claims at the root (:mod:`twomass.archive.claims`)."""
RUNS, SAMPLES, INDEX = "runs", "samples", "index"
INDEX_REL = f"{INDEX}/runs.parquet"
"""The run index, relative to the root."""
VERIFY_HINT = "run `twomass archive verify`"
"""What error messages about damaged files suggest."""

INDEX_SCHEMA = pa.schema([
    ("run_id", pa.string()),
    ("protocol", pa.string()),
    ("controller", pa.string()),
    ("delay_factor", pa.float64()),
    ("tau_s", pa.float64()),
    ("repetition", pa.int64()),
    ("seed", pa.int64()),
    ("driver", pa.string()),
    ("status", pa.string()),
    ("reason", pa.string()),
    ("samples", pa.int64()),
    ("Ts_s", pa.float64()),
    ("eval_start_s", pa.float64()),
    ("eval_stop_s", pa.float64()),
    ("mcap", pa.string()),
    ("samples_file", pa.string()),
    ("sha256", pa.string()),
    ("started_utc", pa.timestamp("us", tz="UTC")),
    ("finished_utc", pa.timestamp("us", tz="UTC")),
    ("config_digest", pa.string()),
    ("plan_key", pa.string()),
    ("software_version", pa.string()),
    ("host", pa.string()),
])

SAMPLE_COLUMNS = ("k", "t_s", "r_m", "y_m", "u_V", "u_ff_V", "d_V", "x1_m")
SAMPLES_FILE_SCHEMA = pa.schema([("run_id", pa.dictionary(pa.int32(), pa.string())), ("k", pa.int64())]
                                + [(c, pa.float64()) for c in SAMPLE_COLUMNS[1:]])
"""Schema of a samples parquet file: the run id (dictionary-encoded) and :data:`SAMPLE_COLUMNS`."""
SAMPLES_ENCODING = {"k": "DELTA_BINARY_PACKED", **dict.fromkeys(SAMPLE_COLUMNS[1:], "BYTE_STREAM_SPLIT")}
"""How a samples file encodes its columns: the sample index as deltas, the float64 values byte-stream
split (each of the eight bytes of a value in its own stream, which zstd then compresses well); exact,
and 18 (tracking) to 23 (disturbance) bytes per sample against 39 with the defaults."""

TEMPORARY_KINDS = ("partial", "samples_partial")
"""The kinds of :meth:`Layout.run_files` that are temporary files of a writer."""

PARQUET_ERRORS = (OSError, pa.ArrowException, ValueError, TypeError, KeyError)
"""What reading a missing, truncated or corrupt parquet file raises."""


# ---------------------------------------------------------------------------- names
def partial_path(path: Path) -> Path:
    """The temporary file ``path`` is written to before its rename: ``.<name>.partial`` next to it."""
    return path.with_name(f".{path.name}.partial")


def resolved(path: str | Path) -> Path:
    """``path`` absolute, with ``~``, symbolic links and ``..`` resolved as far as they resolve (a loop is left as it is)."""
    p = Path(path).expanduser()
    try:
        return p.resolve(strict=False)
    except (OSError, RuntimeError):  # a symbolic link loop
        return Path(os.path.abspath(p))


def mcap_rel(run_id: str) -> str:
    """A run's MCAP file, relative to the root (the index's ``mcap`` column)."""
    return f"{RUNS}/{run_id}.mcap"


def samples_rel(protocol: str, controller: str, run_id: str) -> str:
    """A run's samples file, relative to the root (the index's ``samples_file`` column)."""
    return f"{SAMPLES}/protocol={protocol}/controller={controller}/{run_id}.parquet"


class Layout:
    """The paths of an archive rooted at ``root`` (nothing is read or created).

    Parameters
    ----------
    root : Path
        The archive's directory.
    """

    def __init__(self, root: Path) -> None:
        self.root = root

    @property
    def runs_dir(self) -> Path:
        """``runs/``: the MCAP files."""
        return self.root / RUNS

    @property
    def samples_dir(self) -> Path:
        """``samples/``: the samples parquet files, hive-partitioned by protocol and controller."""
        return self.root / SAMPLES

    @property
    def index_dir(self) -> Path:
        """``index/``: the run index and further tables."""
        return self.root / INDEX

    @property
    def index_path(self) -> Path:
        """``index/runs.parquet``: the run index."""
        return self.root / INDEX_REL

    @property
    def marker_path(self) -> Path:
        """The marker file."""
        return self.root / MARKER

    @property
    def lock_path(self) -> Path:
        """The lock file."""
        return self.root / LOCK

    @property
    def claims_dir(self) -> Path:
        """``.claims/``: the plans campaigns are running (see :mod:`twomass.archive.claims`)."""
        return self.root / CLAIMS

    def table_path(self, name: str) -> Path:
        """The file of the further table ``name`` (checked to be a plain name).

        Raises
        ------
        InputError
            If ``name`` is not a valid table name.
        """
        check_name("table", name)
        return self.index_dir / f"{name}.parquet"

    def run_file(self, run_id: str) -> Path:
        """A run's final MCAP file."""
        return self.root / mcap_rel(run_id)

    def samples_file(self, protocol: str, controller: str, run_id: str) -> Path:
        """A run's samples parquet file."""
        return self.root / samples_rel(protocol, controller, run_id)

    def managed(self) -> list[tuple[Path, str]]:
        """The paths the archive owns, each with what it is."""
        return [(self.runs_dir, f"run files ({RUNS}/)"), (self.samples_dir, f"samples ({SAMPLES}/)"),
                (self.index_dir, f"index tables ({INDEX}/)"), (self.marker_path, f"marker file ({MARKER})"),
                (partial_path(self.marker_path), f"marker file ({MARKER})"), (self.lock_path, f"lock file ({LOCK})"),
                (self.claims_dir, f"plan claims ({CLAIMS}/)")]

    def managed_part(self, path: str | Path) -> str | None:
        """What of the archive's managed files ``path`` is or lies in (see :meth:`managed`), or None.

        Symbolic links and ``..`` are resolved before the comparison.

        Parameters
        ----------
        path : str or Path
            Any path (it need not exist).

        Returns
        -------
        str or None
            E.g. ``"index tables (index/)"``.
        """
        target = resolved(path)
        for managed, what in self.managed():
            m = resolved(managed)
            if target == m or m in target.parents:
                return what
        return None

    def final_mcaps(self) -> list[Path]:
        """The final (renamed) MCAP files in ``runs/``, sorted."""
        if not self.runs_dir.is_dir():
            return []
        return sorted(p for p in self.runs_dir.iterdir() if p.name.endswith(".mcap") and not p.name.startswith("."))

    def run_files(self) -> dict[str, dict[str, Path]]:
        """Every file on disk that belongs to some run id, by kind.

        Returns
        -------
        dict
            ``run_id -> {kind: path}`` with the kinds ``mcap``, ``partial`` (the
            MCAP being written), ``samples`` and ``samples_partial``.
        """
        found: dict[str, dict[str, Path]] = {}
        if self.runs_dir.is_dir():
            for p in self.runs_dir.iterdir():
                name = p.name
                if name.endswith(".mcap.partial") and name.startswith("."):
                    found.setdefault(name[1:-len(".mcap.partial")], {})["partial"] = p
                elif name.endswith(".mcap"):
                    found.setdefault(name[:-len(".mcap")], {})["mcap"] = p
        if self.samples_dir.is_dir():
            for p in self.samples_dir.glob("*/*/*"):
                name = p.name
                if name.endswith(".parquet.partial") and name.startswith("."):
                    found.setdefault(name[1:-len(".parquet.partial")], {})["samples_partial"] = p
                elif name.endswith(".parquet"):
                    found.setdefault(name[:-len(".parquet")], {})["samples"] = p
        return found


def enclosing_archive(path: str | Path) -> tuple[Path, str] | None:
    """The archive whose managed files ``path`` is or lies in, if any: a place nothing else may be put.

    Every ancestor of ``path`` (symbolic links and ``..`` resolved) that holds an
    archive marker is asked (:meth:`Layout.managed_part`).

    Parameters
    ----------
    path : str or Path
        Any path (it need not exist).

    Returns
    -------
    tuple or None
        ``(archive root, what)``, e.g. ``(Path("A"), "run files (runs/)")``.
    """
    target = resolved(path)
    for parent in target.parents:
        try:
            is_archive = (parent / MARKER).is_file()
        except OSError:  # an unreadable or too long name: not an archive we can see
            continue
        if is_archive:
            what = Layout(parent).managed_part(target)
            if what is not None:
                return parent, what
    return None


# ---------------------------------------------------------------------------- formats
def utc_now() -> str:
    """The current UTC time as ISO 8601 to the microsecond: the archive's timestamps."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def parse_utc(text: str | datetime) -> datetime:
    """An archive timestamp (ISO 8601, see :func:`utc_now`) as an aware UTC datetime.

    Raises
    ------
    ValueError
        If ``text`` is not an ISO 8601 time.
    """
    t = text if isinstance(text, datetime) else datetime.fromisoformat(str(text))
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def utc_from_ns(ns: int) -> str:
    """A time [ns since the epoch] as ISO 8601 UTC to the microsecond (see :func:`utc_now`)."""
    return datetime.fromtimestamp(ns // 10**9, UTC).replace(microsecond=(ns // 1000) % 10**6).isoformat(timespec="microseconds")


def reason(exc: BaseException) -> str:
    """The first line of an exception's message (or its type when it has none)."""
    text = str(getattr(exc, "strerror", None) or exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def write_marker(layout: Layout) -> None:
    """Write the marker file (format version, creation time, software), whole or not at all."""
    doc = {"format": FORMAT_VERSION, "created_utc": utc_now(), "software": f"twomass {__version__}"}
    atomic_write_bytes(layout.marker_path, json.dumps(doc).encode(), tmp=partial_path(layout.marker_path))


def read_parquet(path: Path | bytes, columns: list[str] | None = None) -> pa.Table:
    """Read a parquet file completely, verifying page checksums where the file has them.

    Parameters
    ----------
    path : Path or bytes
        The file, or its content.
    columns : list of str, optional
        Only these columns.

    Returns
    -------
    pyarrow.Table

    Raises
    ------
    OSError, pyarrow.ArrowException, ValueError
        When the file is missing, truncated, corrupt, fails a checksum or lacks one of ``columns``.
    """
    # ParquetFile, not pq.read_table: that would import pyarrow.dataset and pandas
    with pq.ParquetFile(io.BytesIO(path) if isinstance(path, bytes) else path, page_checksum_verification=True) as f:
        if columns is not None:  # ParquetFile.read silently leaves out the columns a file lacks
            missing = [c for c in columns if c not in f.schema_arrow.names]
            if missing:
                raise ValueError(f"no column {', '.join(missing)} in the file")
        return f.read(columns=columns)


def write_parquet(table: pa.Table, path: Path, column_encoding: Mapping[str, str] | None = None) -> None:
    """Write ``table`` to ``path`` (zstd, page checksums), whole or not at all.

    The content goes to ``.<name>.partial`` first (see :func:`partial_path`), so
    that ``gc`` recognises the remains of a killed write.

    Parameters
    ----------
    table : pyarrow.Table
        The content.
    path : Path
        The file to create or replace.
    column_encoding : mapping, optional
        Parquet encodings by column (those columns are not dictionary-encoded),
        e.g. :data:`SAMPLES_ENCODING`.
    """
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            _encode(table, f, column_encoding)

    atomic_write(path, write, tmp=partial_path(path))


def _encode(table: pa.Table, sink: Any, column_encoding: Mapping[str, str] | None = None, checksums: bool = True) -> None:
    """Encode ``table`` as parquet into ``sink`` the way the archive writes its files: the one home of the options."""
    enc = {c: e for c, e in (column_encoding or {}).items() if c in table.column_names}
    options: dict = {"column_encoding": enc, "use_dictionary": [c for c in table.column_names if c not in enc]} if enc else {}
    pq.write_table(table, sink, compression="zstd", write_page_checksum=checksums, **options)


_WRITER: list[str] = []  # this pyarrow's parquet ``created_by``, found once


def _writer() -> str:
    """The ``created_by`` this pyarrow writes into a parquet footer."""
    if not _WRITER:
        buf = io.BytesIO()
        pq.write_table(pa.table({"x": pa.array([0])}), buf)
        _WRITER.append(str(pq.ParquetFile(io.BytesIO(buf.getvalue())).metadata.created_by))
    return _WRITER[0]


def encoding_problem(data: bytes, table: pa.Table, column_encodings: tuple[Mapping[str, str] | None, ...] = (None,)) -> str | None:
    """Check that a parquet file is exactly the archive's encoding of its content: its footer too.

    A parquet footer (schema, statistics, offsets, the Arrow schema) carries no
    checksum, and a reader does not need all of it: a damaged footer may read
    back as the same table, and mislead a reader that filters by the statistics.
    Encoding is deterministic, so a file written by the archive is byte for byte
    the encoding of the table it reads back as, with the archive's options (with
    or without page checksums).  A file written by another parquet writer
    (another pyarrow version) or with another compression than the archive's
    (rewritten by another program) cannot be judged so and passes: its content
    is checked elsewhere.

    Parameters
    ----------
    data : bytes
        The file's content (read once: a file replaced meanwhile is not compared with another version).
    table : pyarrow.Table
        ``data`` read completely (:func:`read_parquet`).
    column_encodings : tuple of mapping
        The column encodings the archive writes (or wrote) such a file with, e.g.
        ``(SAMPLES_ENCODING, None)``; the first is tried first.

    Returns
    -------
    str or None
        What is wrong, or None.

    Raises
    ------
    OSError, pyarrow.ArrowException
        If ``data`` is not parquet.
    """
    md = pq.ParquetFile(io.BytesIO(data)).metadata
    codecs = {md.row_group(g).column(c).compression for g in range(md.num_row_groups) for c in range(md.num_columns)}
    if md.created_by != _writer() or not codecs <= {"ZSTD"}:
        return None
    for enc in column_encodings:
        for checksums in (True, False):
            buf = io.BytesIO()
            _encode(table, buf, enc, checksums)
            if buf.getvalue() == data:
                return None
    return "its footer does not match its content (damaged, or rewritten by another program)"


def samples_table(run_id: str, cols: Mapping[str, np.ndarray]) -> pa.Table:
    """A run's samples as the table of its samples file (:data:`SAMPLES_FILE_SCHEMA`).

    Parameters
    ----------
    run_id : str
        The run.
    cols : mapping
        Every column of :data:`SAMPLE_COLUMNS`, all of one length.

    Returns
    -------
    pyarrow.Table
    """
    n = len(cols["k"])
    run_col = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([run_id]))
    return pa.Table.from_arrays([run_col] + [pa.array(cols[c]) for c in SAMPLE_COLUMNS], schema=SAMPLES_FILE_SCHEMA)
