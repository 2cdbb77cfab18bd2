"""Writing one run: its MCAP streamed to a locked temporary file, then its samples, then its commit.

The order is the archive's commit protocol (see :mod:`twomass.archive.layout`):
the MCAP is written to ``runs/.<run_id>.mcap.partial`` under the writer's
lock (the file created under the archive's lock), the samples parquet is
written whole, and then, under the archive's lock, the index row -- the
commit -- is appended and the MCAP renamed into place.  The writer lets go of
its lock last.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from types import TracebackType
from typing import Any, Self

import numpy as np

from .. import __version__
from ..errors import ArchiveError, InputError
from ..files import fsync_dir
from ..processes import deferred_interrupts
from ..record import log_times_ns, metadata_strings, status_message
from ..status import RunStatus
from ..timestamps import parse_utc, utc_from_ns
from .ids import check_name, check_run_id, new_run_id
from .index import RunIndex
from .layout import Layout, mcap_rel, partial_path, samples_rel
from .lock import archive_lock, create_held
from .parquetio import encode_parquet, write_encoded
from .schemas import SAMPLE_COLUMNS, SAMPLES_ENCODING, samples_table

__all__ = ["FAULT_POINTS", "RunWriter"]

FAULT_POINTS = ("batch_in_mcap", "samples_written", "index_written")
"""The instants a crash test can stop a writer at (:attr:`RunWriter.fault`): a batch in the MCAP, not yet in
the columns; in the commit, after the samples file and before the index row; after the index row and before
the MCAP's rename."""


_ENCODER: list[ThreadPoolExecutor] = []
os.register_at_fork(after_in_child=_ENCODER.clear)  # a forked worker starts its own thread


def _encoder() -> ThreadPoolExecutor:
    """The thread that encodes the runs' samples parquet (pyarrow releases the GIL), one per process."""
    if not _ENCODER:
        _ENCODER.append(ThreadPoolExecutor(1, thread_name_prefix="twomass-parquet"))
    return _ENCODER[0]


class RunWriter:
    """Writes one run: MCAP streamed to a locked temporary file, samples, then the index row.

    Use as a context manager; leaving it with an exception finishes the run as
    ``failed`` (or ``aborted`` for KeyboardInterrupt) with its partial samples.

    Parameters
    ----------
    archive : Layout
        The archive the run goes to (its paths).
    index : RunIndex
        Its run index, which the commit appends to.
    meta : mapping
        The run's metadata; needs ``protocol``, ``controller``, ``delay_factor``
        and ``repetition``, may name the ``run_id``.
    attachments : mapping
        ``name -> (media type, content)`` stored in the MCAP.
    start_ns : int, optional
        The run's start [ns since the epoch] (default now; a repair keeps the run's own).
    replace : bool
        The run is indexed already and this writes it anew (:mod:`twomass.archive.repair`): its commit
        replaces its index row and its files.

    Raises
    ------
    InputError
        If the metadata lacks a required key or names an invalid protocol, controller or run id.
    ArchiveError
        If the run is already being written or the archive is read-only.
    """

    def __init__(self, archive: Layout, index: RunIndex, meta: Mapping[str, Any],
                 attachments: Mapping[str, tuple[str, bytes]], *, start_ns: int | None = None, replace: bool = False) -> None:
        self.archive = archive
        self._index = index
        self._replace = replace
        self.meta = dict(meta)
        for key in ("protocol", "controller", "delay_factor", "repetition"):
            if key not in self.meta:
                raise InputError(f"run metadata lacks '{key}'")
        check_name("protocol", self.meta["protocol"])
        check_name("controller", self.meta["controller"])
        self.run_id: str = self.meta.get("run_id") or new_run_id(self.meta["protocol"], self.meta["controller"],
                                                                 float(self.meta["delay_factor"]), int(self.meta["repetition"]))
        check_run_id(self.run_id)
        self.meta["run_id"] = self.run_id
        self.start_ns: int = time.time_ns() if start_ns is None else int(start_ns)
        """The run's start [ns since the epoch, UTC]: sample ``k`` is logged at ``start_ns + k * Ts``."""
        self.meta.setdefault("started_utc", utc_from_ns(self.start_ns))
        self.meta.setdefault("software_version", __version__)
        self.meta.setdefault("host", socket.gethostname())
        self._final = archive.run_file(self.run_id)
        self._partial = partial_path(self._final)
        try:
            # held until after the commit: tells gc the writer is alive.  Created under the archive's
            # lock, so that gc (which works under it) never sees the file before it is locked.
            with archive_lock(archive):
                fd = create_held(self._partial)
        except FileExistsError:
            raise ArchiveError(f"run {self.run_id} is already being written") from None
        except OSError as exc:
            raise ArchiveError(f"archive directory {archive.root} is read-only ({exc.strerror})") from None
        from .mcapio import McapRunWriter

        self._file = os.fdopen(fd, "w+b")
        self._mcap = McapRunWriter(self._file)
        for name, (media_type, data) in attachments.items():
            self._mcap.add_attachment(name, media_type, data, self.start_ns)
        self._mcap.write_status(self.start_ns, status_message(self.meta, RunStatus.RUNNING))
        Ts = float(self.meta.get("Ts_s", np.nan))
        self._Ts_s = Ts if np.isfinite(Ts) and Ts > 0 else None
        self._cols: dict[str, list[np.ndarray]] = {c: [] for c in SAMPLE_COLUMNS}
        self.count = 0
        self._last_log_ns = self.start_ns
        self.finished: dict[str, Any] | None = None
        self.fault: Callable[[str], None] | None = None
        """A crash test's hook, called with each of :data:`FAULT_POINTS` as the commit passes it (it may raise)."""

    def restart_clock(self) -> None:
        """The run starts now, not when the writer was made (it waited, e.g. for a live viewer): :attr:`start_ns`
        and ``started_utc`` become now, so that sample ``k`` is logged at ``now + k * Ts``.

        Raises
        ------
        ArchiveError
            If a sample was appended already.
        """
        if self.count:
            raise ArchiveError(f"run {self.run_id} has samples: its start cannot move")
        self.start_ns = self._last_log_ns = time.time_ns()
        self.meta["started_utc"] = utc_from_ns(self.start_ns)

    def append(self, cols: Mapping[str, np.ndarray], published_ns: int | None = None) -> None:
        """Append samples.

        Parameters
        ----------
        cols : mapping
            ``k`` and the sample fields, arrays of one length (``x1_m`` and any
            other missing field are NaN).
        published_ns : int, optional
            When the driver handed these samples over [ns since the epoch, UTC]
            (the MCAP messages' publish time); default now.

        Raises
        ------
        ArchiveError
            If the run is finished.
        """
        if self.finished is not None:
            raise ArchiveError(f"run {self.run_id} is finished")
        with deferred_interrupts():  # the batch goes into the MCAP and the columns together, or into neither
            self._append(cols, published_ns)

    def _append(self, cols: Mapping[str, np.ndarray], published_ns: int | None) -> None:
        k = np.asarray(cols["k"], dtype=np.int64)
        n = k.size
        data = {c: np.asarray(cols.get(c, np.full(n, np.nan)), dtype=np.float64) for c in SAMPLE_COLUMNS[1:]}
        if self._Ts_s is not None:
            log_ns = log_times_ns(self.start_ns, k, self._Ts_s)
        else:  # no period recorded (an imported run): the samples' own times
            log_ns = np.int64(self.start_ns) + np.round(np.nan_to_num(data["t_s"]) * 1e9).astype(np.int64)
        self._mcap.write_samples(data, log_ns, time.time_ns() if published_ns is None else published_ns)
        self._at("batch_in_mcap")
        self._last_log_ns = int(log_ns[-1]) if n else self._last_log_ns
        self._cols["k"].append(k)
        for c, v in data.items():
            self._cols[c].append(v)
        self.count += n

    def finish(self, status: str, reason: str = "", extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Close the run and commit it: MCAP, samples, then its index row.

        Parameters
        ----------
        status : str
            ``complete``, ``aborted`` or ``failed``.
        reason : str
            Why it was aborted or failed.
        extra : mapping, optional
            Further metadata for the MCAP's metadata record (and the index row's optional fields).

        Returns
        -------
        dict
            The run's index row (the same on every further call).
        """
        if self.finished is not None:
            return self.finished
        with deferred_interrupts():  # a signal never lands inside the commit: it comes after it
            return self._finish(status, reason, extra)

    def _finish(self, status: str, reason: str, extra: Mapping[str, Any] | None) -> dict[str, Any]:
        a = self.archive
        if self._mcap.count != self.count:  # a batch reached one file and not the other: never commit that
            raise ArchiveError(f"run {self.run_id}: its MCAP holds {self._mcap.count} samples and its columns {self.count}; "
                               "not committed (gc removes its files)")
        finished_ns = time.time_ns()
        meta = {**self.meta, **(extra or {}), "status": status, "reason": reason, "samples": self.count,
                "finished_utc": utc_from_ns(finished_ns)}
        end_ns = self._last_log_ns + (round(self._Ts_s * 1e9) if self._Ts_s and self.count else 0)
        cols = {c: (np.concatenate(v) if v else np.zeros(0, dtype=np.int64 if c == "k" else np.float64)) for c, v in self._cols.items()}
        n = cols["k"].size
        # the samples parquet is encoded on a thread while the MCAP's last chunk is compressed, finished and synced
        encoded = _encoder().submit(encode_parquet, samples_table(self.run_id, cols), SAMPLES_ENCODING)
        self._mcap.write_status(end_ns, status_message(meta, status, reason, self.count))
        self._mcap.finish(meta)
        self._file.flush()
        os.fsync(self._file.fileno())
        sha = self._mcap.sha256  # of every byte written (the file is not read back for it)
        # samples as parquet, partitioned by protocol and controller
        samples_file = samples_rel(meta["protocol"], meta["controller"], self.run_id)
        spath = a.root / samples_file
        spath.parent.mkdir(parents=True, exist_ok=True)
        write_encoded(encoded.result(), spath)
        text = metadata_strings({k: meta.get(k, "") for k in ("driver", "config_digest", "plan_key", "software_version", "host")})
        row = {
            "run_id": self.run_id,
            "protocol": meta["protocol"],
            "controller": meta["controller"],
            "delay_factor": float(meta["delay_factor"]),
            "tau_s": float(meta.get("tau_s", float("nan"))),
            "repetition": int(meta["repetition"]),
            "seed": int(meta.get("seed", -1)),
            "driver": text["driver"],  # as the MCAP's metadata holds them (verify compares the two)
            "status": status,
            "reason": reason,
            "samples": int(n),
            "Ts_s": float(meta.get("Ts_s", float("nan"))),
            "eval_start_s": float(meta.get("eval_start_s", float("nan"))),
            "eval_stop_s": float(meta.get("eval_stop_s", float("nan"))),
            "mcap": mcap_rel(self.run_id),
            "samples_file": samples_file,
            "sha256": sha,
            "started_utc": parse_utc(meta["started_utc"]),
            "finished_utc": parse_utc(meta["finished_utc"]),
            "config_digest": text["config_digest"],
            "plan_key": text["plan_key"],
            "software_version": text["software_version"],
            "host": text["host"],
        }
        try:
            self._at("samples_written")
            self._index.append(row, then=self._rename, replace=self._replace)  # the commit: the row, then the rename
        finally:
            self._file.close()  # releases the writer lock
        self.finished = row
        return row

    def _at(self, point: str) -> None:
        """Tell the crash test's hook (:attr:`fault`) that the commit reached ``point``."""
        if self.fault is not None:
            self.fault(point)

    def _rename(self) -> None:
        """Rename the finished MCAP into place (the writer holds its lock on it, so not through files.atomic_write)."""
        self._at("index_written")
        os.replace(self._partial, self._final)
        fsync_dir(self.archive.runs_dir)

    def discard(self) -> None:
        """Drop an unfinished run entirely (nothing reaches the index)."""
        if self.finished is None:
            self._file.close()
            with contextlib.suppress(FileNotFoundError):
                self._partial.unlink()

    def __enter__(self) -> Self:
        """The writer itself."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        """Finish the run: ``complete``, ``aborted`` on KeyboardInterrupt, ``failed`` on any other exception."""
        if self.finished is None:
            if exc_type is None:
                self.finish(RunStatus.COMPLETE)
            elif issubclass(exc_type, KeyboardInterrupt):
                self.finish(RunStatus.ABORTED, "interrupted (Ctrl-C)")
            else:
                self.finish(RunStatus.FAILED, f"{exc_type.__name__}: {exc}")
