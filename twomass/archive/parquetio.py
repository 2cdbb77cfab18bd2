"""Parquet files the archive's way: zstd, page checksums, written whole or not at all, and checked to the footer."""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..files import atomic_write
from .layout import partial_path

__all__ = ["PARQUET_ERRORS", "encode_parquet", "encoding_problem", "read_parquet", "write_encoded", "write_parquet"]

PARQUET_ERRORS = (OSError, pa.ArrowException, ValueError, TypeError, KeyError)
"""What reading a missing, truncated or corrupt parquet file raises."""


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


def encode_parquet(table: pa.Table, column_encoding: Mapping[str, str] | None = None) -> bytes:
    """``table`` as the bytes :func:`write_parquet` writes (pyarrow encodes without the GIL: a thread can do it)."""
    sink = io.BytesIO()
    _encode(table, sink, column_encoding)
    return sink.getvalue()


def write_encoded(data: bytes, path: Path) -> None:
    """Write a table encoded by :func:`encode_parquet` to ``path``, whole or not at all (as :func:`write_parquet`)."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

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
