"""Evaluating archived runs: the metrics table, idempotent and incremental.

The archive's ``metrics`` table holds one row per evaluated run.  A run is
(re)evaluated when it has no row yet or its row is stale: computed by another
metrics version, for another evaluation window or another run file (sha256).
Runs whose files do not match the index are reported and skipped.

Which rows are stale is decided for the whole index at once (one join, no
per-run lookups); the runs to evaluate are read, checked and evaluated in up to
:data:`EVALUATE_THREADS` threads (hashing and parquet decoding release the GIL),
with the results in index order as before.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..archive import Archive, check_run_id
from ..errors import ArchiveError, InputError
from ..files import sha256_file
from ..processes import usable_cores
from ..status import RunStatus
from .metrics import METRICS_VERSION, run_metrics

__all__ = ["EVALUATE_THREADS", "METRICS_TABLE", "Evaluation", "evaluate_archive", "metrics_table", "stale_runs"]

METRICS_TABLE = "metrics"
EVALUATE_THREADS = 2
"""Runs read and evaluated at the same time (at most; never more than the CPUs this process may use)."""


@dataclass
class Evaluation:
    """What ``evaluate`` did: run ids evaluated now, already up to date, and skipped with the reason.

    ``rows``: the metrics of the evaluated and up-to-date runs, in the stored table's order.
    """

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


def _size(path: Path) -> int:
    """The file's size [bytes], -1 if it cannot be read."""
    try:
        return path.stat().st_size
    except OSError:
        return -1


def stale_runs(complete: pd.DataFrame, have: pd.DataFrame, sizes: np.ndarray) -> np.ndarray:
    """Which complete runs need (re)evaluation, for all runs at once.

    A run is stale when it has no stored row, or its row was computed by another metrics
    version, for another evaluation window (``np.isclose``) or another run file: another
    sha256 or, where the file's size is recorded, another size (a row without one is stale).

    Parameters
    ----------
    complete : pandas.DataFrame
        Index rows (``run_id``, ``sha256``, ``eval_start_s``, ``eval_stop_s``) [s].
    have : pandas.DataFrame
        The stored metrics table (possibly empty); of duplicate run ids the last row counts.
    sizes : numpy.ndarray
        The current size of each run's MCAP file, in the order of ``complete`` [bytes] (-1: unreadable).

    Returns
    -------
    numpy.ndarray
        Boolean, one per row of ``complete``.
    """
    n = len(complete)
    if n == 0:
        return np.zeros(0, dtype=bool)
    if have.empty or "run_id" not in have.columns:
        return np.ones(n, dtype=bool)
    cols = ["run_id", "metrics_version", "sha256", "eval_start_s", "eval_stop_s"] + (["mcap_bytes"] if "mcap_bytes" in have.columns else [])
    stored = have[cols].drop_duplicates("run_id", keep="last").set_index("run_id")
    m = stored.reindex(complete["run_id"].to_numpy())
    missing = m["metrics_version"].isna().to_numpy()
    version = pd.to_numeric(m["metrics_version"], errors="coerce").to_numpy(dtype=float)
    bytes_ = pd.to_numeric(m["mcap_bytes"], errors="coerce").to_numpy(dtype=float) if "mcap_bytes" in m.columns else np.full(n, -1.0)
    with np.errstate(invalid="ignore"):
        stale = (missing | (version != METRICS_VERSION)
                 | (m["sha256"].to_numpy(dtype=object) != complete["sha256"].to_numpy(dtype=object))
                 | (bytes_ != np.asarray(sizes, dtype=float))
                 | ~np.isclose(m["eval_start_s"].to_numpy(dtype=float), complete["eval_start_s"].to_numpy(dtype=float))
                 | ~np.isclose(m["eval_stop_s"].to_numpy(dtype=float), complete["eval_stop_s"].to_numpy(dtype=float)))
    return np.asarray(stale, dtype=bool)


def _evaluate_run(archive: Archive, r: Any, size: int) -> dict[str, Any]:
    """Check one run's file against the index and compute its metrics row.

    Raises
    ------
    ArchiveError
        If the MCAP is missing or differs from the index, or the samples are unreadable or short.
    """
    path = archive.root / r.mcap
    if not path.is_file():
        raise ArchiveError(f"run file {r.mcap} is missing")
    if sha256_file(path) != r.sha256:
        raise ArchiveError(f"{r.mcap} differs from the index (damaged); run 'twomass archive verify'")
    s = archive.samples(r.run_id, columns=["t_s", "r_m", "y_m", "u_V"])
    if len(s) != r.samples:
        raise ArchiveError(f"samples: {len(s)} rows, index says {r.samples}")
    m = run_metrics(s["t_s"].to_numpy(), s["r_m"].to_numpy(), s["y_m"].to_numpy(), s["u_V"].to_numpy(),
                    r.eval_start_s, r.eval_stop_s)
    return {"run_id": r.run_id, "protocol": r.protocol, "controller": r.controller,
            "delay_factor": r.delay_factor, "repetition": int(r.repetition), "driver": r.driver,
            "config_digest": r.config_digest, "e_rms_mm": m.e_rms_mm, "e_max_mm": m.e_max_mm,
            "u_max_V": m.u_max_V, "n": m.n, "eval_start_s": r.eval_start_s, "eval_stop_s": r.eval_stop_s,
            "metrics_version": METRICS_VERSION, "sha256": r.sha256, "mcap_bytes": size,
            "evaluated_utc": datetime.now(UTC).isoformat(timespec="seconds")}


def _try_run(archive: Archive, r: Any, size: int) -> dict[str, Any] | str:
    try:
        return _evaluate_run(archive, r, size)
    except ArchiveError as exc:
        return str(exc)


def _threads(n: int) -> int:
    return max(1, min(EVALUATE_THREADS, usable_cores(), n))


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
    complete = idx[idx["status"] == RunStatus.COMPLETE].reset_index(drop=True)
    for r in idx[idx["status"] != RunStatus.COMPLETE].itertuples(index=False):
        ev.skipped.append({"run_id": r.run_id, "problem": f"status {r.status}: {r.reason}"})
    have = metrics_table(archive)
    sizes = np.array([_size(archive.root / p) for p in complete["mcap"]], dtype=np.int64)
    stale = np.ones(len(complete), dtype=bool) if force else stale_runs(complete, have, sizes)
    ev.up_to_date = complete.loc[~stale, "run_id"].tolist()
    todo = [(r, int(size)) for r, size, s in zip(complete.itertuples(index=False), sizes, stale, strict=True) if s]
    if len(todo) > 1 and _threads(len(todo)) > 1:
        with ThreadPoolExecutor(max_workers=_threads(len(todo)), thread_name_prefix="twomass-evaluate") as pool:
            results = list(pool.map(lambda job: _try_run(archive, *job), todo))
    else:
        results = [_try_run(archive, *job) for job in todo]
    rows = []
    for (r, _), res in zip(todo, results, strict=True):
        if isinstance(res, str):
            ev.skipped.append({"run_id": r.run_id, "problem": res})
        else:
            rows.append(res)
            ev.evaluated.append(r.run_id)
    if rows:
        archive.upsert_table(METRICS_TABLE, pd.DataFrame(rows), key="run_id")
        have = metrics_table(archive)
    if not have.empty:
        ok = set(ev.evaluated) | set(ev.up_to_date)
        ev.rows = have[have["run_id"].isin(ok)].reset_index(drop=True)
    return ev
