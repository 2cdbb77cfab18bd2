"""Locks between processes: the archive's lock file, and the lock a run writer holds on its MCAP.

Index and table updates are serialised by an exclusive ``flock`` on the
archive's ``.lock`` file (:func:`locked`).  A run writer creates its
``.partial`` MCAP exclusively and holds an exclusive ``flock`` on it from
its creation until its index row is written (:func:`create_held`); a
process that finds such a lock taken (:func:`writer_alive`) knows the run is
still being written, so ``gc`` never touches it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

from ..errors import ArchiveError
from ..files import FILE_MODE
from .layout import reason

__all__ = ["create_held", "locked", "writer_alive"]


@contextlib.contextmanager
def locked(lock_path: Path, root: Path) -> Iterator[None]:
    """Hold the archive's exclusive lock for the duration of the ``with`` block.

    Parameters
    ----------
    lock_path : Path
        The lock file (created when missing).
    root : Path
        The archive's root, for the messages.

    Yields
    ------
    None

    Raises
    ------
    ArchiveError
        If the lock file cannot be opened: it is a directory, or the archive is read-only.
    """
    try:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_EXCL, FILE_MODE)
        except FileExistsError:
            fd = os.open(lock_path, os.O_RDWR)
        else:
            with contextlib.suppress(OSError):  # created here: its mode whatever the umask
                os.fchmod(fd, FILE_MODE)
    except IsADirectoryError:
        raise ArchiveError(f"the archive's lock file {lock_path} is a directory (remove it)") from None
    except OSError as exc:
        if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise ArchiveError(f"archive directory {root} is read-only ({exc.strerror})") from None
        raise ArchiveError(f"cannot open the archive's lock file {lock_path}: {reason(exc)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def create_held(path: Path) -> int:
    """Create ``path`` (it must not exist, mode 0644) and take an exclusive lock on it.

    The lock lasts until the returned descriptor is closed (or the process dies).

    Parameters
    ----------
    path : Path
        The file to create.

    Returns
    -------
    int
        The open, locked file descriptor (read-write).

    Raises
    ------
    FileExistsError
        If ``path`` exists.
    OSError
        If it cannot be created.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)  # whatever the umask
        fcntl.flock(fd, fcntl.LOCK_EX)
    except BaseException:
        os.close(fd)
        raise
    return fd


def writer_alive(files: Mapping[str, Path]) -> bool:
    """True if some process holds the writer's lock on a run's MCAP.

    Parameters
    ----------
    files : mapping
        The run's files by kind (see :meth:`Layout.run_files`); its ``partial``
        and ``mcap`` files are tested, in that order.

    Returns
    -------
    bool
    """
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
