"""The archive's formats: the format version, and the schemas of the run index and the samples files."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa

__all__ = ["FORMAT_VERSION", "INDEX_SCHEMA", "READABLE_FORMATS", "SAMPLES_ENCODING", "SAMPLES_FILE_SCHEMA", "SAMPLE_COLUMNS",
           "samples_table"]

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
