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

:func:`leftovers` classifies the files of runs without an index row, the
temporary files of indexed runs, the plan claims and the temporary files that
killed writes of a sweep, the report, an index table or the marker left; ``verify`` lists them (a
complete run without its index row as a problem) and :func:`gc` removes the
removable ones, under the archive's lock, after :func:`complete_commits`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from ..errors import ArchiveError, reason
from ..files import fsync_dir, sha256_file
from ..record import metadata_strings
from ..status import RunStatus
from ..timestamps import parse_utc
from .claims import claim_files, claim_held, remove_stale_claim
from .index import RunIndex
from .layout import INDEX_REL, LOCK, TEMPORARY_GLOB, TEMPORARY_KINDS, Layout, mcap_rel, partial_path, samples_rel
from .lock import archive_lock, held, hold_file, release_file, writer_alive
from .parquetio import PARQUET_ERRORS, encoding_problem, read_parquet
from .schemas import INDEX_SCHEMA, SAMPLES_ENCODING, SAMPLES_FILE_SCHEMA

if TYPE_CHECKING:
    import pandas as pd

    from .mcapio import FileCheck

__all__ = ["ARCHIVE_CHECKS", "INDEX_METADATA_FIELDS", "RUN_CHECKS", "IndexedRun", "Leftover", "LeftoverEntry", "VerifyReport", "complete_commits", "gc",
           "leftovers", "table_temporaries", "verify"]

Problem = dict[str, str]
"""One finding: ``{"file": ..., "problem": ...}`` or ``{"run_id": ..., "problem": ...}``."""

LeftoverEntry = dict[str, Any]
"""One leftover of :attr:`VerifyReport.leftovers`: ``{"file": ..., "problem": ..., "removable": bool}``;
``removable`` is :attr:`Leftover.removable`, the flag :func:`gc` removes by (False for a run being committed)."""


@dataclass
class VerifyReport:
    """What ``verify`` found: ``problems`` are damaged or inconsistent finished runs (and an
    unreadable index); ``leftovers`` are files of runs without an index row -- remains of killed
    writes (partial files and orphans, removed by ``gc``) or runs still being written (kept by ``gc``),
    temporary files of indexed runs and plan claims; each says whether ``gc`` removes it (``removable``)."""

    checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    leftovers: list[LeftoverEntry] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True if there are no problems (leftovers are not problems)."""
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data: ``ok``, ``checked``, ``problems``, ``leftovers``."""
        return {"ok": self.ok, "checked": self.checked, "problems": self.problems, "leftovers": self.leftovers}


# ---------------------------------------------------------------------------- the archive's checks
def _index_schema_problem(schema: pa.Schema) -> str | None:
    """What is wrong with the schema of a run index file as stored: :data:`INDEX_SCHEMA` (format 1: its times as strings)."""
    if schema.names != INDEX_SCHEMA.names:
        return f"unexpected columns {schema.names} (expected {INDEX_SCHEMA.names})"
    for want in INDEX_SCHEMA:
        have = schema.field(want.name).type
        if have != want.type and not (pa.types.is_timestamp(want.type) and pa.types.is_string(have)):
            return f"column {want.name} is {have}, expected {want.type}"
    return None


def index_encoding_intact(archive: Layout, index: pd.DataFrame) -> list[Problem]:
    """The run index file has the index's schema as stored, and the footer its content gives
    (:func:`~twomass.archive.layout.encoding_problem`).

    An unreadable or missing index is reported where it is read (:func:`verify`).
    """
    try:
        data = archive.index_path.read_bytes()  # once: a commit may replace the file meanwhile
        table = read_parquet(data)
        problem = _index_schema_problem(table.schema) or encoding_problem(data, table)
    except PARQUET_ERRORS:
        return []
    return [] if problem is None else [{"file": INDEX_REL, "problem": problem}]


def index_run_ids_unique(archive: Layout, index: pd.DataFrame) -> list[Problem]:
    """Every run has one index row."""
    counts = index["run_id"].value_counts()
    return [{"file": INDEX_REL, "problem": f"run {rid} has {int(n)} index rows (duplicated)"} for rid, n in sorted(counts[counts > 1].items())]


def other_tables_readable(archive: Layout, index: pd.DataFrame) -> list[Problem]:
    """Every index table besides the run index reads completely, with its page checksums, and has the footer its content gives."""
    if not archive.index_dir.is_dir():
        return []
    problems = []
    for p in sorted(archive.index_dir.glob("*.parquet")):
        if p.name == archive.index_path.name:
            continue
        rel = str(p.relative_to(archive.root))
        try:
            data = p.read_bytes()
            problem = encoding_problem(data, read_parquet(data))
        except PARQUET_ERRORS as exc:
            problem = f"unreadable or corrupt ({reason(exc)})"
        if problem is not None:
            problems.append({"file": rel, "problem": problem})
    return problems


ArchiveCheck = Callable[[Layout, "pd.DataFrame"], list[Problem]]

ARCHIVE_CHECKS: list[ArchiveCheck] = [
    index_encoding_intact,
    index_run_ids_unique,
    other_tables_readable,
]
"""The checks run once over the archive, after the run index has been read."""


# ---------------------------------------------------------------------------- the checks of one run
class IndexedRun:
    """One run of the index under check, with what its checks read (each read at most once).

    Parameters
    ----------
    archive : Layout
        The archive.
    row : mapping
        The run's index row.
    deep : bool
        Whether the messages are decoded and compared with the samples.
    """

    def __init__(self, archive: Layout, row: Mapping[str, Any], deep: bool) -> None:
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

    @property
    def committing(self) -> bool:
        """True if the run's writer is alive between its index row and its MCAP's rename (a commit under way)."""
        final = self.archive.run_file(self.run_id)
        return not final.exists() and partial_path(final).exists() and writer_alive(final)

    @cached_property
    def samples(self) -> pa.Table:
        """The samples file, every column (the run id too), read with page checksums; raises one of ``PARQUET_ERRORS``."""
        return read_parquet(self.samples_path)

    @cached_property
    def messages(self) -> dict[str, np.ndarray]:
        """The MCAP's messages decoded, by sample field; raises whatever a damaged file makes the decoder raise."""
        from .mcapio import read_samples

        return read_samples(self.mcap_path)


def mcap_present(run: IndexedRun) -> str | None:
    """The run's MCAP file exists (a commit whose rename a killed writer left undone is said so)."""
    if run.mcap_path.is_file():
        return None
    if partial_path(run.mcap_path).is_file():
        return (f"run file {run.mcap} is missing: its writer was killed during its commit, before the rename "
                "of its temporary file (twomass archive gc completes it)")
    return f"run file {run.mcap} is missing"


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


def samples_schema_matches(run: IndexedRun) -> str | None:
    """The samples file has the archive's columns, of the archive's types (:data:`SAMPLES_FILE_SCHEMA`)."""
    schema = run.samples.schema
    if schema.equals(SAMPLES_FILE_SCHEMA, check_metadata=False):
        return None
    missing = [f.name for f in SAMPLES_FILE_SCHEMA if f.name not in schema.names]
    if missing:
        return f"samples {run.samples_file}: column {', '.join(missing)} missing"
    odd = [f"{f.name} is {f.type}" for f in schema if f.name not in SAMPLES_FILE_SCHEMA.names or f.type != SAMPLES_FILE_SCHEMA.field(f.name).type]
    return f"samples {run.samples_file}: unexpected columns ({', '.join(odd) or 'order'}; expected {', '.join(SAMPLES_FILE_SCHEMA.names)})"


def samples_name_run(run: IndexedRun) -> str | None:
    """Every row of the samples file names this run in its ``run_id`` column."""
    names: set[Any] = set()
    for chunk in run.samples.column("run_id").chunks:
        if chunk.null_count:
            names.add(None)
        values = chunk.dictionary.to_pylist() if isinstance(chunk, pa.DictionaryArray) else None
        if values is None:  # a plain string column (not written by the archive; the schema check says so)
            names.update(chunk.to_pylist())
            continue
        used = np.unique(chunk.indices.to_numpy(zero_copy_only=False)[np.asarray(chunk.is_valid())])
        names.update(values[int(i)] if 0 <= i < len(values) else f"<no dictionary entry {int(i)}>" for i in used)
    names.discard(run.run_id)
    if names:
        shown = ", ".join(repr(n) for n in sorted(names, key=str)[:3])
        return f"samples {run.samples_file}: its run_id column names {shown}, not this run"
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


INDEX_FILE_FIELDS = ("run_id", "mcap", "samples_file", "sha256")
"""The index fields checked against the run's files themselves (the MCAP's metadata does not hold them,
or, for the run id, :func:`mcap_metadata_names_run` compares it)."""
INDEX_METADATA_FIELDS = tuple(name for name in INDEX_SCHEMA.names if name not in INDEX_FILE_FIELDS)
"""The index fields compared with the MCAP's metadata record (where the record has them): every other one."""


def _same(field: pa.Field, have: Any, want: Any) -> bool:
    """Whether an index value equals the metadata's value, compared as the index's type (NaN equals NaN)."""
    try:
        if pa.types.is_floating(field.type):
            if isinstance(want, bool) or not isinstance(want, (int, float)) or have is None:
                return False
            return bool(float(have) == float(want) or (np.isnan(float(have)) and np.isnan(float(want))))
        if pa.types.is_integer(field.type):
            return not isinstance(want, bool) and isinstance(want, int) and have is not None and int(have) == want
        if pa.types.is_timestamp(field.type):
            return parse_utc(have) == parse_utc(want)
        return isinstance(have, str) and have == (want if isinstance(want, str) else metadata_strings({field.name: want})[field.name])
    except (TypeError, ValueError, OverflowError):
        return False


def index_matches_metadata(run: IndexedRun) -> str | None:
    """The index row agrees with the MCAP's metadata record on :data:`INDEX_METADATA_FIELDS`."""
    meta = run.metadata
    for key in INDEX_METADATA_FIELDS:
        if key not in meta:
            continue
        have, want = run.row[key], meta[key]
        if not _same(INDEX_SCHEMA.field(key), have, want):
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


def samples_encoding_intact(run: IndexedRun) -> str | None:
    """With ``deep``: the samples file's footer is the one its content gives (:func:`~twomass.archive.layout.encoding_problem`)."""
    if not run.deep:
        return None
    try:  # a samples file never changes: the table read before is its content
        problem = encoding_problem(run.samples_path.read_bytes(), run.samples, (SAMPLES_ENCODING, None))  # format 1 wrote the defaults
    except PARQUET_ERRORS as exc:
        problem = f"unreadable ({reason(exc)})"
    return None if problem is None else f"samples {run.samples_file}: {problem}"


RunCheck = Callable[[IndexedRun], str | None]

def complete_run_has_every_planned_sample(run: IndexedRun) -> str | None:
    """A complete run holds exactly the samples its plan has (a target that ended early is no complete run)."""
    if run.row.get("status") != RunStatus.COMPLETE:
        return None
    plan = run.metadata.get("plan")
    planned = plan.get("n_samples") if isinstance(plan, Mapping) else None
    if planned is None or int(run.row["samples"]) == int(planned):
        return None
    return f"complete with {int(run.row['samples'])} samples, but its plan has {int(planned)}"


RUN_CHECKS: list[RunCheck] = [
    mcap_present,
    mcap_intact,
    mcap_sha256_matches_index,
    mcap_messages_match_index,
    samples_readable,
    samples_schema_matches,
    samples_name_run,
    samples_rows_match_mcap,
    mcap_metadata_names_run,
    index_file_names,
    index_matches_metadata,
    complete_run_has_every_planned_sample,
    mcap_messages_decode,
    samples_match_messages,
    samples_encoding_intact,
]
"""The checks of every indexed run, in order; a run's first problem ends its checks."""


# ---------------------------------------------------------------------------- leftovers
@dataclass(frozen=True)
class Leftover:
    """A file no finished run accounts for: of a run without an index row, a temporary file of an indexed run, a plan claim."""

    path: Path
    problem: str
    removable: bool
    """True if ``gc`` removes it: the remains of a killed write, neither being written nor complete data; a stale claim."""
    run_id: str | None = None
    """The run it belongs to (None for a claim or a temporary file of a sweep or a report)."""
    damage: bool = False
    """True if it is a problem rather than a leftover: a complete run file the index has no row for."""
    claim: bool = False
    """A plan claim (gc takes it over for an instant before it removes it)."""
    lock: Path | None = None
    """The lock its writer would hold (a sweep's, a report's): gc removes it only holding that lock itself."""


_ORPHAN_COMPLETE = ("a complete run file without an index row: its index row was deleted or lost "
                    "(restore the index from a backup; gc keeps the file)")


def _complete_orphan(files: Mapping[str, Path]) -> bool:
    """True if a run without an index row has a complete, readable MCAP: a run the index lost."""
    from .mcapio import check_file

    mcap = files.get("mcap")
    return mcap is not None and check_file(mcap).ok


def leftovers(archive: Layout, indexed: set[str], under_lock: bool = False) -> list[Leftover]:
    """The files on disk that no finished run accounts for.

    A run's temporary MCAP whose index row exists while its final MCAP does not is
    no leftover: its commit was interrupted (see :func:`complete_commits`).

    Parameters
    ----------
    archive : Layout
        The archive.
    indexed : set of str
        The run ids of the index (which must be trustworthy: without it every run file would be a leftover).
    under_lock : bool
        The caller holds the archive's lock (gc): no index table is being written (:func:`table_temporaries`).

    Returns
    -------
    list of Leftover
        By run id, then kind; then the plan claims, the temporary files of sweeps and the report, of the index
        tables and the marker.
    """
    found: list[Leftover] = []
    for rid, files in sorted(archive.run_files().items()):
        if rid in indexed:
            found += [Leftover(p, "leftover temporary file", True, rid) for kind, p in files.items()
                      if kind in TEMPORARY_KINDS and (kind != "partial" or "mcap" in files)]
            continue
        if writer_alive(archive.run_file(rid)):
            found += [Leftover(p, "being written", False, rid) for p in files.values()]
            continue
        if _complete_orphan(files):
            # complete data the index has no row for: a writer commits its index row before its MCAP's rename,
            # so the row was deleted or lost.  A problem, never garbage: gc keeps the files
            mcap = files["mcap"]
            found.append(Leftover(mcap, _ORPHAN_COMPLETE, False, rid, damage=True))
            found += [Leftover(p, f"belongs to {mcap.relative_to(archive.root)}, a complete run without an index row", False, rid)
                      for p in files.values() if p != mcap]
            continue
        # without an index row and without a complete MCAP a run never finished: its files are leftovers, not damage
        for kind, p in files.items():
            if "partial" in kind:
                found.append(Leftover(p, "leftover of a killed write", True, rid))
            else:
                found.append(Leftover(p, "orphan: no index row (the writer was killed before finishing)", True, rid))
    for claim in claim_files(archive):
        if claim_held(claim):
            found.append(Leftover(claim, "plan claimed by a running campaign", False, claim=True))
        else:
            found.append(Leftover(claim, "stale plan claim (its campaign is gone)", True, claim=True))
    return found + writer_temporaries(archive) + table_temporaries(archive, under_lock)


def table_temporaries(archive: Layout, under_lock: bool = False) -> list[Leftover]:
    """The temporary files of the index tables and of the marker (``index/.<table>.parquet.partial``,
    ``.twomass-archive.json.partial``).

    They are written under the archive's lock only (a run's commit, an upsert of the metrics, the marker), so
    one found while no process holds the lock -- or by gc, which holds it (``under_lock``) -- is what a writer
    killed in the middle of that write left: removable.  While the lock is held by another process it may
    be being written.
    """
    live = not under_lock and held(archive.lock_path)  # probed first: a write that starts after it may be listed as left
    paths = sorted(p for p in archive.index_dir.glob(".*.partial") if p.is_file()) if archive.index_dir.is_dir() else []
    marker = partial_path(archive.marker_path)
    if marker.is_file():
        paths.append(marker)
    return [Leftover(p, "being written (the archive's lock is held)" if live else "leftover of a killed write of an index table",
                     not live) for p in paths]


def writer_temporaries(archive: Layout) -> list[Leftover]:
    """The temporary files (:data:`~twomass.archive.layout.TEMPORARY_GLOB`) in each sweep's directory and in
    ``report/``: removable unless their writer (a sweep, a report) still holds the directory's lock."""
    found = []
    dirs = sorted(p for p in archive.sweeps_dir.iterdir() if p.is_dir()) if archive.sweeps_dir.is_dir() else []
    for d, what in [*((d, f"sweep '{d.name}'") for d in dirs), (archive.report_dir, "report")]:
        if not d.is_dir():
            continue
        live = held(d / LOCK)
        for p in sorted(d.rglob(TEMPORARY_GLOB)):
            if p.is_file():
                found.append(Leftover(p, f"being written (the {what} is running)" if live else
                                      f"leftover temporary file of a killed {what}", not live, lock=d / LOCK))
    return found


def complete_commits(archive: Layout, index: RunIndex) -> list[str]:
    """Complete the commits that writers killed between their index row and their MCAP's rename left.

    Call under the archive's lock.  An indexed run whose final MCAP is missing, and
    whose temporary MCAP no live writer holds and has the sha256 its index row
    recorded, gets its MCAP renamed into place.

    Parameters
    ----------
    archive : Layout
        The archive.
    index : RunIndex
        Its run index (readable).

    Returns
    -------
    list of str
        The MCAP files put in place, relative to the root.

    Raises
    ------
    ArchiveError
        If a rename fails.
    """
    if not archive.runs_dir.is_dir():
        return []
    partials = sorted(p for p in archive.runs_dir.iterdir() if p.name.startswith(".") and p.name.endswith(".mcap.partial"))
    if not partials:
        return []
    table = index.table()
    sha = dict(zip(table.column("run_id").to_pylist(), table.column("sha256").to_pylist(), strict=True))
    done = []
    for p in partials:
        rid = p.name[1:-len(".mcap.partial")]
        final = archive.run_file(rid)
        if rid not in sha or final.exists() or writer_alive(final):
            continue  # not committed, complete already, or still committing
        try:
            if sha256_file(p) != sha[rid]:
                continue  # not what was committed: verify says so
            p.replace(final)
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise ArchiveError(f"cannot complete the commit of run {rid} (rename {p.name}): {reason(exc)}") from None
        fsync_dir(archive.runs_dir)
        done.append(str(final.relative_to(archive.root)))
    return done


# ---------------------------------------------------------------------------- the drivers
def _read_index(index: RunIndex) -> tuple[pd.DataFrame, str | None]:
    """The run index, and what is wrong with it: unreadable, or missing while run files exist."""
    try:
        frame = index.frame()
    except ArchiveError as exc:
        return INDEX_SCHEMA.empty_table().to_pandas(), str(exc)
    lost = index.orphans()
    if lost:
        return frame, (f"the run index is missing but runs/ holds {len(lost)} "
                       "run file(s) (restore it from a backup; gc refuses to run meanwhile)")
    return frame, None


def _indexed_now(index: RunIndex) -> set[str]:
    """The run ids of the index as it is now (empty if it cannot be read)."""
    try:
        return index.run_ids()
    except ArchiveError:
        return set()


def verify(archive: Layout, index: RunIndex, deep: bool = False) -> VerifyReport:
    """Check the archive; touches nothing, takes no lock.

    Parameters
    ----------
    archive : Layout
        The archive.
    index : RunIndex
        Its run index.
    deep : bool
        Also decode every MCAP message and compare the samples parquet with it value
        by value, and check the samples files' footers.

    Returns
    -------
    VerifyReport
        The problems of the run index, of :data:`ARCHIVE_CHECKS`, of every indexed
        run (its first failed check of :data:`RUN_CHECKS`) and the complete runs
        without an index row; and the leftovers -- none while the index is not trustworthy.
    """
    rep = VerifyReport()
    frame, index_problem = _read_index(index)
    if index_problem is not None:
        rep.problems.append({"file": INDEX_REL, "problem": index_problem})
    for archive_check in ARCHIVE_CHECKS:
        rep.problems += archive_check(archive, frame)
    for record in frame.to_dict("records"):
        rep.checked += 1
        run = IndexedRun(archive, {str(k): v for k, v in record.items()}, deep)
        if run.committing:  # its index row is written, the rename comes next
            rep.leftovers.append({"file": str(partial_path(archive.run_file(run.run_id)).relative_to(archive.root)), "problem": "being committed",
                                  "removable": False})  # its live writer renames it; gc neither completes nor removes it
            continue
        for check in RUN_CHECKS:
            problem = check(run)
            if problem:
                rep.problems.append({"run_id": run.run_id, "problem": problem})
                break
    if index_problem is None:  # without a trustworthy index no run file is a leftover
        indexed = set(frame["run_id"])
        found = leftovers(archive, indexed)
        late = _indexed_now(index) - indexed if any(x.run_id is not None for x in found) else set()
        for x in found:
            if x.run_id in late:  # committed while this ran (its row is written before its MCAP's rename)
                continue
            if x.damage:
                rep.problems.append({"file": str(x.path.relative_to(archive.root)), "problem": x.problem})
            else:
                rep.leftovers.append({"file": str(x.path.relative_to(archive.root)), "problem": x.problem, "removable": x.removable})
    return rep


def _indexed_for_gc(index: RunIndex) -> set[str]:
    """The run ids of a trustworthy index, or an ArchiveError saying gc removed nothing."""
    try:
        index.check()
        return index.run_ids()
    except ArchiveError as exc:
        raise ArchiveError(f"gc removed nothing: {exc}") from None


def gc(archive: Layout, index: RunIndex, dry_run: bool = False) -> list[str]:
    """Remove the removable :func:`leftovers` (see :meth:`Archive.gc`), under the archive's lock.

    Under the lock no writer creates its temporary file or commits, so a run whose
    writer is alive at the test stays so until gc is done, and a run without an
    index row cannot gain one meanwhile: gc never removes a file of a run that may
    still commit.  It first completes interrupted commits (:func:`complete_commits`).

    Parameters
    ----------
    archive : Layout
        The archive.
    index : RunIndex
        Its run index.
    dry_run : bool
        Only list what would be removed (without the lock: nothing changes).

    Returns
    -------
    list of str
        The files removed (or that would be), relative to the archive root.

    Raises
    ------
    ArchiveError
        Removing nothing, if the run index is unreadable, or missing while run files
        exist, or the archive is read-only; if a file cannot be removed.
    """
    if dry_run:
        indexed = _indexed_for_gc(index)
        return [str(x.path.relative_to(archive.root)) for x in leftovers(archive, indexed) if x.removable]
    removed: list[str] = []
    with archive_lock(archive):
        indexed = _indexed_for_gc(index)
        complete_commits(archive, index)
        for x in leftovers(archive, indexed, under_lock=True):
            if not x.removable:
                continue
            rel = str(x.path.relative_to(archive.root))
            try:
                if x.claim:  # taken over for an instant, so never one a campaign took meanwhile
                    if not remove_stale_claim(x.path):
                        continue
                elif x.lock is not None:  # the writer's lock taken, so never a file of a sweep or report started meanwhile
                    fd = hold_file(x.lock, wait=False)
                    if fd is None:
                        continue
                    try:
                        x.path.unlink()
                    finally:
                        release_file(fd, x.lock)
                else:
                    x.path.unlink()
            except FileNotFoundError:
                continue
            except OSError as exc:
                done = f"gc removed {len(removed)} file(s), then" if removed else "gc removed nothing:"
                raise ArchiveError(f"{done} cannot remove {rel}: {reason(exc)}") from None
            removed.append(rel)
    return removed
