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

This module holds the names of that layout (:class:`Layout`, the marker, what
is managed); the formats are in :mod:`.schemas`, the parquet files' reading and
writing in :mod:`.parquetio`, the index in :mod:`.index`, the locks in :mod:`.lock`.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Collection
from pathlib import Path

from .. import __version__
from ..errors import InputError
from ..files import atomic_write_bytes
from ..timestamps import utc_now
from .ids import check_name
from .schemas import FORMAT_VERSION

__all__ = [
    "CLAIMS",
    "INDEX_REL",
    "LOCK",
    "MARKER",
    "REPORT",
    "SWEEPS",
    "TEMPORARY_GLOB",
    "TEMPORARY_KINDS",
    "VERIFY_HINT",
    "Layout",
    "enclosing_archive",
    "mcap_rel",
    "partial_path",
    "resolved",
    "samples_rel",
    "write_marker",
]

MARKER = "twomass-archive.json"
"""The marker file at the root: it makes a directory an archive and names its format."""
LOCK = ".lock"
"""The lock file at the root, flock-ed while the index or a table is updated; in a sweep's directory and in a
report directory, the lock their writer holds (so ``gc`` leaves their temporary files alone meanwhile)."""
TEMPORARY_GLOB = ".*.tmp"
"""The temporary files of :func:`twomass.files.atomic_write` (what a killed writer of a sweep or a report leaves)."""
CLAIMS = ".claims"
"""The directory of plan claims at the root (:mod:`twomass.archive.claims`)."""
RUNS, SAMPLES, INDEX = "runs", "samples", "index"
SWEEPS = "sweeps"
"""The directory of sweeps at the root: ``sweeps/<name>/``, written by :class:`twomass.sweep.store.SweepStore` only."""
REPORT = "report"
"""The report's directory at the root (the default of ``twomass report``), written by the report only."""
INDEX_REL = f"{INDEX}/runs.parquet"
"""The run index, relative to the root."""
VERIFY_HINT = "run `twomass archive verify`"
"""What error messages about damaged files suggest."""

TEMPORARY_KINDS = ("partial", "samples_partial")
"""The kinds of :meth:`Layout.run_files` that are temporary files of a writer."""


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

    @property
    def sweeps_dir(self) -> Path:
        """``sweeps/``: one directory per sweep (see :mod:`twomass.sweep.store`)."""
        return self.root / SWEEPS

    def sweep_dir(self, name: str) -> Path:
        """``sweeps/<name>/`` (``name`` checked to be a plain name).

        Raises
        ------
        InputError
            If ``name`` is not a valid sweep name.
        """
        check_name("sweep", name)
        return self.sweeps_dir / name

    @property
    def report_dir(self) -> Path:
        """``report/``: the report ``twomass report`` writes by default."""
        return self.root / REPORT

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

    def check_output_path(self, path: str | Path, allow: Collection[str] = ()) -> Path:
        """Refuse an output path that lies in the archive's managed files or directories.

        Commands that write files a user names (export, report, ...) call this
        first, so that no output can overwrite a run, the samples, an index
        table, the marker or the lock file.  Symbolic links and ``..`` are
        resolved before the comparison, and an existing file that is the same
        file (a hard link) as a managed one is refused as well.

        Parameters
        ----------
        path : str or Path
            The output file or directory.
        allow : collection of str
            Owners of managed parts that may take it (``{"report"}``: the report's own ``report/``).

        Returns
        -------
        Path
            ``path`` unchanged, as a Path.

        Raises
        ------
        InputError
            If ``path`` is, or is inside, ``runs/``, ``samples/``, ``index/``, ``sweeps/``, ``report/``
            (unless allowed), ``.claims/``, the marker file or the lock file.
        """
        out = Path(path).expanduser()
        target = resolved(out)
        what = self.managed_part(target, allow)
        if what is not None:
            raise InputError(f"refusing to write {out}: it is inside the archive's {what} at {self.root}")
        if target.is_file():
            st = target.stat()
            if st.st_nlink > 1:
                for managed, _what, _owner in self.managed():
                    files = [managed] if managed.is_file() else (managed.rglob("*") if managed.is_dir() else [])
                    for f in files:
                        with contextlib.suppress(OSError):
                            fs = f.stat()
                            if (fs.st_ino, fs.st_dev) == (st.st_ino, st.st_dev):
                                raise InputError(f"refusing to write {out}: it is the same file as the archive's {f.relative_to(self.root)}")
        return out

    def managed(self) -> list[tuple[Path, str, str]]:
        """The paths the archive owns, each with what it is and who alone writes there (``archive``,
        :data:`SWEEPS` or :data:`REPORT`): nothing else may be written there, no archive be created there."""
        return [(self.runs_dir, f"run files ({RUNS}/)", "archive"), (self.samples_dir, f"samples ({SAMPLES}/)", "archive"),
                (self.index_dir, f"index tables ({INDEX}/)", "archive"), (self.marker_path, f"marker file ({MARKER})", "archive"),
                (partial_path(self.marker_path), f"marker file ({MARKER})", "archive"),
                (self.lock_path, f"lock file ({LOCK})", "archive"), (self.claims_dir, f"plan claims ({CLAIMS}/)", "archive"),
                (self.sweeps_dir, f"sweeps ({SWEEPS}/)", SWEEPS), (self.report_dir, f"report ({REPORT}/)", REPORT)]

    def managed_part(self, path: str | Path, allow: Collection[str] = ()) -> str | None:
        """What of the archive's managed files ``path`` is or lies in (see :meth:`managed`), or None.

        Symbolic links and ``..`` are resolved before the comparison.

        Parameters
        ----------
        path : str or Path
            Any path (it need not exist).
        allow : collection of str
            Owners whose parts do not count (:data:`REPORT` for the report's own output).

        Returns
        -------
        str or None
            E.g. ``"index tables (index/)"``.
        """
        target = resolved(path)
        for managed, what, owner in self.managed():
            m = resolved(managed)
            if owner not in allow and (target == m or m in target.parents):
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


def enclosing_archive(path: str | Path, allow: Collection[str] = ()) -> tuple[Path, str] | None:
    """The archive whose managed files ``path`` is or lies in, if any: a place nothing else may be put.

    Every ancestor of ``path`` (symbolic links and ``..`` resolved) that holds an
    archive marker is asked (:meth:`Layout.managed_part`).

    Parameters
    ----------
    path : str or Path
        Any path (it need not exist).
    allow : collection of str
        Owners whose parts do not count (see :meth:`Layout.managed_part`).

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
            what = Layout(parent).managed_part(target, allow)
            if what is not None:
                return parent, what
    return None


# ---------------------------------------------------------------------------- formats


def write_marker(layout: Layout) -> None:
    """Write the marker file (format version, creation time, software), whole or not at all."""
    doc = {"format": FORMAT_VERSION, "created_utc": utc_now(), "software": f"twomass {__version__}"}
    atomic_write_bytes(layout.marker_path, json.dumps(doc).encode(), tmp=partial_path(layout.marker_path))
