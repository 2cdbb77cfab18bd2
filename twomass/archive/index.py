"""The run index (``index/runs.parquet``): read once while unchanged, checked, and appended to (the commit).

Every writer and checker of the archive reaches the index through
:class:`RunIndex`, on a :class:`~twomass.archive.layout.Layout`: the
archive's own object (:class:`~twomass.archive.store.Archive`), a run writer
and ``verify``/``gc`` alike.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from ..errors import ArchiveError, reason
from .layout import VERIFY_HINT, Layout
from .lock import archive_lock, writer_alive
from .parquetio import PARQUET_ERRORS, read_parquet, write_parquet
from .schemas import INDEX_SCHEMA

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RunIndex", "read_archive_table"]


def read_archive_table(path: Path, what: str, columns: list[str] | None = None) -> pa.Table:
    """Read one parquet table of the archive, any failure as an :class:`ArchiveError` naming it and ``verify``."""
    try:
        return read_parquet(path, columns)
    except PARQUET_ERRORS as exc:
        raise ArchiveError(f"{what} {path} is unreadable ({reason(exc)}); {VERIFY_HINT}") from None


class RunIndex:
    """The run index of the archive laid out as ``layout``.

    Parameters
    ----------
    layout : Layout
        The archive's paths.
    """

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self._cache: tuple[tuple[int, int, int], pa.Table] | None = None

    @property
    def path(self) -> Path:
        """The index file."""
        return self.layout.index_path

    def table(self) -> pa.Table:
        """All finished runs (complete, aborted, failed), one row each, as an Arrow table.

        Read again only when the file changed (every write replaces it: a new inode).

        Returns
        -------
        pyarrow.Table
            With :data:`~twomass.archive.schemas.INDEX_SCHEMA`; empty when the archive has no index yet.

        Raises
        ------
        ArchiveError
            If the index is unreadable, fails its checksums or has another schema.
        """
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return INDEX_SCHEMA.empty_table()
        except OSError as exc:
            raise ArchiveError(f"the run index {self.path} is unreadable ({reason(exc)}); {VERIFY_HINT}") from None
        key = (st.st_ino, st.st_size, st.st_mtime_ns)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        t = read_archive_table(self.path, "the run index")
        if not t.schema.equals(INDEX_SCHEMA, check_metadata=False):  # else no cast: it would load pyarrow.compute (45 ms)
            try:
                t = t.cast(INDEX_SCHEMA)  # an index of format 1 (its timestamps were strings)
            except PARQUET_ERRORS as exc:
                raise ArchiveError(f"the run index {self.path} has an unexpected schema ({reason(exc)}); {VERIFY_HINT}") from None
        self._cache = (key, t)
        return t

    def frame(self) -> pd.DataFrame:
        """:meth:`table` as a DataFrame."""
        return self.table().to_pandas()

    def run_ids(self) -> set[str]:
        """The ids of the indexed runs."""
        return set(self.table().column("run_id").to_pylist())

    def orphans(self) -> list[Path]:
        """With no index file: the finished MCAPs whose writer is gone (empty if the index exists).

        A writer holds its lock from before the rename of its MCAP until its index row is
        written, so a first run still between the two is not mistaken for a lost index.
        """
        if self.path.exists():
            return []
        dead = [m for m in self.layout.final_mcaps() if not writer_alive(m)]
        return dead if dead and not self.path.exists() else []

    def check(self) -> None:
        """Refuse to work on an archive whose run index is unreadable, or missing while runs exist.

        Raises
        ------
        ArchiveError
            Naming the index file and suggesting ``twomass archive verify``.
        """
        self.table()
        n = len(self.orphans())
        if n:
            raise ArchiveError(f"the run index {self.path} is missing but {self.layout.runs_dir} holds {n} run file(s); {VERIFY_HINT}")

    def append(self, row: dict[str, Any], then: Callable[[], None] | None = None, replace: bool = False) -> None:
        """Append a finished run's row under the archive's lock: the run's commit.

        Parameters
        ----------
        row : dict
            The index row.
        then : callable, optional
            Called once the row is written, still under the lock (the writer renames its MCAP there).
        replace : bool
            The run is indexed: its row is replaced (a repair), in its place.

        Raises
        ------
        ArchiveError
            If the run is already indexed (and not ``replace``), or not (and ``replace``), or the index is unreadable.
        """
        with archive_lock(self.layout):
            new = pa.Table.from_pylist([row], schema=INDEX_SCHEMA)
            if self.path.exists():
                old = self.table()
                ids = old.column("run_id").to_pylist()
                if replace:
                    if row["run_id"] not in ids:
                        raise ArchiveError(f"run {row['run_id']} is not in the index")
                    i = ids.index(row["run_id"])
                    new = pa.concat_tables([old.slice(0, i), new, old.slice(i + 1)])
                elif row["run_id"] in set(ids):
                    raise ArchiveError(f"run {row['run_id']} is already in the index")
                else:
                    new = pa.concat_tables([old, new])
            write_parquet(new, self.path)
            st = self.path.stat()  # what this process wrote is what the next reader here would read back
            self._cache = ((st.st_ino, st.st_size, st.st_mtime_ns), new.combine_chunks())
            if then is not None:
                then()
