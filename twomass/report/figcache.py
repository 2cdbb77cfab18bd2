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
4. the rest is drawn (*rendered*), with ``workers`` > 1 in the drawing process:
   one forked process that imports matplotlib once and forks helpers that
   inherit it (drawing is CPU-bound Python, a second core halves it). A command
   starts it early with :func:`drawing`, which draws what needs only the
   configuration (the design figures) while the command goes on.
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

import contextlib
import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import __version__
from ..cachestore import CACHE_ENV, KEY, STORE_FORMAT, CacheStore, code_digest, dist_version
from ..files import atomic_write_bytes
from ..processes import WorkerPool, can_fork, usable_cores

__all__ = ["MANIFEST", "MEMORY_ENTRIES", "STORE", "STORE_ENV", "STORE_FORMAT", "STORE_MAX_BYTES", "FigureJob", "Produced", "code_digest", "dist_version",
           "drawing", "figure_key", "forget", "produce", "store_dir", "trusted_store"]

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
        Picklable (after ``prepare``) to be drawn in the drawing process; otherwise drawn in this one.  A
        ``render.load()``, if it has one, is called there first (what the drawing needs, e.g. the controllers),
        before the drawing process forks its helpers.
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


def _cpus() -> int:
    return usable_cores()


# ------------------------------------------------------------------ the drawing process
#
# Drawing is done by one forked process (a pool of one, :class:`_Drawer`) that imports what drawing needs
# (matplotlib and its PDF backend: about 0.8 s) and then forks its helpers, which inherit those imports: the
# import is paid once, not once per worker.  It is started by :func:`drawing` as early as a command knows what
# it will draw (the design figures need only the configuration), so that its imports and those figures run
# while this process imports, runs and evaluates.  What is drawn there comes back as bytes; this process
# writes every file, records and stores it.

DrawnFiles = list[tuple[str, bytes]]
"""A figure's files as drawn: (file name, bytes), in the order ``render`` returned them."""
_Outcome = tuple[bool, Any]
"""(True, :data:`DrawnFiles`) or (False, the exception the drawing raised)."""

_HELPERS: list[WorkerPool] = []  # in the drawing process: its helpers, forked once it has imported what drawing needs
_ACTIVE: list[_Drawer] = []  # in the command's process: the drawing processes of the open drawing() blocks, innermost last


def _draw_here(items: Sequence[tuple[str, Callable[[Path], list[Path]]]]) -> list[_Outcome]:
    """Draw ``(stem, render)`` items in this process, each into a private temporary directory; their files as bytes."""
    import tempfile

    out: list[_Outcome] = []
    for _stem, render in items:
        try:
            with tempfile.TemporaryDirectory(prefix="twomass-figure-") as tmp:
                out.append((True, [(p.name, p.read_bytes()) for p in render(Path(tmp))]))
        except Exception as exc:  # the drawing's own error (a full disk): reported, never drawn again elsewhere
            out.append((False, exc))
    return out


def _warm() -> None:
    """In the drawing process, first thing: import what drawing needs (the helpers forked later inherit it)."""
    from .figures import preload

    preload()


def _helpers(n: int) -> WorkerPool | None:
    """In the drawing process: its ``n`` helpers, forked at the first batch (after its ``load``, which they inherit)."""
    if n > 0 and not _HELPERS and can_fork():
        from multiprocessing.util import Finalize

        pool = WorkerPool(n)
        for f in [pool.submit(os.getpid) for _ in range(n)]:  # forked now, with what this process holds
            f.result()
        _HELPERS.append(pool)
        Finalize(pool, pool.close, exitpriority=10)  # a drawing process that ends normally ends them first
    return _HELPERS[0] if _HELPERS else None


def _split(costs: Sequence[float], parts: int) -> list[list[int]]:
    """Indices of ``costs`` in ``parts`` groups of about equal sum: longest first, each into the least loaded."""
    groups: list[list[int]] = [[] for _ in range(max(1, parts))]
    load = [0.0] * len(groups)
    for i in sorted(range(len(costs)), key=lambda i: -costs[i]):
        g = load.index(min(load))
        groups[g].append(i)
        load[g] += costs[i]
    return groups


def _draw_batch(blob: bytes, helpers: int) -> list[_Outcome]:
    """In the drawing process: draw the pickled ``(stem, cost, render)`` items, split between it and its helpers."""
    import pickle

    items = pickle.loads(blob)
    for _, _, render in items:
        load = getattr(render, "load", None)
        if callable(load):
            load()  # e.g. the controllers: once here, inherited by the helpers forked below
    pool = _helpers(helpers)
    groups = _split([cost for _, cost, _ in items], 1 + (helpers if pool is not None else 0))
    pairs = [[(items[i][0], items[i][2]) for i in g] for g in groups]
    theirs = [(g, pool.submit(_draw_here, p)) for g, p in zip(groups[1:], pairs[1:], strict=True) if g] if pool else []
    outcomes: dict[int, _Outcome] = dict(zip(groups[0], _draw_here(pairs[0]), strict=True))
    for g, fut in theirs:
        try:
            got = fut.result()
        except BrokenProcessPool:  # a helper died: its figures are drawn here
            got = _draw_here([(items[i][0], items[i][2]) for i in g])
        outcomes.update(zip(g, got, strict=True))
    return [outcomes[i] for i in range(len(items))]


class _Drawer:
    """The drawing process of a :func:`drawing` block: forked at once, warming up (its imports) while this process works.

    Parameters
    ----------
    workers : int
        Processes that draw at once: the drawing process and ``workers - 1`` helpers it forks.
    """

    def __init__(self, workers: int) -> None:
        self.helpers = max(0, workers - 1)
        self.pool = WorkerPool(1)
        self.ahead: dict[str, tuple[Future[list[_Outcome]], int]] = {}  # figure key -> (its batch, its place there)
        try:
            self.pool.submit(_warm)  # forks the process now: it imports matplotlib while this one goes on
        except BaseException:
            self.pool.close()
            raise

    def submit(self, batch: bytes, n: int, alone: bool = False) -> list[tuple[Future[list[_Outcome]], int]]:
        """Hand a :func:`_batch` of ``n`` jobs to the drawing process; each job's (future, place).

        ``alone``: drawn by the drawing process alone, one after the other, on the core this process leaves
        idle (nobody waits for them yet: splitting them with the helpers would only take cores from this
        process); otherwise shared with the helpers."""
        fut = self.pool.submit(_draw_batch, batch, 0 if alone else self.helpers)
        return [(fut, i) for i in range(n)]

    def close(self) -> None:
        """End the drawing process and its helpers, at once (what it is still drawing is not needed any more)."""
        self.pool.terminate()
        self.pool.close()


def _start_drawer(workers: int) -> _Drawer | None:
    """A new drawing process; None where none can be forked now (memory, process limits): then this one draws."""
    try:
        return _Drawer(workers)
    except (OSError, BrokenProcessPool):
        return None


def _batch(jobs: Sequence[FigureJob]) -> bytes | None:
    """``jobs`` pickled for the drawing process; None if one cannot be sent there (e.g. a closure: drawn here)."""
    import pickle

    try:
        return pickle.dumps([(j.stem, j.cost, j.render) for j in jobs], protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, TypeError, AttributeError):
        return None


def _needs_drawing(job: FigureJob) -> bool:
    """Whether ``job`` would be drawn by :func:`produce` anywhere: neither in this process's memory nor in the store,
    nor being drawn ahead by an open :func:`drawing` block."""
    return job.key not in _MEMORY and not any(job.key in d.ahead for d in _ACTIVE) and _stored(job.key) is None


@contextlib.contextmanager
def drawing(ahead: Sequence[FigureJob] = (), workers: int | None = None, background: bool = False) -> Iterator[None]:
    """Start the drawing process now, for the :func:`produce` calls of this block, and draw ``ahead`` there at once.

    Started as early as a command knows what it will draw, the process imports matplotlib and draws the
    ``ahead`` figures (e.g. the design figures, which need only the configuration) while this one goes on;
    :func:`produce` takes them from it when it comes to them, and hands it what else it draws.  Nothing
    starts for jobs in this process's memory or the figure store, or with ``workers`` 1 or where no
    process can be forked (then :func:`produce` draws here as it always does).  The process ends with
    the block: what it has not finished then is not needed.

    Parameters
    ----------
    ahead : sequence of FigureJob
        Jobs whose ``render`` can be sent to another process (picklable) and that need no ``prepare``.
    workers : int, optional
        Processes that draw at once (default: up to 2, never more than the usable CPUs).
    background : bool
        The block keeps every core busy meanwhile (a campaign's runs): ``ahead`` is drawn by the drawing
        process alone, one figure after the other, on what the block leaves idle.  Otherwise (a report, which
        soon waits for them) its helpers share them.
    """
    n = min(2, _cpus()) if workers is None else max(1, workers)
    todo = [j for j in ahead if _needs_drawing(j)]
    if n < 2 or not can_fork() or not todo:
        yield
        return
    batch = _batch(todo)
    if batch is None:
        yield
        return
    drawer = _start_drawer(n)
    if drawer is None:
        yield
        return
    _ACTIVE.append(drawer)
    try:
        drawer.ahead.update({j.key: h for j, h in zip(todo, drawer.submit(batch, len(todo), alone=background), strict=True)})
        yield
    finally:
        _ACTIVE.remove(drawer)
        drawer.close()


def _draw(jobs: Sequence[FigureJob], workers: int) -> list[DrawnFiles]:
    """The files of ``jobs`` (prepared), drawn by the open :func:`drawing` block's process, by one started for
    them (``workers`` > 1 and every job can be sent), or here; the first drawing error, in job order, is raised."""
    handles: dict[str, tuple[Future[list[_Outcome]], int]] = {}
    for j in jobs:
        for d in reversed(_ACTIVE):  # drawn ahead by an open block
            if j.key in d.ahead:
                handles[j.key] = d.ahead.pop(j.key)
                break
    rest = [j for j in jobs if j.key not in handles]
    batch = _batch(rest) if rest and workers > 1 and can_fork() else None
    own = None
    try:
        drawer = (_ACTIVE[-1] if _ACTIVE else (own := _start_drawer(workers))) if batch is not None else None
        if drawer is not None and batch is not None:
            with contextlib.suppress(BrokenProcessPool):  # the drawing process died already: these are drawn here
                handles.update({j.key: h for j, h in zip(rest, drawer.submit(batch, len(rest)), strict=True)})
        out: list[DrawnFiles] = []
        for j in jobs:
            if j.key not in handles:
                outcome = _draw_here([(j.stem, j.render)])[0]
            else:
                fut, i = handles[j.key]
                try:
                    outcome = fut.result()[i]
                except BrokenProcessPool:  # the drawing process could not start or died: this figure is drawn here
                    outcome = _draw_here([(j.stem, j.render)])[0]
            out.append(_unwrap(outcome))
        return out
    finally:
        if own is not None:
            own.close()


def _unwrap(outcome: _Outcome) -> DrawnFiles:
    ok, value = outcome
    if not ok:
        raise value
    return value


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
        drawn = _draw(todo, min(2, _cpus()) if workers is None else max(1, workers))
        for job, got in zip(todo, drawn, strict=True):
            files[job.stem] = [atomic_write_bytes(out_dir / name, b) for name, b in got]
            done.rendered.append(job.stem)
            if job.cacheable:
                data = dict(got)
                manifest[job.stem] = {"key": job.key, "files": _remember(job.key, data)}
                _store(job.key, data)
            else:
                manifest.pop(job.stem, None)
    if todo or done.copied or done.restored:
        doc = {"format": MANIFEST_FORMAT, "figures": manifest}
        atomic_write_bytes(out_dir / MANIFEST, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    done.files = [p for job in jobs for p in files[job.stem]]
    return done
