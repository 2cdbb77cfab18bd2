"""The archive: a directory of immutable runs, readable without twomass.

Layout::

    <root>/twomass-archive.json                 marker and format version
    <root>/runs/<run_id>.mcap                   one MCAP file per run (immutable)
    <root>/runs/.<run_id>.mcap.partial          a run being written (flock-ed by its writer)
    <root>/samples/protocol=<p>/controller=<c>/<run_id>.parquet   samples, hive-partitioned
    <root>/index/runs.parquet                   the run index, one row per finished run
    <root>/index/<table>.parquet                further tables (metrics)
    <root>/.lock                                serialises index updates between processes

A run is *finished* once its index row exists; the row is written last, after
the MCAP and the samples have been flushed and renamed into place.  Aborted
and failed runs are finished too, with their status, reason and partial
samples.  A leftover of a killed write is what a writer leaves before its run
is complete: the temporary ``.partial`` files, and samples or a damaged MCAP
without an index row.  ``verify`` lists leftovers, ``gc`` removes them (never
touching a run whose writer is still alive).  A *complete* MCAP without an
index row (a writer killed between its rename and the index row) is listed as
an orphan too -- the run never finished -- but ``gc`` keeps it: it holds
complete data.  A new archive starts with an empty index, so a missing or
unreadable index is always damage: ``verify`` reports it, ``gc`` and writers
refuse to work on it.

Every parquet file is written with page checksums; ``verify`` reads each one
completely with checksum verification (files written without checksums are
still read, just without that check).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import socket
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..errors import ArchiveError, InputError
from ..status import RunStatus
from .ids import check_name, check_run_id, new_run_id

if TYPE_CHECKING:  # pandas and the MCAP codec are imported where used: listing an archive needs neither
    import pandas as pd

__all__ = ["Archive", "RunWriter", "open_archive", "INDEX_SCHEMA", "SAMPLE_COLUMNS", "VerifyReport", "FORMAT_VERSION"]

FORMAT_VERSION = 1
MARKER = "twomass-archive.json"
LOCK = ".lock"
_VERIFY_HINT = "run `twomass archive verify`"

INDEX_SCHEMA = pa.schema([
    ("run_id", pa.string()),
    ("protocol", pa.string()),
    ("controller", pa.string()),
    ("delay_factor", pa.float64()),
    ("tau_s", pa.float64()),
    ("repetition", pa.int64()),
    ("seed", pa.int64()),
    ("driver", pa.string()),
    ("status", pa.string()),
    ("reason", pa.string()),
    ("samples", pa.int64()),
    ("Ts_s", pa.float64()),
    ("eval_start_s", pa.float64()),
    ("eval_stop_s", pa.float64()),
    ("mcap", pa.string()),
    ("samples_file", pa.string()),
    ("sha256", pa.string()),
    ("started_utc", pa.string()),
    ("finished_utc", pa.string()),
    ("config_digest", pa.string()),
    ("plan_key", pa.string()),
    ("software_version", pa.string()),
    ("host", pa.string()),
])

SAMPLE_COLUMNS = ("k", "t_s", "r_m", "y_m", "u_V", "u_ff_V", "d_V", "x1_m")
_SAMPLE_SCHEMA = pa.schema([("run_id", pa.dictionary(pa.int32(), pa.string())), ("k", pa.int64())]
                           + [(c, pa.float64()) for c in SAMPLE_COLUMNS[1:]])


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _reason(exc: BaseException) -> str:
    """The first line of an exception's message (or its type when it has none)."""
    text = str(getattr(exc, "strerror", None) or exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """Read a parquet file completely, verifying page checksums where the file has them.

    Parameters
    ----------
    path : Path
        The file.
    columns : list of str, optional
        Only these columns.

    Returns
    -------
    pyarrow.Table

    Raises
    ------
    OSError, pyarrow.ArrowException, ValueError
        When the file is missing, truncated, corrupt or fails a checksum.
    """
    # ParquetFile, not pq.read_table: that would import pyarrow.dataset and pandas
    with pq.ParquetFile(path, page_checksum_verification=True) as f:
        return f.read(columns=columns)


_PARQUET_ERRORS = (OSError, pa.ArrowException, ValueError, TypeError, KeyError)


def _write_parquet_atomic(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as f:
        pq.write_table(table, f, compression="zstd", write_page_checksum=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _index_row_differs(row: Any, meta: Mapping[str, Any], run_id: str) -> str:
    """What in an index row contradicts its run (file names, the MCAP's metadata record); '' if nothing."""
    expect = {"mcap": f"runs/{run_id}.mcap",
              "samples_file": f"samples/protocol={meta.get('protocol', row.protocol)}/controller={meta.get('controller', row.controller)}/{run_id}.parquet"}
    for key, want in expect.items():
        if getattr(row, key) != want:
            return f"{key} is {getattr(row, key)!r}, expected {want!r}"
    for key in ("protocol", "controller", "status", "driver", "repetition", "seed", "delay_factor", "started_utc", "finished_utc"):
        if key not in meta:
            continue
        have, want = getattr(row, key), meta[key]
        if key in ("repetition", "seed", "delay_factor"):
            same = isinstance(want, (int, float)) and float(have) == float(want)
        else:
            same = have == str(want)
        if not same:
            return f"{key} is {have!r}, the run's MCAP says {want!r}"
    return ""


@dataclass
class VerifyReport:
    """What ``verify`` found: ``problems`` are damaged or inconsistent finished runs (and an
    unreadable index); ``leftovers`` are files of runs without an index row -- remains of killed
    writes (partial files and orphans, removed by ``gc``) or runs still being written."""

    checked: int = 0
    problems: list[dict[str, str]] = field(default_factory=list)
    leftovers: list[dict[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "checked": self.checked, "problems": self.problems, "leftovers": self.leftovers}


class Archive:
    """A run archive rooted at a directory."""

    def __init__(self, root: str | Path, create: bool = False) -> None:
        self.root = Path(root).expanduser()
        marker = self.root / MARKER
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
        if not isinstance(info, dict) or info.get("format") != FORMAT_VERSION:
            fmt_ = info.get("format") if isinstance(info, dict) else None
            raise ArchiveError(f"{self.root}: archive format {fmt_!r} is not supported (expected {FORMAT_VERSION})")
        if create:  # opened for writing: refuse now if the index is damaged, before any run is made
            self.check_index()

    # ------------------------------------------------------------------ layout
    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    @property
    def samples_dir(self) -> Path:
        return self.root / "samples"

    @property
    def index_dir(self) -> Path:
        return self.root / "index"

    @property
    def index_path(self) -> Path:
        return self.index_dir / "runs.parquet"

    def table_path(self, name: str) -> Path:
        check_name("table", name)
        return self.index_dir / f"{name}.parquet"

    def _managed(self) -> list[tuple[Path, str]]:
        """The paths the archive owns, each with what it is."""
        return [(self.runs_dir, "run files (runs/)"), (self.samples_dir, "samples (samples/)"),
                (self.index_dir, "index tables (index/)"), (self.root / MARKER, f"marker file ({MARKER})"),
                (self.root / f".{MARKER}.partial", f"marker file ({MARKER})"), (self.root / LOCK, f"lock file ({LOCK})")]

    def check_output_path(self, path: str | Path) -> Path:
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

        Returns
        -------
        Path
            ``path`` unchanged, as a Path.

        Raises
        ------
        InputError
            If ``path`` is, or is inside, ``runs/``, ``samples/``, ``index/``,
            the marker file or the lock file.
        """
        out = Path(path).expanduser()
        target = out.resolve(strict=False)
        for managed, what in self._managed():
            m = managed.resolve(strict=False)
            if target == m or m in target.parents:
                raise InputError(f"refusing to write {out}: it is inside the archive's {what} at {self.root}")
        if target.is_file():
            st = target.stat()
            if st.st_nlink > 1:
                for managed, what in self._managed():
                    files = [managed] if managed.is_file() else (managed.rglob("*") if managed.is_dir() else [])
                    for f in files:
                        with contextlib.suppress(OSError):
                            fs = f.stat()
                            if (fs.st_ino, fs.st_dev) == (st.st_ino, st.st_dev):
                                raise InputError(f"refusing to write {out}: it is the same file as the archive's {f.relative_to(self.root)}")
        return out

    def _create(self) -> None:
        try:
            for d in (self.root, self.runs_dir, self.samples_dir, self.index_dir):
                d.mkdir(parents=True, exist_ok=True)
            marker = self.root / MARKER
            if not marker.exists():
                # A new archive starts with an empty run index, so that a missing index always
                # means damage (never "no run finished yet"), and the marker comes last.
                with self._locked():  # a concurrent creator may already have appended a row
                    if not self.index_path.exists():
                        _write_parquet_atomic(INDEX_SCHEMA.empty_table(), self.index_path)
                tmp = self.root / f".{MARKER}.partial"
                tmp.write_text(json.dumps({"format": FORMAT_VERSION, "created_utc": _utc_now(), "software": f"twomass {__version__}"}))
                os.replace(tmp, marker)
        except PermissionError:
            raise ArchiveError(f"archive directory {self.root} is not writable") from None
        except OSError as exc:
            if exc.errno in (errno.EROFS, errno.EACCES):
                raise ArchiveError(f"archive directory {self.root} is read-only") from None
            raise ArchiveError(f"cannot create the archive at {self.root}: {exc.strerror}") from None
        if not os.access(self.root, os.W_OK) or not os.access(self.runs_dir, os.W_OK):
            raise ArchiveError(f"archive directory {self.root} is read-only")

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        try:
            fd = os.open(self.root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except IsADirectoryError:
            raise ArchiveError(f"the archive's lock file {self.root / LOCK} is a directory (remove it)") from None
        except OSError as exc:
            if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                raise ArchiveError(f"archive directory {self.root} is read-only ({exc.strerror})") from None
            raise ArchiveError(f"cannot open the archive's lock file {self.root / LOCK}: {_reason(exc)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    # ------------------------------------------------------------------ reading
    def _read_index_file(self, path: Path, what: str, columns: list[str] | None = None) -> pa.Table:
        """Read one parquet file of the archive, any failure as an :class:`ArchiveError` naming it."""
        try:
            return _read_parquet(path, columns)
        except _PARQUET_ERRORS as exc:
            raise ArchiveError(f"{what} {path} is unreadable ({_reason(exc)}); {_VERIFY_HINT}") from None

    def index_table(self) -> pa.Table:
        """All finished runs (complete, aborted, failed), one row each, as an Arrow table.

        Returns
        -------
        pyarrow.Table
            With :data:`INDEX_SCHEMA`; empty when the archive has no index yet.

        Raises
        ------
        ArchiveError
            If ``index/runs.parquet`` is unreadable, fails its checksums or has another schema.
        """
        if not self.index_path.exists():
            return INDEX_SCHEMA.empty_table()
        t = self._read_index_file(self.index_path, "the run index")
        try:
            return t.cast(INDEX_SCHEMA)
        except _PARQUET_ERRORS as exc:
            raise ArchiveError(f"the run index {self.index_path} has an unexpected schema ({_reason(exc)}); {_VERIFY_HINT}") from None

    def _final_mcaps(self) -> list[Path]:
        if not self.runs_dir.is_dir():
            return []
        return sorted(p for p in self.runs_dir.iterdir() if p.name.endswith(".mcap") and not p.name.startswith("."))

    def check_index(self) -> None:
        """Refuse to work on an archive whose run index is unreadable, or missing while runs exist.

        Raises
        ------
        ArchiveError
            Naming the index file and suggesting ``twomass archive verify``.
        """
        self.index_table()
        n = len(self._unindexed_without_index())
        if n:
            raise ArchiveError(f"the run index {self.index_path} is missing but {self.runs_dir} holds {n} run file(s); {_VERIFY_HINT}")

    def _unindexed_without_index(self) -> list[Path]:
        """With no index file: the finished MCAPs whose writer is gone (empty if the index exists).

        A writer holds its lock from before the rename of its MCAP until its index row is
        written, so a first run still between the two is not mistaken for a lost index.
        """
        if self.index_path.exists():
            return []
        dead = [m for m in self._final_mcaps() if not self._writer_alive({"mcap": m})]
        return dead if dead and not self.index_path.exists() else []

    def index(self) -> "pd.DataFrame":
        """All finished runs (complete, aborted, failed), one row each."""
        return self.index_table().to_pandas()

    def runs_table(self, protocol: str | None = None, controller: str | None = None, delay_factor: float | None = None,
                   status: str | None = None, driver: str | None = None, repetition: int | None = None) -> pa.Table:
        """The index filtered by equality on the given columns (delay to 1e-9), as an Arrow table."""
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
             status: str | None = None, driver: str | None = None, repetition: int | None = None) -> "pd.DataFrame":
        """The index filtered by equality on the given columns (delay to 1e-9)."""
        return self.runs_table(protocol, controller, delay_factor, status, driver, repetition).to_pandas()

    def row(self, run_id: str) -> "pd.Series":
        check_run_id(run_id)
        df = self.index()
        hit = df[df["run_id"] == run_id]
        if hit.empty:
            raise ArchiveError(f"no run {run_id} in {self.root}")
        return hit.iloc[0]

    def mcap_path(self, run_id: str) -> Path:
        return self.root / str(self.row(run_id)["mcap"])

    def metadata(self, run_id: str) -> dict[str, Any]:
        """The run's metadata record, read from its MCAP file."""
        from .mcapio import read_metadata

        path = self.mcap_path(run_id)
        try:
            return read_metadata(path)
        except Exception as exc:  # damaged files are reported, not raised as tracebacks
            raise ArchiveError(f"run {run_id}: cannot read {path.name}: {exc}") from None

    def attachments(self, run_id: str) -> dict[str, bytes]:
        from .mcapio import read_attachments

        path = self.mcap_path(run_id)
        try:
            return read_attachments(path)
        except Exception as exc:
            raise ArchiveError(f"run {run_id}: cannot read {path.name}: {exc}") from None

    def samples(self, run_id: str, columns: list[str] | None = None) -> "pd.DataFrame":
        """The run's samples from parquet: ``k, t_s, r_m, y_m, u_V, u_ff_V, d_V, x1_m``."""
        row = self.row(run_id)
        path = self.root / str(row["samples_file"])
        try:
            tab = _read_parquet(path, columns=columns or list(SAMPLE_COLUMNS))
        except _PARQUET_ERRORS as exc:
            raise ArchiveError(f"run {run_id}: cannot read its samples {row['samples_file']} ({_reason(exc)}); {_VERIFY_HINT}") from None
        return tab.to_pandas()

    # ------------------------------------------------------------------ tables (metrics, ...)
    def read_table(self, name: str) -> "pd.DataFrame":
        import pandas as pd

        path = self.table_path(name)
        if not path.exists():
            return pd.DataFrame()
        return self._read_index_file(path, f"the table {name}").to_pandas()

    def upsert_table(self, name: str, rows: "pd.DataFrame", key: str = "run_id") -> None:
        """Insert or replace rows (by ``key``) of a derived table, atomically and under the lock."""
        import pandas as pd

        path = self.table_path(name)
        with self._locked():
            old = self.read_table(name)
            if not old.empty:
                old = old[~old[key].isin(rows[key])]
                rows = pd.concat([old, rows], ignore_index=True)
            rows = rows.sort_values(key).reset_index(drop=True)
            _write_parquet_atomic(pa.Table.from_pandas(rows, preserve_index=False), path)

    # ------------------------------------------------------------------ writing
    def begin_run(self, meta: Mapping[str, Any], attachments: Mapping[str, tuple[str, bytes]] | None = None) -> "RunWriter":
        """Start writing a run.  ``meta`` needs protocol, controller, delay_factor, repetition.

        Refuses (:class:`ArchiveError`) before writing anything if the run index is damaged.
        """
        self.check_index()
        return RunWriter(self, meta, attachments or {})

    def _append_index(self, row: dict[str, Any]) -> None:
        with self._locked():
            new = pa.Table.from_pylist([row], schema=INDEX_SCHEMA)
            if self.index_path.exists():
                old = self.index_table()
                if row["run_id"] in set(old.column("run_id").to_pylist()):
                    raise ArchiveError(f"run {row['run_id']} is already in the index")
                new = pa.concat_tables([old, new])
            _write_parquet_atomic(new, self.index_path)
            _fsync_dir(self.index_dir)

    # ------------------------------------------------------------------ integrity
    def _run_files(self) -> dict[str, dict[str, Path]]:
        """Every file on disk that belongs to some run id, by kind."""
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

    @staticmethod
    def _writer_alive(files: Mapping[str, Path]) -> bool:
        """True if some process holds the writer's lock on this run's MCAP."""
        for kind in ("partial", "mcap"):
            p = files.get(kind)
            if p is None:
                continue
            try:
                fd = os.open(p, os.O_RDONLY)
            except OSError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                fcntl.flock(fd, fcntl.LOCK_UN)
            except BlockingIOError:
                return True
            finally:
                os.close(fd)
        return False

    def _complete_orphan(self, files: Mapping[str, Path]) -> bool:
        """True if a run without an index row has a complete, readable MCAP: a run the index lost."""
        from .mcapio import check_file

        mcap = files.get("mcap")
        return mcap is not None and check_file(mcap).ok

    def verify(self, deep: bool = False) -> VerifyReport:
        """Check the archive; touches nothing.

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
        from .mcapio import SAMPLE_FIELDS, check_file, read_samples

        rep = VerifyReport()
        index_rel = str(self.index_path.relative_to(self.root))
        index_ok = True
        try:
            idx = self.index()
        except ArchiveError as exc:
            rep.problems.append({"file": index_rel, "problem": str(exc)})
            idx = INDEX_SCHEMA.empty_table().to_pandas()
            index_ok = False
        else:
            lost = self._unindexed_without_index()
            if lost:
                rep.problems.append({"file": index_rel, "problem": f"the run index is missing but runs/ holds {len(lost)} "
                                     "run file(s) (restore it from a backup; gc refuses to run meanwhile)"})
                index_ok = False
        if self.index_dir.is_dir():
            for p in sorted(self.index_dir.glob("*.parquet")):
                if p.name == self.index_path.name:
                    continue
                try:
                    _read_parquet(p)
                except _PARQUET_ERRORS as exc:
                    rep.problems.append({"file": str(p.relative_to(self.root)), "problem": f"unreadable or corrupt ({_reason(exc)})"})
        indexed = set(idx["run_id"])
        for row in idx.itertuples(index=False):
            rep.checked += 1
            rid = row.run_id
            mpath = self.root / row.mcap
            if not mpath.is_file():
                rep.problems.append({"run_id": rid, "problem": f"run file {row.mcap} is missing"})
                continue
            chk = check_file(mpath, deep=deep)
            if not chk.ok:
                rep.problems.append({"run_id": rid, "problem": f"{row.mcap}: {chk.problem}"})
                continue
            if _sha256(mpath) != row.sha256:
                rep.problems.append({"run_id": rid, "problem": f"{row.mcap}: sha256 differs from the index (file changed)"})
                continue
            if chk.messages != row.samples:
                rep.problems.append({"run_id": rid, "problem": f"{row.mcap}: {chk.messages} messages, index says {row.samples}"})
                continue
            spath = self.root / row.samples_file
            try:
                stab = _read_parquet(spath, columns=list(SAMPLE_COLUMNS))
            except _PARQUET_ERRORS as exc:
                rep.problems.append({"run_id": rid, "problem": f"samples {row.samples_file}: unreadable or corrupt ({_reason(exc)})"})
                continue
            if stab.num_rows != chk.messages:
                rep.problems.append({"run_id": rid, "problem": f"samples {row.samples_file}: {stab.num_rows} rows, MCAP has {chk.messages} messages"})
                continue
            if chk.metadata is not None and chk.metadata.get("run_id") != rid:
                rep.problems.append({"run_id": rid, "problem": f"{row.mcap}: metadata names run {chk.metadata.get('run_id')!r}"})
                continue
            differs = _index_row_differs(row, chk.metadata or {}, rid)
            if differs:
                rep.problems.append({"run_id": rid, "problem": f"index/runs.parquet: {differs}"})
                continue
            if deep:
                try:
                    msgs = read_samples(mpath)
                except Exception as exc:  # noqa: BLE001 - a damaged file is a finding, not a crash
                    rep.problems.append({"run_id": rid, "problem": f"{row.mcap}: cannot decode the messages ({_reason(exc)})"})
                    continue
                for name in SAMPLE_FIELDS:
                    pv = stab.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
                    mv = msgs[name]
                    same = (pv == mv) | (np.isnan(pv) & np.isnan(mv))
                    if not same.all():
                        k = int(np.flatnonzero(~same)[0])
                        rep.problems.append({"run_id": rid, "problem": f"samples {row.samples_file}: {name} differs from the MCAP "
                                             f"at sample {k} ({pv[k]!r} vs {mv[k]!r}) in {int((~same).sum())} sample(s)"})
                        break
        for rid, files in sorted(self._run_files().items()):
            if rid in indexed:
                extra = {k: p for k, p in files.items() if k in ("partial", "samples_partial")}
                for p in extra.values():
                    rep.leftovers.append({"file": str(p.relative_to(self.root)), "problem": "leftover temporary file"})
                continue
            live = self._writer_alive(files)
            if not index_ok:
                continue  # without a trustworthy index no run file is a leftover
            if not live and self._complete_orphan(files):
                # the writer was killed after the MCAP's rename, before its index row: not a finished run
                # (the index row is the commit), but complete data, so gc keeps it for the user to inspect
                for kind, p in files.items():
                    rep.leftovers.append({"file": str(p.relative_to(self.root)),
                                          "problem": "orphan: a complete run file without an index row (the writer was killed "
                                                     "before its index row; gc keeps it)"})
                continue
            # without an index row and without a complete MCAP a run never finished: its files are leftovers, not damage
            for kind, p in files.items():
                what = "being written" if live else ("leftover of a killed write" if "partial" in kind
                                                      else "orphan: no index row (the writer was killed before finishing)")
                rep.leftovers.append({"file": str(p.relative_to(self.root)), "problem": what})
        return rep

    def gc(self, dry_run: bool = False) -> list[str]:
        """Remove the remains of killed writes: temporary files, and files of runs without an index
        row and without a complete MCAP whose writer is gone.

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
            Removing nothing, if the run index is unreadable, or missing while run files exist.
        """
        try:
            self.check_index()
            indexed = set(self.index_table().column("run_id").to_pylist())
        except ArchiveError as exc:
            raise ArchiveError(f"gc removed nothing: {exc}") from None
        targets: list[Path] = []
        for rid, files in sorted(self._run_files().items()):
            if rid in indexed:
                targets += [p for k, p in files.items() if k in ("partial", "samples_partial")]
            elif self._writer_alive(files) or self._complete_orphan(files):
                continue  # being written, or complete data whose index row was never written: kept
            else:
                targets += list(files.values())
        removed = []
        for p in targets:
            removed.append(str(p.relative_to(self.root)))
            if not dry_run:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
        return removed


class RunWriter:
    """Writes one run: MCAP streamed to a locked temporary file, samples, then the index row.

    Use as a context manager; leaving it with an exception finishes the run as
    ``failed`` (or ``aborted`` for KeyboardInterrupt) with its partial samples.
    """

    def __init__(self, archive: Archive, meta: Mapping[str, Any], attachments: Mapping[str, tuple[str, bytes]]) -> None:
        self.archive = archive
        self.meta = dict(meta)
        for key in ("protocol", "controller", "delay_factor", "repetition"):
            if key not in self.meta:
                raise InputError(f"run metadata lacks '{key}'")
        check_name("protocol", self.meta["protocol"])
        check_name("controller", self.meta["controller"])
        self.run_id = self.meta.get("run_id") or new_run_id(self.meta["protocol"], self.meta["controller"], float(self.meta["delay_factor"]), int(self.meta["repetition"]))
        check_run_id(self.run_id)
        self.meta["run_id"] = self.run_id
        self.meta.setdefault("started_utc", _utc_now())
        self.meta.setdefault("software_version", __version__)
        self.meta.setdefault("host", socket.gethostname())
        self._partial = archive.runs_dir / f".{self.run_id}.mcap.partial"
        self._final = archive.runs_dir / f"{self.run_id}.mcap"
        try:
            fd = os.open(self._partial, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise ArchiveError(f"run {self.run_id} is already being written") from None
        except OSError as exc:
            raise ArchiveError(f"archive directory {archive.root} is read-only ({exc.strerror})") from None
        fcntl.flock(fd, fcntl.LOCK_EX)  # held until the index row exists: tells gc the writer is alive
        from .mcapio import McapRunWriter

        self._file = os.fdopen(fd, "w+b")
        self._mcap = McapRunWriter(self._file)
        for name, (media_type, data) in attachments.items():
            self._mcap.add_attachment(name, media_type, data)
        self._cols: dict[str, list[np.ndarray]] = {c: [] for c in SAMPLE_COLUMNS}
        self.count = 0
        self.finished: dict[str, Any] | None = None

    def append(self, cols: Mapping[str, np.ndarray]) -> None:
        """Append samples; ``cols`` holds ``k`` and the sample fields (``x1_m`` may be NaN)."""
        if self.finished is not None:
            raise ArchiveError(f"run {self.run_id} is finished")
        k = np.asarray(cols["k"], dtype=np.int64)
        n = k.size
        data = {c: np.asarray(cols.get(c, np.full(n, np.nan)), dtype=np.float64) for c in SAMPLE_COLUMNS[1:]}
        self._mcap.write_samples(k, data)
        self._cols["k"].append(k)
        for c, v in data.items():
            self._cols[c].append(v)
        self.count += n

    def finish(self, status: str, reason: str = "", extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Close the run with ``status`` (complete, aborted, failed); returns its index row."""
        if self.finished is not None:
            return self.finished
        a = self.archive
        meta = {**self.meta, **(extra or {}), "status": status, "reason": reason, "samples": self.count,
                "finished_utc": _utc_now()}
        self._mcap.finish(meta)
        self._file.flush()
        os.fsync(self._file.fileno())
        sha = _sha256(self._partial)
        # samples as parquet, partitioned by protocol and controller
        part = a.samples_dir / f"protocol={meta['protocol']}" / f"controller={meta['controller']}"
        part.mkdir(parents=True, exist_ok=True)
        spath = part / f"{self.run_id}.parquet"
        cols = {c: (np.concatenate(v) if v else np.zeros(0, dtype=np.int64 if c == "k" else np.float64)) for c, v in self._cols.items()}
        n = cols["k"].size
        run_col = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([self.run_id]))
        table = pa.Table.from_arrays([run_col] + [pa.array(cols[c]) for c in SAMPLE_COLUMNS], schema=_SAMPLE_SCHEMA)
        _write_parquet_atomic(table, spath)
        os.replace(self._partial, self._final)
        _fsync_dir(a.runs_dir)
        _fsync_dir(part)
        row = {
            "run_id": self.run_id,
            "protocol": meta["protocol"],
            "controller": meta["controller"],
            "delay_factor": float(meta["delay_factor"]),
            "tau_s": float(meta.get("tau_s", float("nan"))),
            "repetition": int(meta["repetition"]),
            "seed": int(meta.get("seed", -1)),
            "driver": str(meta.get("driver", "")),
            "status": status,
            "reason": reason,
            "samples": int(n),
            "Ts_s": float(meta.get("Ts_s", float("nan"))),
            "eval_start_s": float(meta.get("eval_start_s", float("nan"))),
            "eval_stop_s": float(meta.get("eval_stop_s", float("nan"))),
            "mcap": str(self._final.relative_to(a.root)),
            "samples_file": str(spath.relative_to(a.root)),
            "sha256": sha,
            "started_utc": str(meta["started_utc"]),
            "finished_utc": str(meta["finished_utc"]),
            "config_digest": str(meta.get("config_digest", "")),
            "plan_key": str(meta.get("plan_key", "")),
            "software_version": str(meta["software_version"]),
            "host": str(meta["host"]),
        }
        try:
            a._append_index(row)
        finally:
            self._file.close()  # releases the writer lock
        self.finished = row
        return row

    def discard(self) -> None:
        """Drop an unfinished run entirely (nothing reaches the index)."""
        if self.finished is None:
            self._file.close()
            with contextlib.suppress(FileNotFoundError):
                self._partial.unlink()

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.finished is None:
            if exc_type is None:
                self.finish(RunStatus.COMPLETE)
            elif issubclass(exc_type, KeyboardInterrupt):
                self.finish(RunStatus.ABORTED, "interrupted (Ctrl-C)")
            else:
                self.finish(RunStatus.FAILED, f"{exc_type.__name__}: {exc}")


def open_archive(path: str | Path, create: bool = False) -> Archive:
    """Open (or with ``create=True`` create) the archive at ``path``."""
    return Archive(path, create=create)
