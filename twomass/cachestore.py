"""The user's caches (figures, designs): one set of rules for every store of entries (:class:`CacheStore`).

A store is a directory under the cache root (``$TWOMASS_CACHE_DIR/<kind>``, else
``$XDG_CACHE_HOME/twomass/<kind>``, else ``~/.cache/twomass/<kind>``; ``TWOMASS_CACHE_DIR``
set but empty: no store).  It is a cache, never a source of truth:

* an entry is a directory named by its key (64 hex digits) holding files and an ``entry.json``
  that names each file with its sha256; it is written into a temporary directory and renamed
  into place (a reader sees the whole entry or none), and read only if every file is as recorded;
* a store that others can write, or that another user owns, is not read (nor written):
  :func:`~twomass.files.untrusted_reason`, said once per process on stderr (a warning);
* the store keeps the most recently used entries within its size (its ``CACHEDIR.TAG`` marks it;
  pruning touches only what it names, and only where the tag is);
* a store that cannot be written only costs time.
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
from collections.abc import Mapping
from functools import cache
from pathlib import Path

from .errors import TwomassWarning
from .files import untrusted_reason

__all__ = ["CACHE_ENV", "ENTRY", "STORE_FORMAT", "CacheStore", "cache_root", "code_digest", "dist_version"]

CACHE_ENV = "TWOMASS_CACHE_DIR"
"""Environment variable: the directory of twomass's caches (``figures/``, ``designs/``); set but empty, none."""
STORE_FORMAT = 1
"""Version of an entry's ``entry.json``; an entry of another version is not used."""
ENTRY = "entry.json"
KEY = re.compile(r"[0-9a-f]{64}")
_TMP = re.compile(r"\.tmp-[0-9a-f]{12}-\w+")  # what tempfile.mkdtemp(prefix=".tmp-<key[:12]>-") makes
_TAG = "CACHEDIR.TAG"
_TAG_SIGNATURE = "Signature: 8a477f597d28d172789f06886806bc55\n"
_TMP_MAX_AGE_S = 3600.0  # a temporary entry older than this was left by a writer that died: pruned
PACKAGE_ROOT = Path(__file__).resolve().parent
"""The twomass package: the parts :func:`code_digest` hashes are relative to it."""
_DISTRUSTED: set[Path] = set()
"""The stores this process found untrusted and said so (once each)."""


def cache_root() -> Path | None:
    """``$TWOMASS_CACHE_DIR``, else ``$XDG_CACHE_HOME/twomass``, else ``~/.cache/twomass``; None when
    ``TWOMASS_CACHE_DIR`` is set but empty (no caches) or there is no home directory."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return Path(env) if env.strip() else None
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "twomass"
    try:
        return Path.home() / ".cache" / "twomass"
    except RuntimeError:  # no home directory
        return None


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
        p = PACKAGE_ROOT / part
        files = sorted(p.glob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(PACKAGE_ROOT)).encode())
            try:
                h.update(f.read_bytes())
            except OSError:
                h.update(b"?")
    return h.hexdigest()


class CacheStore:
    """One store of entries under the cache root.

    Parameters
    ----------
    kind : str
        Its directory under the cache root (``"figures"``, ``"designs"``).
    max_bytes : int
        Size it is pruned to, least recently used entries first.
    what : str
        Its name in messages (``"figure store"``).
    anew : str
        What happens without it, for the message (``"figures are drawn anew"``).
    """

    def __init__(self, kind: str, max_bytes: int, what: str, anew: str) -> None:
        self.kind, self.max_bytes, self.what, self.anew = kind, max_bytes, what, anew
        self._tag_text = _TAG_SIGNATURE + f"# This directory is twomass's {what}, a cache (https://bford.info/cachedir/).\n"

    def directory(self) -> Path | None:
        """Where the store is (it may not exist yet); None: no store."""
        root = cache_root()
        return None if root is None else root / self.kind

    def trusted(self) -> Path | None:
        """:meth:`directory`, unless others could write it: then None, and a :class:`~twomass.errors.TwomassWarning`
        says once that it is not used."""
        store = self.directory()
        if store is None:
            return None
        reason = untrusted_reason(store)
        if reason is None:
            return store
        self._distrust(store, reason)
        return None

    def _distrust(self, store: Path, reason: str) -> None:
        if store not in _DISTRUSTED:
            _DISTRUSTED.add(store)
            warnings.warn(TwomassWarning(f"{self.what} not used: {reason}; {self.anew} "
                                         f"(chmod go-w it, or set {CACHE_ENV} to a directory of your own)"), stacklevel=3)

    def get(self, key: str) -> dict[str, bytes] | None:
        """The files of entry ``key``, if it is there, of this format, trusted and every file as recorded."""
        store = self.trusted()
        if store is None or not KEY.fullmatch(key):
            return None
        entry = store / key
        try:
            doc = json.loads((entry / ENTRY).read_bytes())
            if not (isinstance(doc, dict) and doc.get("format") == STORE_FORMAT and doc.get("key") == key):
                return None
            data: dict[str, bytes] = {}
            for name, sha in doc["files"]:
                if not isinstance(name, str) or os.path.basename(name) != name or name in ("", ".", "..", ENTRY):
                    return None
                for f in (entry / ENTRY, entry / name):  # the entry's files and directory, as the store itself
                    if (reason := untrusted_reason(f)) is not None:
                        self._distrust(store, reason)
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

    def put(self, key: str, data: Mapping[str, bytes]) -> None:
        """Put the files of ``key`` into the store (whole or not at all), then prune it; a store that cannot be
        written is left as it is."""
        store = self.trusted()
        if store is None or not KEY.fullmatch(key) or not data:
            return
        tmp: Path | None = None
        try:
            store.mkdir(parents=True, exist_ok=True)
            if not (store / _TAG).exists():  # backup tools skip it; prune works only in a directory that has it
                (store / _TAG).write_text(self._tag_text, encoding="ascii")
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:12]}-", dir=store))
            for name, b in data.items():
                (tmp / name).write_bytes(b)
            doc = {"format": STORE_FORMAT, "key": key, "files": [[n, hashlib.sha256(b).hexdigest()] for n, b in data.items()]}
            (tmp / ENTRY).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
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
        self.prune(store)

    def prune(self, store: Path | None = None, max_bytes: int | None = None) -> None:
        """Remove the least recently used entries until the store holds at most ``max_bytes`` (default its own),
        and temporary entries left by writers that died.

        Only what the store itself names is touched (a directory named by a key, or a temporary one), and only in
        a directory marked as the store (its ``CACHEDIR.TAG``): ``TWOMASS_CACHE_DIR`` pointed at a directory
        that already had a ``figures/`` of the user's loses nothing."""
        store = store or self.directory()
        limit = self.max_bytes if max_bytes is None else max_bytes
        if store is None:
            return
        now = time.time()
        entries: list[tuple[float, int, Path]] = []
        try:
            if not (store / _TAG).read_text(encoding="ascii", errors="replace").startswith(_TAG_SIGNATURE):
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
                    if not KEY.fullmatch(d.name):
                        continue
                    size = sum(f.stat(follow_symlinks=False).st_size for f in os.scandir(d.path))
                    entries.append((st.st_mtime, size, Path(d.path)))
        except OSError:
            return
        total = sum(size for _, size, _ in entries)
        for _, size, path in sorted(entries, key=lambda e: e[0]):
            if total <= limit:
                break
            shutil.rmtree(path, ignore_errors=True)
            total -= size
