"""Evaluating archived runs: the metrics table, idempotent and incremental.

The archive's ``metrics`` table holds one row per evaluated run.  A run is
(re)evaluated when it has no row yet or its row is stale: computed by another
metrics version, for another evaluation window or another run file (sha256).
Runs whose files do not match the index are reported and skipped.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pandas as pd

from ..archive import Archive, check_run_id
from ..errors import ArchiveError, InputError
from ..files import sha256_file
from ..status import RunStatus
from .metrics import METRICS_VERSION, run_metrics

__all__ = ["METRICS_TABLE", "Evaluation", "evaluate_archive", "metrics_table"]

METRICS_TABLE = "metrics"


@dataclass
class Evaluation:
    """What ``evaluate`` did: run ids evaluated now, already up to date, and skipped with the reason."""

    evaluated: list[str] = field(default_factory=list)
    up_to_date: list[str] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    rows: pd.DataFrame = field(default_factory=pd.DataFrame)

    def to_dict(self) -> dict:
        return {"evaluated": self.evaluated, "up_to_date": self.up_to_date, "skipped": self.skipped,
                "metrics": self.rows.to_dict(orient="records") if not self.rows.empty else []}


def metrics_table(archive: Archive) -> pd.DataFrame:
    """The stored metrics (possibly empty)."""
    return archive.read_table(METRICS_TABLE)


def _stale(row: pd.Series, idx_row, size: int) -> bool:
    """Computed by another metrics version, for another window, another file -- or the file changed size."""
    return (int(row["metrics_version"]) != METRICS_VERSION or row["sha256"] != idx_row.sha256
            or int(row.get("mcap_bytes", -1)) != size
            or not np.isclose(row["eval_start_s"], idx_row.eval_start_s) or not np.isclose(row["eval_stop_s"], idx_row.eval_stop_s))


def _size(path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def evaluate_archive(archive: Archive, run_ids: Iterable[str] | None = None, force: bool = False) -> Evaluation:
    """Evaluate the given runs (default: every complete run) that are missing or stale.

    Each candidate's MCAP is checked against the index (sha256) and its samples
    against the recorded count before its metrics are stored; a mismatch is
    reported in ``skipped`` and the run gets no metrics.
    """
    idx = archive.index()
    if run_ids is not None:
        wanted = [check_run_id(r) for r in run_ids]
        unknown = sorted(set(wanted) - set(idx["run_id"]))
        if unknown:
            raise InputError(f"no run {unknown[0]} in {archive.root}")
        idx = idx[idx["run_id"].isin(wanted)]
    ev = Evaluation()
    r: Any  # an index row (pandas' itertuples)
    complete = idx[idx["status"] == RunStatus.COMPLETE]
    for r in idx[idx["status"] != RunStatus.COMPLETE].itertuples(index=False):
        ev.skipped.append({"run_id": r.run_id, "problem": f"status {r.status}: {r.reason}"})
    have = metrics_table(archive)
    have = have.set_index("run_id") if not have.empty else have
    rows = []
    for r in complete.itertuples(index=False):
        path = archive.root / r.mcap
        size = _size(path)
        if not force and not have.empty and r.run_id in have.index and not _stale(have.loc[r.run_id], r, size):
            ev.up_to_date.append(r.run_id)
            continue
        try:
            if not path.is_file():
                raise ArchiveError(f"run file {r.mcap} is missing")
            if sha256_file(path) != r.sha256:
                raise ArchiveError(f"{r.mcap} differs from the index (damaged); run 'twomass archive verify'")
            s = archive.samples(r.run_id, columns=["t_s", "r_m", "y_m", "u_V"])
            if len(s) != r.samples:
                raise ArchiveError(f"samples: {len(s)} rows, index says {r.samples}")
        except ArchiveError as exc:
            ev.skipped.append({"run_id": r.run_id, "problem": str(exc)})
            continue
        m = run_metrics(s["t_s"].to_numpy(), s["r_m"].to_numpy(), s["y_m"].to_numpy(), s["u_V"].to_numpy(),
                        r.eval_start_s, r.eval_stop_s)
        rows.append({"run_id": r.run_id, "protocol": r.protocol, "controller": r.controller,
                     "delay_factor": r.delay_factor, "repetition": int(r.repetition), "driver": r.driver,
                     "config_digest": r.config_digest, "e_rms_mm": m.e_rms_mm, "e_max_mm": m.e_max_mm,
                     "u_max_V": m.u_max_V, "n": m.n, "eval_start_s": r.eval_start_s, "eval_stop_s": r.eval_stop_s,
                     "metrics_version": METRICS_VERSION, "sha256": r.sha256, "mcap_bytes": size,
                     "evaluated_utc": datetime.now(UTC).isoformat(timespec="seconds")})
        ev.evaluated.append(r.run_id)
    if rows:
        archive.upsert_table(METRICS_TABLE, pd.DataFrame(rows), key="run_id")
    table = metrics_table(archive)
    if not table.empty:
        ok = set(ev.evaluated) | set(ev.up_to_date)
        ev.rows = table[table["run_id"].isin(ok)].reset_index(drop=True)
    return ev
