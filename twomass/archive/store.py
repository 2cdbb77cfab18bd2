"""The archive: opening or creating it, and reading its index, runs and tables.

The layout on disk and its rules are described in :mod:`twomass.archive.layout`;
runs are written by :class:`~twomass.archive.writer.RunWriter` (see
:meth:`Archive.begin_run`) and checked by :mod:`twomass.archive.integrity`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from ..errors import ArchiveError, reason
from . import integrity
from .ids import check_run_id
from .index import RunIndex, read_archive_table
from .integrity import VerifyReport
from .layout import MARKER, VERIFY_HINT, Layout, enclosing_archive, partial_path, write_marker
from .lock import archive_lock
from .parquetio import PARQUET_ERRORS, read_parquet, write_parquet
from .repair import Repair
from .repair import repair as repair_runs
from .schemas import FORMAT_VERSION, INDEX_SCHEMA, READABLE_FORMATS, SAMPLE_COLUMNS
from .writer import RunWriter

if TYPE_CHECKING:  # pandas and the MCAP codec are imported where used: listing an archive needs neither
    import pandas as pd

# RunWriter, VerifyReport and the layout's constants are re-exported: they were defined here once
__all__ = ["DEFAULT_ARCHIVE", "Archive", "open_archive", "resolve_path"]


class Archive(Layout):
    """A run archive rooted at a directory.

    Parameters
    ----------
    root : str or Path
        The archive's directory (``~`` is expanded).
    create : bool
        Create the archive if it does not exist, and open it for writing:
        refuse at once if its run index is damaged.

    Raises
    ------
    ArchiveError
        If ``root`` lies inside another archive's managed files (its ``runs/``,
        ``samples/``, ``index/``, ...), there is no archive at ``root`` (and
        ``create`` is false), it has another format, its marker is unreadable,
        it cannot be created, or (with ``create``) it is read-only or its index
        is damaged.

    Notes
    -----
    Opened with ``create``, the archive first completes the commits that writers
    killed between their index row and their MCAP's rename left
    (:func:`twomass.archive.integrity.complete_commits`).
    """

    def __init__(self, root: str | Path, create: bool = False) -> None:
        super().__init__(Path(root).expanduser())
        self.run_index = RunIndex(self)
        """The run index (:class:`~twomass.archive.index.RunIndex`), read once while unchanged."""
        marker = self.marker_path
        outer = enclosing_archive(self.root)
        if outer is not None:
            raise ArchiveError(f"{self.root} is inside the {outer[1]} of the archive at {outer[0]}: an archive cannot be there")
        if self.root.exists() and not self.root.is_dir():
            raise ArchiveError(f"no archive at {self.root} (it is a file, not a directory)")
        if create:
            self._create()
        elif not self.root.is_dir():
            raise ArchiveError(f"no archive at {self.root} (directory does not exist)")
        elif not marker.is_file():
            raise ArchiveError(f"{self.root} is not a twomass archive (no {MARKER})")
        try:
            info = json.loads(marker.read_text())
        except (OSError, ValueError) as exc:
            raise ArchiveError(f"cannot read {marker}: {exc}") from None
        if not isinstance(info, dict) or info.get("format") not in READABLE_FORMATS:
            fmt_ = info.get("format") if isinstance(info, dict) else None
            raise ArchiveError(f"{self.root}: archive format {fmt_!r} is not supported (expected one of {READABLE_FORMATS})")
        if create:  # opened for writing: refuse now if the index is damaged, before any run is made
            self.check_index()
            with self.locked():
                integrity.complete_commits(self, self.run_index)
        self.format: int = int(info["format"])
        """The archive's format (the marker's); the first run written raises it to :data:`FORMAT_VERSION`."""

    # ------------------------------------------------------------------ layout
    def _create(self) -> None:
        """Create the directories, the empty run index and, last, the marker (what is missing of them)."""
        try:
            for d in (self.root, self.runs_dir, self.samples_dir, self.index_dir):
                d.mkdir(parents=True, exist_ok=True)
            if not self.marker_path.exists():
                # A new archive starts with an empty run index, so that a missing index always
                # means damage (never "no run finished yet"), and the marker comes last.
                with self.locked():  # a concurrent creator may have done both already (they share the temporary names)
                    if not self.index_path.exists():
                        write_parquet(INDEX_SCHEMA.empty_table(), self.index_path)
                    if not self.marker_path.exists():
                        write_marker(self)
        except PermissionError:
            raise ArchiveError(f"archive directory {self.root} is not writable") from None
        except OSError as exc:
            if exc.errno in (errno.EROFS, errno.EACCES):
                raise ArchiveError(f"archive directory {self.root} is read-only") from None
            raise ArchiveError(f"cannot create the archive at {self.root}: {exc.strerror}") from None
        if not os.access(self.root, os.W_OK) or not os.access(self.runs_dir, os.W_OK):
            raise ArchiveError(f"archive directory {self.root} is read-only")

    def locked(self) -> contextlib.AbstractContextManager[None]:
        """The archive's lock (:func:`twomass.archive.lock.archive_lock`), held while the index or a table changes."""
        return archive_lock(self)

    # ------------------------------------------------------------------ reading
    def index_table(self) -> pa.Table:
        """All finished runs (complete, aborted, failed), one row each (:meth:`RunIndex.table`).

        Raises
        ------
        ArchiveError
            If ``index/runs.parquet`` is unreadable, fails its checksums or has another schema.
        """
        return self.run_index.table()

    def check_index(self) -> None:
        """Refuse to work on an archive whose run index is unreadable, or missing while runs exist (:meth:`RunIndex.check`)."""
        self.run_index.check()

    def runs_without_index(self) -> list[Path]:
        """With no index file: the finished MCAPs whose writer is gone (:meth:`RunIndex.orphans`)."""
        return self.run_index.orphans()

    def index(self) -> pd.DataFrame:
        """All finished runs (complete, aborted, failed), one row each (see :meth:`index_table`)."""
        return self.run_index.frame()

    def runs_table(self, protocol: str | None = None, controller: str | None = None, delay_factor: float | None = None,
                   status: str | None = None, driver: str | None = None, repetition: int | None = None) -> pa.Table:
        """The index filtered by equality on the given columns (delay to 1e-9), as an Arrow table.

        Parameters
        ----------
        protocol, controller, status, driver : str, optional
            Keep the runs with this value.
        delay_factor : float, optional
            Keep the runs with this delay factor (to 1e-9).
        repetition : int, optional
            Keep the runs of this repetition.

        Returns
        -------
        pyarrow.Table
            With :data:`INDEX_SCHEMA`.
        """
        t = self.index_table()
        keep = np.ones(t.num_rows, dtype=bool)
        for col, val in (("protocol", protocol), ("controller", controller), ("status", status), ("driver", driver), ("repetition", repetition)):
            if val is not None:
                keep &= np.asarray(t.column(col).to_numpy(zero_copy_only=False) == val)
        if delay_factor is not None:
            keep &= np.isclose(t.column("delay_factor").to_numpy(), float(delay_factor), rtol=0, atol=1e-9)
        if keep.all():
            return t
        # selected with numpy: Table.filter would load pyarrow.compute and with it pandas (0.3 s per command)
        return pa.table({name: pa.array(t.column(name).to_numpy(zero_copy_only=False)[keep], type=t.schema.field(name).type)
                         for name in t.column_names})

    def runs(self, protocol: str | None = None, controller: str | None = None, delay_factor: float | None = None,
             status: str | None = None, driver: str | None = None, repetition: int | None = None) -> pd.DataFrame:
        """The index filtered by equality on the given columns (delay to 1e-9); see :meth:`runs_table`."""
        return self.runs_table(protocol, controller, delay_factor, status, driver, repetition).to_pandas()

    def row(self, run_id: str) -> pd.Series:
        """The index row of a run.

        Raises
        ------
        InputError
            If ``run_id`` is not a valid run id.
        ArchiveError
            If the index has no such run (or is unreadable).
        """
        check_run_id(run_id)
        df = self.index()
        hit = df[df["run_id"] == run_id]
        if hit.empty:
            raise ArchiveError(f"no run {run_id} in {self.root}")
        return hit.iloc[0]

    def mcap_path(self, run_id: str) -> Path:
        """The MCAP file of an indexed run (as its index row names it).

        A run whose commit has not renamed its MCAP yet (or was killed just before
        the rename) is read from its temporary file: its content is complete.
        """
        path = self.root / str(self.row(run_id)["mcap"])
        temporary = partial_path(path)
        return temporary if not path.exists() and temporary.is_file() else path

    def metadata(self, run_id: str) -> dict[str, Any]:
        """The run's metadata record, read from its MCAP file.

        Raises
        ------
        ArchiveError
            If the run is not indexed or its MCAP is unreadable.
        """
        from .mcapio import read_metadata

        path = self.mcap_path(run_id)
        try:
            return read_metadata(path)
        except Exception as exc:  # damaged files are reported, not raised as tracebacks
            raise ArchiveError(f"run {run_id}: cannot read {path.name}: {exc}") from None

    def attachments(self, run_id: str) -> dict[str, bytes]:
        """The run's attachments (``controller.json``, ``config.toml``, ...) by name, read from its MCAP file.

        Raises
        ------
        ArchiveError
            If the run is not indexed or its MCAP is unreadable.
        """
        from .mcapio import read_attachments

        path = self.mcap_path(run_id)
        try:
            return read_attachments(path)
        except Exception as exc:
            raise ArchiveError(f"run {run_id}: cannot read {path.name}: {exc}") from None

    def samples(self, run_id: str, columns: list[str] | None = None) -> pd.DataFrame:
        """The run's samples from parquet: ``k, t_s, r_m, y_m, u_V, u_ff_V, d_V, x1_m``.

        Parameters
        ----------
        run_id : str
            An indexed run.
        columns : list of str, optional
            Only these columns (default: :data:`SAMPLE_COLUMNS`).

        Returns
        -------
        pandas.DataFrame

        Raises
        ------
        ArchiveError
            If the run is not indexed or its samples file is unreadable.
        """
        row = self.row(run_id)
        path = self.root / str(row["samples_file"])
        try:
            tab = read_parquet(path, columns=columns or list(SAMPLE_COLUMNS))
        except PARQUET_ERRORS as exc:
            raise ArchiveError(f"run {run_id}: cannot read its samples {row['samples_file']} ({reason(exc)}); {VERIFY_HINT}") from None
        return tab.to_pandas()

    # ------------------------------------------------------------------ tables (metrics, ...)
    def read_table(self, name: str) -> pd.DataFrame:
        """The further table ``name`` (empty if it does not exist).

        Raises
        ------
        ArchiveError
            If the table's file is unreadable.
        """
        import pandas as pd

        path = self.table_path(name)
        if not path.exists():
            return pd.DataFrame()
        return read_archive_table(path, f"the table {name}").to_pandas()

    def upsert_table(self, name: str, rows: pd.DataFrame, key: str = "run_id") -> None:
        """Insert or replace rows (by ``key``) of a derived table, atomically and under the lock.

        Parameters
        ----------
        name : str
            The table.
        rows : pandas.DataFrame
            The new rows; they replace the rows with the same ``key``.
        key : str
            The column identifying a row.
        """
        import pandas as pd

        path = self.table_path(name)
        with self.locked():
            old = self.read_table(name)
            if not old.empty:
                old = old[~old[key].isin(rows[key])]
                rows = pd.concat([old, rows], ignore_index=True)
            rows = rows.sort_values(key).reset_index(drop=True)
            write_parquet(pa.Table.from_pandas(rows, preserve_index=False), path)

    # ------------------------------------------------------------------ writing
    def begin_run(self, meta: Mapping[str, Any], attachments: Mapping[str, tuple[str, bytes]] | None = None) -> RunWriter:
        """Start writing a run.  ``meta`` needs protocol, controller, delay_factor, repetition.

        Refuses (:class:`ArchiveError`) before writing anything if the run index is damaged.
        """
        self.check_index()
        if self.format != FORMAT_VERSION:  # this run is written in this version's format: say so first
            with self.locked():
                write_marker(self)
            self.format = FORMAT_VERSION
        return RunWriter(self, self.run_index, meta, attachments or {})

    # ------------------------------------------------------------------ integrity
    def verify(self, deep: bool = False) -> VerifyReport:
        """Check the archive; touches nothing (see :mod:`twomass.archive.integrity` for the checks).

        Checks the run index (readable, checksums, present when run files exist),
        every other index table, and every indexed run: MCAP CRCs, schema,
        sha256, message count = parquet rows = index, and the samples parquet read
        completely with its page checksums.  Lists leftovers of killed writes.

        Parameters
        ----------
        deep : bool
            Also decode every MCAP message and compare the samples parquet with it value by value.

        Returns
        -------
        VerifyReport
        """
        return integrity.verify(self, self.run_index, deep)

    def repair(self, dry_run: bool = False) -> tuple[list[Repair], list[str]]:
        """Bring the committed runs whose files disagree (or complete runs short of their plan) back to a consistent
        state, marked aborted (:mod:`twomass.archive.repair`); returns the repairs and the unreadable runs."""
        return repair_runs(self, self.run_index, dry_run)

    def gc(self, dry_run: bool = False) -> list[str]:
        """Remove the remains of killed writes: temporary files, files of runs without an index
        row and without a complete MCAP whose writer is gone, and stale plan claims.

        Works under the archive's lock, so that no writer commits meanwhile, and first
        completes the commits killed writers left (their MCAP's rename).

        Parameters
        ----------
        dry_run : bool
            Only list what would be removed.

        Returns
        -------
        list of str
            The files removed (or that would be), relative to the archive root.

        Raises
        ------
        ArchiveError
            Removing nothing, if the run index is unreadable, or missing while run files exist;
            if the archive is read-only or a file cannot be removed.
        """
        return integrity.gc(self, self.run_index, dry_run)


DEFAULT_ARCHIVE = "twomass-archive"
"""The archive a command uses without ``--archive`` and ``$TWOMASS_ARCHIVE``."""


def resolve_path(path: str | Path | None) -> Path:
    """``--archive DIR``, else ``$TWOMASS_ARCHIVE``, else ``./twomass-archive``.

    Parameters
    ----------
    path : str or Path, optional
        The ``--archive`` option.

    Returns
    -------
    Path
    """
    if path:
        return Path(path)
    env = os.environ.get("TWOMASS_ARCHIVE")
    return Path(env) if env else Path(DEFAULT_ARCHIVE)


def open_archive(path: str | Path | None = None, *, create: bool = False) -> Archive:
    """Open the archive at ``path`` (default :func:`resolve_path`'s); with ``create``, create it if needed.

    Raises
    ------
    ArchiveError
        See :class:`Archive`.
    """
    return Archive(resolve_path(path), create=create)
