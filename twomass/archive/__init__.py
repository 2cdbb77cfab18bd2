"""Stage 5: the data archive, every run as MCAP plus parquet.

>>> from twomass.archive import open_archive
>>> a = open_archive("twomass-archive")                # doctest: +SKIP
>>> a.runs(protocol="tracking", controller="fo")      # doctest: +SKIP

Modules, by job:

* :mod:`~twomass.archive.layout`: the layout on disk (and its rules), the
  schemas, the marker, the parquet helpers;
* :mod:`~twomass.archive.lock`: the locks between processes and the writer-liveness test;
* :mod:`~twomass.archive.claims`: plan claims, so that concurrent campaigns split their plans;
* :mod:`~twomass.archive.store`: :class:`Archive` -- opening or creating, the index, runs, tables;
* :mod:`~twomass.archive.writer`: :class:`RunWriter`, writing one run;
* :mod:`~twomass.archive.integrity`: ``verify`` (its list of checks) and ``gc``;
* :mod:`~twomass.archive.mcapio`: one run as one MCAP file;
* :mod:`~twomass.archive.exchange`: importing measurements, exporting runs;
* :mod:`~twomass.archive.ids`: run ids and names.
"""

from __future__ import annotations

from .ids import check_run_id, new_run_id
from .integrity import VerifyReport
from .schemas import FORMAT_VERSION, INDEX_SCHEMA, SAMPLE_COLUMNS
from .store import DEFAULT_ARCHIVE, Archive, open_archive, resolve_path
from .writer import RunWriter

__all__ = [
    "DEFAULT_ARCHIVE",
    "FORMAT_VERSION",
    "INDEX_SCHEMA",
    "SAMPLE_COLUMNS",
    "Archive",
    "RunWriter",
    "VerifyReport",
    "check_run_id",
    "new_run_id",
    "open_archive",
    "resolve_path",
]
