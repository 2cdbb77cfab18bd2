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

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import TwomassWarning
from ..files import atomic_write_bytes, untrusted_reason
from ..processes import WorkerPool, can_fork, usable_cores

__all__ = ["MANIFEST", "MEMORY_ENTRIES", "STORE_ENV", "STORE_MAX_BYTES", "FigureJob", "Produced", "code_digest", "dist_version",
           "figure_key", "forget", "produce", "store_dir", "trusted_store"]

MANIFEST = ".figures.json"
"""The file, in the report directory, that records each figure's key and the sha256 of its files."""
MANIFEST_FORMAT = 1
"""Version of the manifest's layout; a manifest of another version is ignored (everything is drawn anew)."""
MEMORY_ENTRIES = 24
"""Figures (keys) whose files this process keeps in memory to write them again elsewhere (about 0.1-1 MB each)."""
STORE_ENV = "TWOMASS_CACHE_DIR"
"""Environment variable: the directory of twomass's cache (figures under ``figures/``); set but empty, no store."""
STORE_MAX_BYTES = 64 * 2**20
"""Size the figure store is pruned to (least recently used entries first): about 300 figures of 0.2 MB."""
STORE_FORMAT = 1
"""Version of a store entry's ``entry.json``; an entry of another version is not used."""
_ENTRY = "entry.json"
_KEY = re.compile(r"[0-9a-f]{64}")
_TMP = re.compile(r"\.tmp-[0-9a-f]{12}-\w+")  # what tempfile.mkdtemp(prefix=".tmp-<key[:12]>-") makes
_TAG = "CACHEDIR.TAG"
_TAG_TEXT = ("Signature: 8a477f597d28d172789f06886806bc55\n"
             "# This directory is twomass's figure store, a cache (https://bford.info/cachedir/).\n")
_TMP_MAX_AGE_S = 3600.0  # a temporary entry older than this was left by a writer that died: pruned

_ROOT = Path(__file__).resolve().parents[1]  # the twomass package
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


@cache
def dist_version(name: str) -> str:
    """The installed version of the distribution ``name`` (e.g. ``"matplotlib"``, ``"control"``), found
    without importing it: from its ``<name>-<version>.dist-info`` beside the package (``importlib.metadata``
    takes 50 ms), else from the metadata; ``"unknown"`` if it is not installed."""
    from importlib.util import find_spec

    spec = find_spec(name)
    if spec is not None and spec.origin:
        site = Path(spec.origin).parent.parent
        prefix = name.lower().replace("-", "_") + "-"  # dist-info names are normalised: name_with_underscores-version
        try:
            for entry in os.listdir(site):
                if entry.endswith(".dist-info") and entry.lower().startswith(prefix):
                    return entry[len(prefix):-len(".dist-info")]
        except OSError:
            pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


@cache
def code_digest(*parts: str) -> str:
    """sha256 over the source of the given parts of the twomass package (files or directories of ``*.py``).

    Parameters
    ----------
    *parts : str
        Paths relative to the package, e.g. ``"report/figures.py"``, ``"design"``.

    Returns
    -------
    str
        Hex digest; a part that cannot be read (an installation without sources) enters by its name only.
    """
    h = hashlib.sha256()
    for part in parts:
        p = _ROOT / part
        files = sorted(p.glob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(_ROOT)).encode())
            try:
                h.update(f.read_bytes())
            except OSError:
                h.update(b"?")
    return h.hexdigest()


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
    """The figure store shared by all reports of this user: ``$TWOMASS_CACHE_DIR/figures``, else
    ``$XDG_CACHE_HOME/twomass/figures``, else ``~/.cache/twomass/figures``; None when ``TWOMASS_CACHE_DIR``
    is set but empty (no store) or there is no home directory."""
    env = os.environ.get(STORE_ENV)
    if env is not None:
        return Path(env) / "figures" if env.strip() else None
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "twomass" / "figures"
    try:
        return Path.home() / ".cache" / "twomass" / "figures"
    except RuntimeError:  # no home directory
        return None


_DISTRUSTED: set[Path] = set()
"""The stores this process found untrusted and said so (once each)."""


def trusted_store() -> Path | None:
    """:func:`store_dir`, unless others could write it (:func:`~twomass.files.untrusted_reason`): then None, and
    a :class:`~twomass.errors.TwomassWarning` says once that the figures are drawn anew."""
    store = store_dir()
    if store is None:
        return None
    reason = untrusted_reason(store)
    if reason is None:
        return store
    _distrust(store, reason)
    return None


def _distrust(store: Path, reason: str) -> None:
    """Say once per store and process why it is not read."""
    if store not in _DISTRUSTED:
        _DISTRUSTED.add(store)
        warnings.warn(TwomassWarning(f"figure store not used: {reason}; figures are drawn anew "
                                     f"(chmod go-w it, or set {STORE_ENV} to a directory of your own)"), stacklevel=3)


def _stored(key: str) -> dict[str, bytes] | None:
    """The files of ``key`` from the store, if its entry is there, of this format and every file as recorded."""
    store = trusted_store()
    if store is None or not _KEY.fullmatch(key):
        return None
    entry = store / key
    try:
        doc = json.loads((entry / _ENTRY).read_bytes())
        if not (isinstance(doc, dict) and doc.get("format") == STORE_FORMAT and doc.get("key") == key):
            return None
        data: dict[str, bytes] = {}
        for name, sha in doc["files"]:
            if not isinstance(name, str) or os.path.basename(name) != name or name in ("", ".", "..", _ENTRY):
                return None
            for f in (entry / _ENTRY, entry / name):  # the entry's files and directory, as the store itself
                if (reason := untrusted_reason(f)) is not None:
                    _distrust(store, reason)
                    return None
            b = (entry / name).read_bytes()
            if hashlib.sha256(b).hexdigest() != sha:
                return None
            data[name] = b
    except (OSError, ValueError, TypeError, KeyError):
        return None
    with contextlib.suppress(OSError):  # most recently used: pruned last (a read-only store is still read)
        os.utime(entry)
    return data or None


def _store(key: str, data: Mapping[str, bytes]) -> None:
    """Put the files of ``key`` into the store (whole or not at all), then prune it; a store that cannot be
    written is left as it is."""
    store = trusted_store()
    if store is None or not _KEY.fullmatch(key) or not data:
        return
    tmp: Path | None = None
    try:
        store.mkdir(parents=True, exist_ok=True)
        if not (store / _TAG).exists():  # backup tools skip it; prune works only in a directory that has it
            (store / _TAG).write_text(_TAG_TEXT, encoding="ascii")
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:12]}-", dir=store))
        for name, b in data.items():
            (tmp / name).write_bytes(b)
        doc = {"format": STORE_FORMAT, "key": key, "files": _files_entry(data)}
        (tmp / _ENTRY).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        final = store / key
        if final.exists():  # an entry that did not verify (or a twin written meanwhile): replaced
            shutil.rmtree(final, ignore_errors=True)
        os.rename(tmp, final)  # a reader sees the whole entry or none
        tmp = None
    except OSError:
        return
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    _prune(store)


def _prune(store: Path, max_bytes: int = STORE_MAX_BYTES) -> None:
    """Remove the least recently used entries until the store holds at most ``max_bytes``, and temporary
    entries left by writers that died.

    Only what the store itself names is touched (a directory named by a key, or a temporary one), and only in
    a directory marked as the store (its ``CACHEDIR.TAG``): ``TWOMASS_CACHE_DIR`` pointed at a directory
    that already had a ``figures/`` of the user's loses nothing."""
    now = time.time()
    entries: list[tuple[float, int, Path]] = []
    try:
        if (store / _TAG).read_text(encoding="ascii", errors="replace") != _TAG_TEXT:
            return
        with os.scandir(store) as it:
            for d in it:
                if not d.is_dir(follow_symlinks=False):
                    continue
                st = d.stat(follow_symlinks=False)
                if _TMP.fullmatch(d.name):
                    if now - st.st_mtime > _TMP_MAX_AGE_S:
                        shutil.rmtree(d.path, ignore_errors=True)
                    continue
                if not _KEY.fullmatch(d.name):
                    continue
                size = sum(f.stat(follow_symlinks=False).st_size for f in os.scandir(d.path))
                entries.append((st.st_mtime, size, Path(d.path)))
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        shutil.rmtree(path, ignore_errors=True)
        total -= size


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
