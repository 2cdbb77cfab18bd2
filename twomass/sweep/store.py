"""``sweeps/<name>/`` in the archive: the spec, the versions, the results in atomic chunks, resume.

Layout::

    sweeps/<name>/sweep.json        name, digest of spec + configuration, number of points, creation time
    sweeps/<name>/spec.toml         the validated spec (what the digest covers)
    sweeps/<name>/config.toml       the full configuration (model, protocols, the nominal twin)
    sweeps/<name>/versions.json     twomass, numpy, numba, dask, distributed, python
    sweeps/<name>/chunks/<id>.parquet   results of one task, written whole or not at all (while running)
    sweeps/<name>/points.parquet    every point, one row each (when the sweep is complete)
    sweeps/<name>/report/           figures and tables
    sweeps/<name>/.lock             held by the process running the sweep

Only the process that runs the sweep (the Dask client) writes here; workers
return their results to it.  A chunk is named after the keys it holds and
written through :func:`twomass.files.atomic_write`, so a killed sweep leaves
whole chunks only, and a retried task rewrites the same chunk.  Starting the
sweep again reads the keys of ``points.parquet`` and of the chunks and runs
only the others; a completed sweep is compacted into ``points.parquet`` (the
chunks are removed after it is written; a key found twice is kept once).
"""

from __future__ import annotations

import contextlib
import errno
import json
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..archive.layout import LOCK
from ..archive.lock import hold_file, release_file
from ..config import Config, dumps_toml
from ..errors import ArchiveError, InputError
from ..files import atomic_write, atomic_write_bytes
from ..timestamps import utc_now
from .points import truth_columns
from .spec import SweepSpec

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["SweepStore", "point_schema", "versions"]

_FIXED = [
    ("key", pa.string()),
    ("index", pa.int64()),
    ("protocol", pa.string()),
    ("controller", pa.string()),
    ("delay_factor", pa.float64()),
    ("tau_s", pa.float64()),
    ("draw", pa.int64()),
    ("seed", pa.int64()),
]
_RESULTS = [
    ("e_rms_mm", pa.float64()),
    ("e_max_mm", pa.float64()),
    ("u_max_V", pa.float64()),
    ("samples", pa.int64()),
    ("status", pa.string()),
    ("stable", pa.bool_()),
    ("verdict", pa.string()),
    ("sigma_prev_mm", pa.float64()),
    ("sigma_last_mm", pa.float64()),
    ("limit_fraction", pa.float64()),
]


def point_schema(spec: SweepSpec) -> pa.Schema:
    """The columns of ``points.parquet``: the point, its drawn truth (``truth_<key>``), its results."""
    return pa.schema(_FIXED + [(c, pa.float64()) for c in truth_columns(spec)] + _RESULTS)


def versions() -> dict[str, str]:
    """Versions of what computes a sweep's numbers."""
    import dask
    import distributed
    import numba
    import numpy

    return {"twomass": __version__, "numpy": numpy.__version__, "numba": numba.__version__, "dask": dask.__version__,
            "distributed": distributed.__version__, "pyarrow": pa.__version__, "python": platform.python_version()}


def _write_table(table: pa.Table, path: Path) -> None:
    atomic_write(path, lambda p: pq.write_table(table, p, compression="zstd", write_page_checksum=True))


class SweepStore:
    """The directory of one sweep, opened by the process that runs it (it holds ``.lock``)."""

    def __init__(self, root: Path, spec: SweepSpec, cfg: Config) -> None:
        self.root = Path(root)
        self.spec = spec
        self.schema = point_schema(spec)
        self.digest = spec.digest(cfg)
        self._lock_fd: int | None = None
        try:
            self.chunks_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                raise ArchiveError(f"cannot create {self.root}: the archive is read-only") from None
            raise ArchiveError(f"cannot create {self.root}: {exc.strerror}") from None
        self._lock()
        try:
            self._check_or_write_meta(cfg)
        except BaseException:
            self.close()
            raise
        for p in self.chunks_dir.iterdir():  # temporaries of a killed write (we hold the lock: nobody writes)
            if p.name.startswith(".") and p.name.endswith(".tmp"):
                with contextlib.suppress(OSError):
                    p.unlink()

    # ------------------------------------------------------------------ layout
    @property
    def chunks_dir(self) -> Path:
        return self.root / "chunks"

    @property
    def points_path(self) -> Path:
        return self.root / "points.parquet"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    # ------------------------------------------------------------------ lock and identity
    @property
    def lock_path(self) -> Path:
        """``.lock``: held by the process running the sweep (:func:`twomass.archive.lock.hold_file`)."""
        return self.root / LOCK

    def _lock(self) -> None:
        try:
            fd = hold_file(self.lock_path, wait=False)
        except OSError as exc:
            raise ArchiveError(f"cannot open {self.lock_path}: {exc.strerror}") from None
        if fd is None:
            raise InputError(f"sweep '{self.spec.name}' is being run by another process ({self.lock_path} is held)")
        self._lock_fd = fd

    def close(self) -> None:
        """Release the lock (its file goes with it)."""
        if self._lock_fd is not None:
            release_file(self._lock_fd, self.lock_path)
            self._lock_fd = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_or_write_meta(self, cfg: Config) -> None:
        meta_path = self.root / "sweep.json"
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
                digest = meta["digest"]
            except (OSError, ValueError, KeyError, TypeError):
                raise ArchiveError(f"{meta_path} is unreadable; move the sweep directory away to start it anew") from None
            if digest != self.digest:
                raise InputError(f"sweep '{self.spec.name}' exists in {self.root.parent} with a different spec or configuration "
                                 f"(digest {digest}, this one {self.digest}); choose another name")
            return
        atomic_write_bytes(self.root / "spec.toml", dumps_toml({"sweep": self.spec.to_dict()},
                                                               comment=f"twomass sweep '{self.spec.name}' (digest {self.digest})").encode())
        atomic_write_bytes(self.root / "config.toml", cfg.to_toml().encode())
        atomic_write_bytes(self.root / "versions.json", json.dumps(versions(), indent=1).encode())
        meta = {"name": self.spec.name, "digest": self.digest, "config_digest": cfg.digest(), "points": self.spec.n_points,
                "created_utc": utc_now("seconds"), "software_version": __version__, "source": self.spec.source}
        atomic_write_bytes(meta_path, json.dumps(meta, indent=1).encode())  # last: it marks the sweep as started

    # ------------------------------------------------------------------ results
    def _chunk_files(self) -> list[Path]:
        return sorted(p for p in self.chunks_dir.iterdir() if p.suffix == ".parquet" and not p.name.startswith("."))

    def _read(self, path: Path) -> pa.Table:
        try:
            with pq.ParquetFile(path, page_checksum_verification=True) as f:
                return f.read().cast(self.schema)
        except (OSError, pa.ArrowException, ValueError, TypeError, KeyError) as exc:
            raise ArchiveError(f"sweep '{self.spec.name}': {path.name} is unreadable ({str(exc).splitlines()[0]}); "
                               "remove it to run its points again") from None

    def _tables(self) -> list[pa.Table]:
        tables = [self._read(self.points_path)] if self.points_path.exists() else []
        return tables + [self._read(p) for p in self._chunk_files()]

    def done_keys(self) -> set[str]:
        """Keys of the points whose results are stored."""
        keys: set[str] = set()
        for t in self._tables():
            keys.update(t.column("key").to_pylist())
        return keys

    def write_chunk(self, batch_id: str, rows: dict[str, Any]) -> Path:
        """Store one task's results (columns of :func:`point_schema`) as ``chunks/<batch_id>.parquet``."""
        table = pa.Table.from_pydict({name: rows[name] for name in self.schema.names}, schema=self.schema)
        path = self.chunks_dir / f"{batch_id}.parquet"
        _write_table(table, path)
        return path

    def table(self) -> pa.Table:
        """Every stored point once (first occurrence of a key), in the spec's order."""
        tables = self._tables()
        if not tables:
            return self.schema.empty_table()
        t = pa.concat_tables(tables)
        import numpy as np

        keys = t.column("key").to_pylist()
        seen: set[str] = set()
        keep = np.zeros(len(keys), dtype=bool)
        for i, k in enumerate(keys):
            if k not in seen:
                seen.add(k)
                keep[i] = True
        idx = np.flatnonzero(keep)
        idx = idx[np.argsort(t.column("index").to_numpy()[idx], kind="stable")]
        return t.take(pa.array(idx))

    def compact(self) -> pa.Table:
        """Write every stored point into ``points.parquet`` and remove the chunks; returns the table."""
        t = self.table()
        _write_table(t, self.points_path)
        for p in self._chunk_files():
            with contextlib.suppress(OSError):
                p.unlink()
        return t

    def points(self) -> pd.DataFrame:
        """The stored points as a DataFrame."""
        return self.table().to_pandas()
