"""Output locations given on the command line (``--out``, ``--plots``): checked before any work is done."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["ensure_out_dir", "ensure_out_file"]


def ensure_out_dir(path: str | Path, option: str = "--out") -> Path:
    """Create the directory ``path`` if needed and prove it writable.

    Parameters
    ----------
    path : str or Path
        The output directory.
    option : str
        The option that named it, for the message.

    Returns
    -------
    Path

    Raises
    ------
    InputError
        If ``path`` is empty, exists as something other than a directory, cannot be
        created or cannot be written (a probe file is created and removed).
    """
    if str(path).strip() == "":
        raise InputError(f"{option} must name a directory, got an empty path")
    p = Path(path)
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
    """Check that the file ``path`` can be written: not a directory, its directory writable (created if needed)."""
    if str(path).strip() == "":
        raise InputError(f"{option} must name a file, got an empty path")
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a directory, expected a file")
    ensure_out_dir(p.parent if str(p.parent) else Path("."), option)
    return p
