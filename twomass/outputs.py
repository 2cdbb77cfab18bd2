"""Output locations given on the command line (``--out``, ``--plots``): checked before any work is done."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Collection
from pathlib import Path

from .errors import InputError

__all__ = ["ensure_out_dir", "ensure_out_file", "refuse_archive_files"]


def ensure_out_dir(path: str | Path, option: str = "--out", allow: Collection[str] = ()) -> Path:
    """Create the directory ``path`` if needed and prove it writable.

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
        exists as something other than a directory, cannot be created or cannot be
        written (a probe file is created and removed).
    """
    if str(path).strip() == "":
        raise InputError(f"{option} must name a directory, got an empty path")
    p = Path(path)
    refuse_archive_files(p, option, allow)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {p}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".twomass-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{option} {p}: cannot write there ({exc.strerror or exc})") from None
    return p


def ensure_out_file(path: str | Path, option: str = "--out") -> Path:
    """Check that the file ``path`` can be written: not a directory, not in an archive's managed files
    (:func:`refuse_archive_files`), its directory writable (created if needed)."""
    if str(path).strip() == "":
        raise InputError(f"{option} must name a file, got an empty path")
    p = Path(path)
    refuse_archive_files(p, option)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a directory, expected a file")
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
