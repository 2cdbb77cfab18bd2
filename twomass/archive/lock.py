"""Locks between processes: the archive's lock file, the lock a run writer holds on its MCAP, plan claims.

Index and table updates are serialised by an exclusive ``flock`` on the
archive's ``.lock`` file (:func:`locked`).  A run writer creates its
``.partial`` MCAP exclusively, under the archive's lock, and holds an
exclusive ``flock`` on it from its creation until after its commit (its index
row and the MCAP's rename, see :mod:`twomass.archive.layout`; the lock goes
with the file through the rename: :func:`create_held`).  A process that finds
such a lock taken (:func:`writer_alive`) knows the run is still being written.
``gc`` decides that under the archive's lock, where no writer can be creating
its file or committing, so it never touches a run that may still commit.

A plan claim (:mod:`twomass.archive.claims`) is a file that may already exist:
:func:`hold_file` locks it, :func:`release_file` removes it and unlocks.
Every flock ends with its process, so a dead holder never blocks anyone.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from ..errors import ArchiveError, reason
from ..files import FILE_MODE
from .layout import Layout, partial_path

__all__ = ["archive_lock", "create_held", "held", "hold_file", "locked", "release_file", "writer_alive"]


def archive_lock(layout: Layout) -> contextlib.AbstractContextManager[None]:
    """The archive's lock (:func:`locked` on its ``.lock``), held while the index or a table changes."""
    return locked(layout.lock_path, layout.root)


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


def held(path: Path) -> bool:
    """True if some process holds an exclusive ``flock`` on the file ``path`` (False if it does not exist).

    The probe takes a shared lock for an instant, so a process that tries to take the
    lock without waiting at that very instant may find it taken.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def writer_alive(mcap: Path) -> bool:
    """True if some process holds the writer's lock on a run's MCAP.

    Parameters
    ----------
    mcap : Path
        The run's final MCAP file (``runs/<run_id>.mcap``).  Its ``.partial`` is tested
        first, then the final file: a writer renames the one into the other holding its
        lock, so a writer alive throughout is found whenever the test runs.

    Returns
    -------
    bool
    """
    return held(partial_path(mcap)) or held(mcap)


def hold_file(path: Path, wait: bool) -> int | None:
    """Lock the file ``path`` exclusively, creating it if needed (mode 0644).

    A holder removes the file before it lets go (:func:`release_file`), so the
    lock taken is checked to be on the file that is still at ``path``, and taken
    again on the new one otherwise.

    Parameters
    ----------
    path : Path
        The file; its directory must exist.
    wait : bool
        Wait while another process holds it; else give up at once.

    Returns
    -------
    int or None
        The open, locked descriptor; None if another process holds the lock (and not ``wait``).

    Raises
    ------
    OSError
        If the file cannot be created or opened.
    """
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, FILE_MODE)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                os.close(fd)
                return None
            mine = os.fstat(fd)
            try:
                there = os.stat(path)
            except FileNotFoundError:
                there = None
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise
        if there is not None and (there.st_ino, there.st_dev) == (mine.st_ino, mine.st_dev):
            return fd
        os.close(fd)  # the holder before removed it while this process waited: take the new one


def release_file(fd: int, path: Path) -> None:
    """Remove the file ``path`` locked by :func:`hold_file`, then let go of it."""
    try:
        with contextlib.suppress(OSError):  # one left behind is stale, and harmless: the next holder takes it
            os.unlink(path)
    finally:
        os.close(fd)
