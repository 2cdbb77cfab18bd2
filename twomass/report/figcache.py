"""Render each figure once per content: a figure is drawn only when what it shows changed.

Every figure of the report is a :class:`FigureJob`: its file stem, a ``key``
and the function that draws it.  The key (:func:`figure_key`) is a sha256 over
everything the figure is drawn from -- for a time response the run ids and
their files' sha256, labels, styles, the window; for a design figure the
configuration's digest -- and over the code that draws it: twomass's version,
:data:`~twomass.report.figures.FIGURES_VERSION`, the versions of matplotlib and
of what computes the figure (python-control, slycot, scipy for the design
figures), and the source of the modules that compute and draw it (:func:`code_digest`), so a
changed design or drawing routine redraws even where the version number did not
move.

:func:`produce` writes the figures of a list of jobs into a directory:

1. a figure whose key and files match what ``<dir>/.figures.json`` (the
   manifest: per stem the key and, in order, each file's name and sha256)
   recorded is left as it is (*reused*);
2. else, if this process drew the same key before (another report directory,
   e.g. the campaign's report and then another), its files are written from
   memory (*copied*; at most :data:`MEMORY_ENTRIES` keys are held);
3. else, if the user's figure store (:func:`store_dir`) holds the key, with
   every file as its entry recorded, its files are written from there
   (*restored*): a report into a new directory, in a new process, does not draw
   the design figures of a configuration drawn before (3-4 s with the import of
   the control toolbox);
4. the rest is drawn (*rendered*), in up to ``workers`` forked processes when
   there are several: drawing is CPU-bound Python, a second core halves it.
   What is drawn is put into the store, which keeps the most recently used
   entries up to :data:`STORE_MAX_BYTES`.

The store is a cache, never a source of truth: an entry is written into a
temporary directory and renamed whole, read back only when every file's sha256
matches its entry (else it is drawn anew), and a store that cannot be written
(read-only home, a full disk) only means the figure is drawn the next time.

A job whose ``prepare`` (run in this process before drawing, e.g. to read
samples) finds that it cannot draw everything its key promises sets
``job.cacheable = False``: it is drawn, but neither recorded nor remembered.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import __version__
from ..cachestore import CACHE_ENV, KEY, STORE_FORMAT, CacheStore, code_digest, dist_version
from ..files import atomic_write_bytes
from ..processes import WorkerPool, can_fork, usable_cores

__all__ = ["MANIFEST", "MEMORY_ENTRIES", "STORE", "STORE_ENV", "STORE_FORMAT", "STORE_MAX_BYTES", "FigureJob", "Produced", "code_digest", "dist_version",
           "figure_key", "forget", "produce", "store_dir", "trusted_store"]

MANIFEST = ".figures.json"
"""The file, in the report directory, that records each figure's key and the sha256 of its files."""
MANIFEST_FORMAT = 1
"""Version of the manifest's layout; a manifest of another version is ignored (everything is drawn anew)."""
MEMORY_ENTRIES = 24
"""Figures (keys) whose files this process keeps in memory to write them again elsewhere (about 0.1-1 MB each)."""
STORE_ENV = CACHE_ENV
"""Environment variable: the directory of twomass's caches (figures under ``figures/``); set but empty, no store."""
STORE_MAX_BYTES = 64 * 2**20
"""Size the figure store is pruned to (least recently used entries first): about 300 figures of 0.2 MB."""
STORE = CacheStore("figures", STORE_MAX_BYTES, "figure store", "figures are drawn anew")
"""The figure store (:mod:`twomass.cachestore`: checksums, atomic entries, LRU bound, trusted only if no one else can write it)."""
_KEY = KEY

_MEMORY: OrderedDict[str, dict[str, bytes]] = OrderedDict()
_PENDING: list[FigureJob] = []  # the jobs the forked workers draw (inherited, never pickled); filled in place


@dataclass
class FigureJob:
    """One figure to produce.

    Attributes
    ----------
    stem : str
        File stem (``bode_open_loop`` gives ``bode_open_loop.png`` and ``.pdf``).
    key : str
        :func:`figure_key` of everything the figure shows.
    render : callable
        ``render(out_dir) -> list[Path]``: draws the figure into ``out_dir``, returns its files (possibly none).
    prepare : callable, optional
        Run in this process before ``render`` when the figure has to be drawn (loading what it is drawn from).
    cacheable : bool
        False (set by ``prepare``) when the figure cannot show all that its key describes: drawn, never reused.
    cost : float
        Rough drawing time relative to other figures: the most expensive are handed out first.
    """

    stem: str
    key: str
    render: Callable[[Path], list[Path]]
    prepare: Callable[[], None] | None = None
    cacheable: bool = True
    cost: float = 1.0


@dataclass
class Produced:
    """What :func:`produce` did: the files of all jobs (in job order) and the stems rendered, reused, copied
    (from this process's memory) and restored (from the figure store)."""

    files: list[Path] = field(default_factory=list)
    rendered: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    copied: list[str] = field(default_factory=list)
    restored: list[str] = field(default_factory=list)


def figure_key(stem: str, inputs: Mapping[str, Any], code: Iterable[str] = ("report/figures.py",),
               packages: Iterable[str] = ()) -> str:
    """The cache key of a figure: sha256 over its stem, ``inputs`` (as JSON), the drawing code and the versions.

    Parameters
    ----------
    stem : str
        The figure's file stem.
    inputs : mapping
        Everything the figure is drawn from (JSON-serialisable; other values by ``str``).
    code : iterable of str
        The parts of the package that compute and draw it (see :func:`code_digest`).
    packages : iterable of str
        Distributions besides matplotlib whose version enters the key (those that compute what is drawn,
        e.g. ``"control"`` for a Bode plot), see :func:`dist_version`.

    Returns
    -------
    str
        Hex sha256.
    """
    from .figures import FIGURES_VERSION

    doc = {"stem": stem, "inputs": inputs, "twomass": __version__, "figures_version": FIGURES_VERSION,
           "versions": {name: dist_version(name) for name in sorted({"matplotlib", *packages})}, "code": code_digest(*code)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _read_manifest(out_dir: Path) -> dict[str, dict[str, Any]]:
    try:
        doc = json.loads((out_dir / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    figs = doc.get("figures") if isinstance(doc, dict) and doc.get("format") == MANIFEST_FORMAT else None
    return {k: v for k, v in figs.items() if isinstance(v, dict)} if isinstance(figs, dict) else {}


def _up_to_date(entry: Mapping[str, Any] | None, key: str, out_dir: Path) -> list[Path] | None:
    """The recorded files of a figure if its key is ``key`` and every file is as recorded, else None."""
    if not entry or entry.get("key") != key or not isinstance(entry.get("files"), list):
        return None
    paths = []
    for item in entry["files"]:
        if not (isinstance(item, list) and len(item) == 2):
            return None
        p = out_dir / str(item[0])
        if _sha256(p) != item[1]:
            return None
        paths.append(p)
    return paths


def _files_entry(data: Mapping[str, bytes]) -> list[list[str]]:
    """``[[name, sha256], ...]`` in the files' order."""
    return [[name, hashlib.sha256(b).hexdigest()] for name, b in data.items()]


def _remember(key: str, data: dict[str, bytes]) -> list[list[str]]:
    """Keep ``data`` (file name -> bytes) under ``key``; returns its manifest entry (see :func:`_files_entry`)."""
    _MEMORY[key] = data
    _MEMORY.move_to_end(key)
    while len(_MEMORY) > MEMORY_ENTRIES:
        _MEMORY.popitem(last=False)
    return _files_entry(data)


def forget() -> None:
    """Drop the figures held in memory (the next report reuses them from its directory or the store, or draws them)."""
    _MEMORY.clear()


def store_dir() -> Path | None:
    """The figure store shared by all reports of this user: ``figures/`` under the cache root
    (:func:`~twomass.cachestore.cache_root`); None without one."""
    return STORE.directory()


def trusted_store() -> Path | None:
    """:func:`store_dir`, unless others could write it (then None, said once: :meth:`CacheStore.trusted`)."""
    return STORE.trusted()


def _stored(key: str) -> dict[str, bytes] | None:
    """The files of ``key`` from the store, if its entry is there, of this format and every file as recorded."""
    return STORE.get(key)


def _store(key: str, data: Mapping[str, bytes]) -> None:
    """Put the files of ``key`` into the store (whole or not at all), then prune it."""
    STORE.put(key, data)


def _prune(store: Path, max_bytes: int = STORE_MAX_BYTES) -> None:
    """:meth:`CacheStore.prune` of the figure store at ``store``."""
    STORE.prune(store, max_bytes)


def _render_pending(i: int, out_dir: str) -> list[Path]:
    return _PENDING[i].render(Path(out_dir))


def _cpus() -> int:
    return usable_cores()


def _render(jobs: Sequence[FigureJob], out_dir: Path, workers: int) -> list[list[Path]]:
    """Draw the jobs, in ``workers`` forked processes if more than one (else, and where none can be forked, here)."""
    n = min(workers, len(jobs))
    if n > 1 and can_fork():
        _PENDING[:] = jobs  # inherited by the workers, which are forked before anything is submitted to them
        try:
            with WorkerPool(n) as pool:
                order = sorted(range(len(jobs)), key=lambda i: -jobs[i].cost)  # longest first: the workers end together
                try:
                    futures = {i: pool.submit(_render_pending, i, str(out_dir)) for i in order}
                except OSError:  # no process could be forked (memory, limits): draw here
                    raise BrokenProcessPool("cannot fork") from None
                return [futures[i].result() for i in range(len(jobs))]  # a drawing's own error (a full disk) is raised
        except BrokenProcessPool:  # no worker could be started, or one died: draw here
            pass
        finally:
            _PENDING.clear()
    return [job.render(out_dir) for job in jobs]


def produce(jobs: Sequence[FigureJob], out_dir: Path, workers: int | None = None) -> Produced:
    """Write the figures of ``jobs`` into ``out_dir``, drawing only those whose key changed (see the module docstring).

    Parameters
    ----------
    jobs : sequence of FigureJob
        The figures, each stem once.
    out_dir : Path
        The report directory (created if missing); its manifest is updated.
    workers : int, optional
        Processes that draw at the same time (default: up to 2, never more than the usable CPUs); 1 draws here.

    Returns
    -------
    Produced
        The files of all jobs, in job order.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = _read_manifest(out_dir)
    files: dict[str, list[Path]] = {}
    done = Produced()
    todo: list[FigureJob] = []
    for job in jobs:
        have = _up_to_date(manifest.get(job.stem), job.key, out_dir)
        if have is not None:
            files[job.stem] = have
            done.reused.append(job.stem)
        elif job.key in _MEMORY:
            data = _MEMORY[job.key]
            _MEMORY.move_to_end(job.key)
            files[job.stem] = [atomic_write_bytes(out_dir / name, b) for name, b in data.items()]
            manifest[job.stem] = {"key": job.key, "files": _files_entry(data)}
            done.copied.append(job.stem)
        elif (stored := _stored(job.key)) is not None:
            files[job.stem] = [atomic_write_bytes(out_dir / name, b) for name, b in stored.items()]
            manifest[job.stem] = {"key": job.key, "files": _remember(job.key, stored)}
            done.restored.append(job.stem)
        else:
            todo.append(job)
    for job in todo:
        if job.prepare is not None:
            job.prepare()
    if todo:
        rendered = _render(todo, out_dir, min(2, _cpus()) if workers is None else max(1, workers))
        for job, paths in zip(todo, rendered, strict=True):
            files[job.stem] = paths
            done.rendered.append(job.stem)
            if job.cacheable:
                data = {p.name: p.read_bytes() for p in paths}
                manifest[job.stem] = {"key": job.key, "files": _remember(job.key, data)}
                _store(job.key, data)
            else:
                manifest.pop(job.stem, None)
    if todo or done.copied or done.restored:
        doc = {"format": MANIFEST_FORMAT, "figures": manifest}
        atomic_write_bytes(out_dir / MANIFEST, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    done.files = [p for job in jobs for p in files[job.stem]]
    return done
