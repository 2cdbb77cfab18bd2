"""Output locations given on the command line (``--out``, ``--plots``): checked before any work is done."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Collection
from pathlib import Path

from .errors import InputError
from .files import check_replaceable

__all__ = ["check_out_dir", "check_out_file", "ensure_out_dir", "ensure_out_file", "refuse_archive_files"]


def check_out_dir(path: str | Path, option: str = "--out", allow: Collection[str] = ()) -> Path:
    """Check, without writing anything, that the directory ``path`` can be created (or is there) and written.

    Parameters
    ----------
    path : str or Path
        The output directory.
    option : str
        The option that named it, for the message.
    allow : collection of str
        Owners of an archive's managed parts that may take it (``{"report"}``: its ``report/``).

    Returns
    -------
    Path

    Raises
    ------
    InputError
        If ``path`` is empty, lies in an archive's managed files (:func:`refuse_archive_files`),
        exists as something other than a directory, or its nearest existing ancestor is not a
        directory this process may write into.
    """
    if str(path).strip() == "":
        raise InputError(f"{option} must name a directory, got an empty path")
    p = Path(path)
    refuse_archive_files(p, option, allow)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {p}: exists and is not a directory")
    existing = p.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"{option} {p}: cannot write there ({existing} is not a directory)")
    if not os.access(existing, os.W_OK | os.X_OK):  # access(2) also says EROFS for a read-only file system
        raise InputError(f"{option} {p}: cannot write there ({existing} is not writable)")
    return p


def ensure_out_dir(path: str | Path, option: str = "--out", allow: Collection[str] = ()) -> Path:
    """:func:`check_out_dir`, then create the directory ``path`` if needed and prove it writable (a probe file).

    Raises
    ------
    InputError
        See :func:`check_out_dir`; or the directory cannot be created or written.
    """
    p = check_out_dir(path, option, allow)
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".twomass-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{option} {p}: cannot write there ({exc.strerror or exc})") from None
    return p


def check_out_file(path: str | Path, option: str = "--out") -> Path:
    """Check, without writing anything, that the file ``path`` can be written: not empty, not a directory, not a
    FIFO or device (:func:`~twomass.files.check_replaceable`), not in an archive's managed files
    (:func:`refuse_archive_files`), its directory creatable and writable (:func:`check_out_dir`)."""
    if str(path).strip() == "":
        raise InputError(f"{option} must name a file, got an empty path")
    p = Path(path)
    refuse_archive_files(p, option)
    check_replaceable(p)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a directory, expected a file")
    check_out_dir(p.parent if str(p.parent) else Path("."), option)
    return p


def ensure_out_file(path: str | Path, option: str = "--out") -> Path:
    """:func:`check_out_file`, then create the file's directory if needed and prove it writable."""
    p = check_out_file(path, option)
    ensure_out_dir(p.parent if str(p.parent) else Path("."), option)
    return p


def refuse_archive_files(path: str | Path, option: str = "--out", allow: Collection[str] = ()) -> None:
    """Refuse an output inside any archive's managed files: its ``runs/``, ``samples/``, ``index/``, ``sweeps/``,
    ``report/`` (unless ``allow`` has ``"report"``), marker, lock, claims.

    The archive a command works on refuses them too (:meth:`twomass.archive.Archive.check_output_path`,
    which also refuses hard links); this finds any archive above ``path``
    (:func:`twomass.archive.layout.enclosing_archive`).

    Raises
    ------
    InputError
        Naming the archive and what of it ``path`` lies in.
    """
    from .archive.layout import enclosing_archive

    hit = enclosing_archive(path, allow)
    if hit is not None:
        raise InputError(f"refusing to write {option} {path}: it is inside the archive's {hit[1]} at {hit[0]}")
