"""Bringing a committed run whose files disagree back to a consistent state (``twomass archive repair``).

A run is committed with the same samples in its MCAP, its samples file and its
index row (the writer holds interrupts while a batch goes into its files and
during the commit: :func:`twomass.processes.deferred_interrupts`).  Archives
written before that, or damaged otherwise, may hold runs whose MCAP has more
messages than the index says, or a complete run with fewer samples than its
plan.  A repair keeps the samples every file holds (the first ``n`` of each,
``n`` the smallest count), marks the run ``aborted`` with the reason, and writes
it anew through :class:`~twomass.archive.writer.RunWriter` (its row replaced
under the archive's lock, its files renamed over the old ones).  What cannot be
read is left alone and reported: ``verify`` keeps saying so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..errors import ArchiveError, reason
from ..status import RunStatus
from ..timestamps import parse_utc
from .index import RunIndex
from .layout import Layout
from .parquetio import PARQUET_ERRORS, read_parquet
from .schemas import SAMPLE_COLUMNS
from .writer import RunWriter

__all__ = ["Repair", "disagreeing_runs", "repair"]

MEDIA_TYPES = {".json": "application/json", ".toml": "application/toml"}
"""The attachments' media types, by the name's suffix (as the engine attaches them)."""


@dataclass(frozen=True)
class Repair:
    """One run to repair (or repaired): its counts and what it becomes."""

    run_id: str
    mcap_messages: int
    samples_rows: int
    index_samples: int
    planned: int | None
    keep: int
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def _counts(layout: Layout, row: dict[str, Any]) -> tuple[int, int, int | None, dict[str, Any]]:
    """MCAP messages, samples rows, planned samples and the MCAP's metadata of an indexed run (raises if unreadable)."""
    from .mcapio import check_file

    check = check_file(layout.root / row["mcap"])
    if not check.ok or check.metadata is None:
        raise ArchiveError(check.problem or "no metadata")
    rows = read_parquet(layout.root / row["samples_file"], columns=["k"]).num_rows
    plan = check.metadata.get("plan")
    planned = int(plan["n_samples"]) if isinstance(plan, dict) and "n_samples" in plan else None
    return check.messages, rows, planned, check.metadata


def disagreeing_runs(layout: Layout, index: RunIndex) -> tuple[list[Repair], list[str]]:
    """The indexed runs whose MCAP, samples file and index row disagree on their samples, or that are complete
    with fewer samples than planned; and the runs that could not be read (one line each)."""
    found, unreadable = [], []
    for record in index.frame().to_dict("records"):
        row = {str(k): v for k, v in record.items()}
        rid = str(row["run_id"])
        try:
            n_m, n_p, planned, _meta = _counts(layout, row)
        except (ArchiveError, OSError, *PARQUET_ERRORS) as exc:
            unreadable.append(f"{rid}: {reason(exc)}")
            continue
        n_i = int(row["samples"])
        short = row["status"] == RunStatus.COMPLETE and planned is not None and n_i != planned
        if n_m == n_p == n_i and not short:
            continue
        keep = min(n_m, n_p, n_i)
        why = (f"repaired: its files disagreed (MCAP {n_m} samples, samples file {n_p}, index {n_i}); kept the {keep} they all hold"
               if not n_m == n_p == n_i else f"repaired: complete with {n_i} of its {planned} planned samples")
        found.append(Repair(rid, n_m, n_p, n_i, planned, keep, why))
    return found, unreadable


def repair(layout: Layout, index: RunIndex, dry_run: bool = False) -> tuple[list[Repair], list[str]]:
    """Repair every run of :func:`disagreeing_runs` (see the module docstring); with ``dry_run`` only list them.

    Returns
    -------
    tuple
        The repairs (made or, with ``dry_run``, to be made) and the runs that could not be read.

    Raises
    ------
    ArchiveError
        If the index cannot be read, or a run cannot be written anew (the archive read-only, a full disk);
        what was repaired before stays repaired.
    """
    index.check()
    todo, unreadable = disagreeing_runs(layout, index)
    if dry_run:
        return todo, unreadable
    from .mcapio import read_attachments

    rows = {str(r["run_id"]): {str(k): v for k, v in r.items()} for r in index.frame().to_dict("records")}
    for rep in todo:
        row = rows[rep.run_id]
        _, _, _, meta = _counts(layout, row)
        mcap = layout.root / row["mcap"]
        table = read_parquet(layout.root / row["samples_file"], columns=list(SAMPLE_COLUMNS)).slice(0, rep.keep)
        cols = {c: table.column(c).to_numpy() for c in SAMPLE_COLUMNS}
        atts = {name: (MEDIA_TYPES.get(name[name.rfind("."):], "application/octet-stream"), data)
                for name, data in read_attachments(mcap).items()}
        keep_meta = {k: v for k, v in meta.items() if k not in ("status", "reason", "samples", "finished_utc")}
        start_ns = int(parse_utc(str(meta["started_utc"])).timestamp() * 1e9) if meta.get("started_utc") else None
        writer = RunWriter(layout, index, keep_meta, atts, start_ns=start_ns, replace=True)
        if rep.keep:
            writer.append(cols)
        extra = {k: v for k, v in meta.items() if k == "driver_end"}
        writer.finish(RunStatus.ABORTED, rep.reason, extra)
    return todo, unreadable
