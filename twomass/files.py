"""Files written whole or not at all, and their checksums: the one home of the atomic write.

Every file twomass writes for others to read (controllers, identified
parameters, archive tables, reports) goes through :func:`atomic_write`: the
content is written to a temporary file in the same directory, flushed to disk,
given its final mode and renamed over the target, so a reader sees the old
file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import InputError

__all__ = ["FILE_MODE", "atomic_write", "atomic_write_bytes", "check_replaceable", "fsync_dir", "sha256_file", "untrusted_reason"]

FILE_MODE = 0o644
"""Mode of every file twomass writes: the owner writes, everyone reads (``umask`` does not apply)."""


def fsync_dir(path: str | Path) -> None:
    """Flush a directory's entries (a rename into it) to disk; silently skipped where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def check_replaceable(path: str | Path) -> None:
    """Refuse a target that exists and is neither a regular file nor a directory: a rename would replace the node
    (``--out /dev/full`` replaced the device for root), a write to a FIFO would block.

    Raises
    ------
    InputError
        ``refusing to write /dev/full: it is a character device, not a regular file``.
    """
    try:
        mode = os.stat(path).st_mode
    except OSError:  # missing (to be created), or unreadable: the write says what is wrong
        return
    for test, kind in _KINDS:
        if test(mode):
            raise InputError(f"refusing to write {path}: it is {kind}, not a regular file")


def atomic_write(path: str | Path, write: Callable[[Path], None], *, mode: int = FILE_MODE,
                 tmp: str | Path | None = None) -> Path:
    """Create ``path`` whole or not at all.

    Parameters
    ----------
    path : str or Path
        The file to create or replace.
    write : callable
        ``write(tmp_path)`` writes the content to the temporary file (it may
        open it by name, as ``scipy.io.savemat`` or ``pyarrow`` do).
    mode : int
        Permission bits of the final file.
    tmp : str or Path, optional
        The temporary file's path (in ``path``'s directory), when a reader must
        recognise it (the archive's ``.partial`` files); by default a unique
        hidden name next to ``path``.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        If ``path`` is a FIFO, a device or a socket (:func:`check_replaceable`): nothing is written.
    OSError
        Whatever the write raised; the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    check_replaceable(path)
    if tmp is None:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        tmp_path = Path(name)
    else:
        tmp_path = Path(tmp)
    try:
        write(tmp_path)
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_path)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes, *, mode: int = FILE_MODE, tmp: str | Path | None = None) -> Path:
    """Create ``path`` holding ``data``, whole or not at all (see :func:`atomic_write`)."""
    def write(p: Path) -> None:
        p.write_bytes(data)

    return atomic_write(path, write, mode=mode, tmp=tmp)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's content, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def untrusted_reason(path: str | Path) -> str | None:
    """Why a cache directory must not be read, or None if it may: it (or the directory holding it) is
    writable by group or others, or owned by another user than this process's (root's own are trusted).
    ``ssh`` treats its keys so: whoever else can write there can make the cache say anything, and a cache's
    entries carry their own checksums, which such a writer replaces too.  A missing directory is trusted
    (nothing is read from it; it is created with this user's ``umask``)."""
    p = Path(path)
    uid = os.geteuid()
    for d in (p, p.parent):
        try:
            st = os.stat(d)
        except OSError:
            continue
        if st.st_uid not in (uid, 0):
            return f"{d} belongs to another user (uid {st.st_uid})"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not (d == p.parent and st.st_mode & stat.S_ISVTX):
            return f"{d} is writable by {'others' if st.st_mode & stat.S_IWOTH else 'its group'} (mode {stat.S_IMODE(st.st_mode):04o})"
    return None

