"""Integrity: what ``twomass archive verify`` checks, and what ``gc`` may remove.

:func:`verify` reads the run index, runs every check of :data:`ARCHIVE_CHECKS`
once over the archive, then every check of :data:`RUN_CHECKS` over every
indexed run, and lists the leftovers of killed writes.  A run's checks run in
order and stop at its first problem, so a check may rely on the ones before it
(that the MCAP exists and is intact, that the samples file is readable, ...).
Adding a check is appending one function to one of the two lists:

* an archive check takes the archive and its index (a DataFrame) and returns
  its problems, each a dict naming the ``file`` (or the ``run_id``) and the
  ``problem``, or an empty list;
* a run check takes an :class:`IndexedRun` and returns its problem's message,
  or ``None``.

:func:`leftovers` classifies the files of runs without an index row (and the
temporary files of indexed runs); ``verify`` lists them and :func:`gc`
removes the removable ones.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ArchiveError
from ..files import sha256_file
from .layout import INDEX_REL, INDEX_SCHEMA, PARQUET_ERRORS, SAMPLE_COLUMNS, TEMPORARY_KINDS, mcap_rel, parse_utc, read_parquet, reason, samples_rel
from .lock import writer_alive

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

    from .mcapio import FileCheck
    from .store import Archive

__all__ = ["ARCHIVE_CHECKS", "RUN_CHECKS", "IndexedRun", "Leftover", "VerifyReport", "gc", "leftovers", "verify"]

Problem = dict[str, str]
"""One finding: ``{"file": ..., "problem": ...}`` or ``{"run_id": ..., "problem": ...}``."""


@dataclass
class VerifyReport:
    """What ``verify`` found: ``problems`` are damaged or inconsistent finished runs (and an
    unreadable index); ``leftovers`` are files of runs without an index row -- remains of killed
    writes (partial files and orphans, removed by ``gc``) or runs still being written."""

    checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    leftovers: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True if there are no problems (leftovers are not problems)."""
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data: ``ok``, ``checked``, ``problems``, ``leftovers``."""
        return {"ok": self.ok, "checked": self.checked, "problems": self.problems, "leftovers": self.leftovers}


# ---------------------------------------------------------------------------- the archive's checks
def other_tables_readable(archive: Archive, index: pd.DataFrame) -> list[Problem]:
    """Every index table besides the run index reads completely, with its page checksums."""
    if not archive.index_dir.is_dir():
        return []
    problems = []
    for p in sorted(archive.index_dir.glob("*.parquet")):
        if p.name == archive.index_path.name:
            continue
        try:
            read_parquet(p)
        except PARQUET_ERRORS as exc:
            problems.append({"file": str(p.relative_to(archive.root)), "problem": f"unreadable or corrupt ({reason(exc)})"})
    return problems


ArchiveCheck = Callable[["Archive", "pd.DataFrame"], list[Problem]]

ARCHIVE_CHECKS: list[ArchiveCheck] = [
    other_tables_readable,
]
"""The checks run once over the archive, after the run index has been read."""


# ---------------------------------------------------------------------------- the checks of one run
class IndexedRun:
    """One run of the index under check, with what its checks read (each read at most once).

    Parameters
    ----------
    archive : Archive
        The archive.
    row : mapping
        The run's index row.
    deep : bool
        Whether the messages are decoded and compared with the samples.
    """

    def __init__(self, archive: Archive, row: Mapping[str, Any], deep: bool) -> None:
        self.archive = archive
        self.row = row
        self.deep = deep

    @property
    def run_id(self) -> str:
        """The run's id."""
        return str(self.row["run_id"])

    @property
    def mcap(self) -> str:
        """The run's MCAP file as the index names it, relative to the root (unconverted: a damaged index may hold anything)."""
        return self.row["mcap"]

    @property
    def samples_file(self) -> str:
        """The run's samples file as the index names it, relative to the root (unconverted, as :attr:`mcap`)."""
        return self.row["samples_file"]

    @property
    def mcap_path(self) -> Path:
        """The run's MCAP file."""
        return self.archive.root / self.mcap

    @property
    def samples_path(self) -> Path:
        """The run's samples file."""
        return self.archive.root / self.samples_file

    @cached_property
    def file_check(self) -> FileCheck:
        """The MCAP file read completely (CRCs, schema, message count, metadata; messages too if deep)."""
        from .mcapio import check_file

        return check_file(self.mcap_path, deep=self.deep)

    @property
    def metadata(self) -> Mapping[str, Any]:
        """The MCAP's metadata record (empty if it has none)."""
        return self.file_check.metadata or {}

    @cached_property
    def samples(self) -> pa.Table:
        """The samples file's :data:`SAMPLE_COLUMNS`, read with page checksums; raises one of ``PARQUET_ERRORS``."""
        return read_parquet(self.samples_path, columns=list(SAMPLE_COLUMNS))

    @cached_property
    def messages(self) -> dict[str, np.ndarray]:
        """The MCAP's messages decoded, by sample field; raises whatever a damaged file makes the decoder raise."""
        from .mcapio import read_samples

        return read_samples(self.mcap_path)


def mcap_present(run: IndexedRun) -> str | None:
    """The run's MCAP file exists."""
    return None if run.mcap_path.is_file() else f"run file {run.mcap} is missing"


def mcap_intact(run: IndexedRun) -> str | None:
    """The MCAP reads completely: CRCs, schema, channel, statistics, metadata (with ``deep``, every message)."""
    chk = run.file_check
    return None if chk.ok else f"{run.mcap}: {chk.problem}"


def mcap_sha256_matches_index(run: IndexedRun) -> str | None:
    """The MCAP has the sha256 the index recorded."""
    if sha256_file(run.mcap_path) != run.row["sha256"]:
        return f"{run.mcap}: sha256 differs from the index (file changed)"
    return None


def mcap_messages_match_index(run: IndexedRun) -> str | None:
    """The MCAP holds as many messages as the index says the run has samples."""
    have, want = run.file_check.messages, run.row["samples"]
    return None if have == want else f"{run.mcap}: {have} messages, index says {want}"


def samples_readable(run: IndexedRun) -> str | None:
    """The samples file reads completely, with its page checksums."""
    try:
        run.samples  # noqa: B018 - read (and kept) for the checks that follow
    except PARQUET_ERRORS as exc:
        return f"samples {run.samples_file}: unreadable or corrupt ({reason(exc)})"
    return None


def samples_rows_match_mcap(run: IndexedRun) -> str | None:
    """The samples file has one row per MCAP message."""
    rows, messages = run.samples.num_rows, run.file_check.messages
    return None if rows == messages else f"samples {run.samples_file}: {rows} rows, MCAP has {messages} messages"


def mcap_metadata_names_run(run: IndexedRun) -> str | None:
    """The MCAP's metadata record, where there is one, names this run."""
    meta = run.file_check.metadata
    if meta is not None and meta.get("run_id") != run.run_id:
        return f"{run.mcap}: metadata names run {meta.get('run_id')!r}"
    return None


def index_file_names(run: IndexedRun) -> str | None:
    """The index row names the run's files where the layout puts them (partitioned as its MCAP's metadata says)."""
    meta, row = run.metadata, run.row
    expect = {"mcap": mcap_rel(run.run_id),
              "samples_file": samples_rel(meta.get("protocol", row["protocol"]), meta.get("controller", row["controller"]), run.run_id)}
    for key, want in expect.items():
        if row[key] != want:
            return f"{INDEX_REL}: {key} is {row[key]!r}, expected {want!r}"
    return None


INDEX_METADATA_FIELDS = ("protocol", "controller", "status", "driver", "repetition", "seed", "delay_factor", "started_utc", "finished_utc")
"""The index fields compared with the MCAP's metadata record (where the record has them)."""
_NUMERIC_FIELDS = ("repetition", "seed", "delay_factor")
_TIME_FIELDS = ("started_utc", "finished_utc")


def index_matches_metadata(run: IndexedRun) -> str | None:
    """The index row agrees with the MCAP's metadata record on :data:`INDEX_METADATA_FIELDS`."""
    meta = run.metadata
    for key in INDEX_METADATA_FIELDS:
        if key not in meta:
            continue
        have, want = run.row[key], meta[key]
        if key in _NUMERIC_FIELDS:
            same = isinstance(want, (int, float)) and float(have) == float(want)
        elif key in _TIME_FIELDS:
            try:
                same = parse_utc(have) == parse_utc(want)
            except (TypeError, ValueError):
                same = False
        else:
            same = have == str(want)
        if not same:
            return f"{INDEX_REL}: {key} is {have!r}, the run's MCAP says {want!r}"
    return None


def mcap_messages_decode(run: IndexedRun) -> str | None:
    """With ``deep``: every message of the MCAP decodes."""
    if not run.deep:
        return None
    try:
        run.messages  # noqa: B018 - decoded (and kept) for the check that follows
    except Exception as exc:  # any failure to decode a damaged file is a finding, not a crash
        return f"{run.mcap}: cannot decode the messages ({reason(exc)})"
    return None


def samples_match_messages(run: IndexedRun) -> str | None:
    """With ``deep``: the samples file holds the MCAP's messages value by value (NaN equals NaN)."""
    if not run.deep:
        return None
    from .mcapio import SAMPLE_FIELDS

    for name in SAMPLE_FIELDS:
        pv = run.samples.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        mv = run.messages[name]
        same = (pv == mv) | (np.isnan(pv) & np.isnan(mv))
        if not same.all():
            k = int(np.flatnonzero(~same)[0])
            return (f"samples {run.samples_file}: {name} differs from the MCAP "
                    f"at sample {k} ({pv[k]!r} vs {mv[k]!r}) in {int((~same).sum())} sample(s)")
    return None


RunCheck = Callable[[IndexedRun], str | None]

RUN_CHECKS: list[RunCheck] = [
    mcap_present,
    mcap_intact,
    mcap_sha256_matches_index,
    mcap_messages_match_index,
    samples_readable,
    samples_rows_match_mcap,
    mcap_metadata_names_run,
    index_file_names,
    index_matches_metadata,
    mcap_messages_decode,
    samples_match_messages,
]
"""The checks of every indexed run, in order; a run's first problem ends its checks."""


# ---------------------------------------------------------------------------- leftovers
@dataclass(frozen=True)
class Leftover:
    """A file of a run without an index row, or a temporary file of an indexed run."""

    path: Path
    problem: str
    removable: bool
    """True if ``gc`` removes it: the remains of a killed write, neither being written nor complete data."""


_ORPHAN_COMPLETE = ("orphan: a complete run file without an index row (the writer was killed "
                    "before its index row; gc keeps it)")


def _complete_orphan(files: Mapping[str, Path]) -> bool:
    """True if a run without an index row has a complete, readable MCAP: a run the index lost."""
    from .mcapio import check_file

    mcap = files.get("mcap")
    return mcap is not None and check_file(mcap).ok


def leftovers(archive: Archive, indexed: set[str]) -> list[Leftover]:
    """The files on disk that no finished run accounts for.

    Parameters
    ----------
    archive : Archive
        The archive.
    indexed : set of str
        The run ids of the index (which must be trustworthy: without it every run file would be a leftover).

    Returns
    -------
    list of Leftover
        By run id, then kind.
    """
    found: list[Leftover] = []
    for rid, files in sorted(archive.run_files().items()):
        if rid in indexed:
            found += [Leftover(p, "leftover temporary file", True) for kind, p in files.items() if kind in TEMPORARY_KINDS]
            continue
        live = writer_alive(files)
        if not live and _complete_orphan(files):
            # the writer was killed after the MCAP's rename, before its index row: not a finished run
            # (the index row is the commit), but complete data, so gc keeps it for the user to inspect
            found += [Leftover(p, _ORPHAN_COMPLETE, False) for p in files.values()]
            continue
        # without an index row and without a complete MCAP a run never finished: its files are leftovers, not damage
        for kind, p in files.items():
            if live:
                found.append(Leftover(p, "being written", False))
            elif "partial" in kind:
                found.append(Leftover(p, "leftover of a killed write", True))
            else:
                found.append(Leftover(p, "orphan: no index row (the writer was killed before finishing)", True))
    return found


# ---------------------------------------------------------------------------- the drivers
def _read_index(archive: Archive) -> tuple[pd.DataFrame, str | None]:
    """The run index, and what is wrong with it: unreadable, or missing while run files exist."""
    try:
        index = archive.index()
    except ArchiveError as exc:
        return INDEX_SCHEMA.empty_table().to_pandas(), str(exc)
    lost = archive.runs_without_index()
    if lost:
        return index, (f"the run index is missing but runs/ holds {len(lost)} "
                       "run file(s) (restore it from a backup; gc refuses to run meanwhile)")
    return index, None


def verify(archive: Archive, deep: bool = False) -> VerifyReport:
    """Check the archive; touches nothing.

    Parameters
    ----------
    archive : Archive
        The archive.
    deep : bool
        Also decode every MCAP message and compare the samples parquet with it value by value.

    Returns
    -------
    VerifyReport
        The problems of the run index, of :data:`ARCHIVE_CHECKS` and of every
        indexed run (its first failed check of :data:`RUN_CHECKS`), and the
        leftovers -- none while the index is not trustworthy.
    """
    rep = VerifyReport()
    index, index_problem = _read_index(archive)
    if index_problem is not None:
        rep.problems.append({"file": INDEX_REL, "problem": index_problem})
    for archive_check in ARCHIVE_CHECKS:
        rep.problems += archive_check(archive, index)
    for record in index.to_dict("records"):
        rep.checked += 1
        run = IndexedRun(archive, {str(k): v for k, v in record.items()}, deep)
        for check in RUN_CHECKS:
            problem = check(run)
            if problem:
                rep.problems.append({"run_id": run.run_id, "problem": problem})
                break
    if index_problem is None:  # without a trustworthy index no run file is a leftover
        indexed = set(index["run_id"])
        rep.leftovers = [{"file": str(x.path.relative_to(archive.root)), "problem": x.problem} for x in leftovers(archive, indexed)]
    return rep


def gc(archive: Archive, dry_run: bool = False) -> list[str]:
    """Remove the removable :func:`leftovers` (see :meth:`Archive.gc`).

    Parameters
    ----------
    archive : Archive
        The archive.
    dry_run : bool
        Only list what would be removed.

    Returns
    -------
    list of str
        The files removed (or that would be), relative to the archive root.

    Raises
    ------
    ArchiveError
        Removing nothing, if the run index is unreadable, or missing while run files exist.
    """
    try:
        archive.check_index()
        indexed = set(archive.index_table().column("run_id").to_pylist())
    except ArchiveError as exc:
        raise ArchiveError(f"gc removed nothing: {exc}") from None
    removed = []
    for x in leftovers(archive, indexed):
        if not x.removable:
            continue
        removed.append(str(x.path.relative_to(archive.root)))
        if not dry_run:
            with contextlib.suppress(FileNotFoundError):
                x.path.unlink()
    return removed
