"""Stage 5: the data archive, every run as MCAP plus parquet.

>>> import twomass.archive
>>> a = twomass.archive.open("twomass-archive")      # doctest: +SKIP
>>> a.runs(protocol="tracking", controller="fo")      # doctest: +SKIP
"""

from __future__ import annotations

import os
from pathlib import Path

from .ids import check_run_id, new_run_id
from .store import (
    FORMAT_VERSION,
    INDEX_SCHEMA,
    SAMPLE_COLUMNS,
    Archive,
    RunWriter,
    VerifyReport,
    open_archive,
)

__all__ = [
    "Archive",
    "RunWriter",
    "VerifyReport",
    "FORMAT_VERSION",
    "INDEX_SCHEMA",
    "SAMPLE_COLUMNS",
    "check_run_id",
    "new_run_id",
    "open",
    "open_archive",
    "resolve_path",
    "DEFAULT_ARCHIVE",
]

DEFAULT_ARCHIVE = "twomass-archive"


def resolve_path(path: str | Path | None) -> Path:
    """``--archive DIR``, else ``$TWOMASS_ARCHIVE``, else ``./twomass-archive``."""
    if path:
        return Path(path)
    env = os.environ.get("TWOMASS_ARCHIVE")
    return Path(env) if env else Path(DEFAULT_ARCHIVE)


def open(path: str | Path | None = None, create: bool = False) -> Archive:  # noqa: A001 - the API the users asked for
    """Open the archive at ``path`` (see :func:`resolve_path`)."""
    return open_archive(resolve_path(path), create=create)
