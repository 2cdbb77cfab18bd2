"""Plan claims: campaigns that run into one archive at the same time split its plans.

A campaign resumes: it runs the plans that have no complete run in the archive
yet (same plan, configuration and driver).  Two campaigns started on one archive
would both find every plan missing and run each twice.  So a campaign claims a
plan before it runs it, in the process that runs it::

    <root>/.claims/<hash>.claim      hash of (driver, configuration digest, plan key)

The claimant holds an exclusive ``flock`` on the claim file while it checks the
index once more (another campaign may have completed the plan meanwhile), runs
the plan and commits its run; then it removes the file and lets go
(:func:`twomass.archive.lock.hold_file`, :func:`~twomass.archive.lock.release_file`).
A claimant that dies loses its lock with its process, so its claim is free at
once; the file it leaves is *stale*: the next claimant of the plan takes it over,
``gc`` removes it, ``verify`` lists it as a leftover.  The file holds the
claimant's pid, host and plan key, for people.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..errors import ArchiveError, reason
from ..timestamps import utc_now
from .layout import Layout
from .lock import held, hold_file, release_file

__all__ = ["CLAIM_SUFFIX", "PlanClaims", "claim_files", "claim_held", "remove_stale_claim"]

CLAIM_SUFFIX = ".claim"
"""The name ending of a claim file in ``.claims/``."""


@dataclass(frozen=True)
class PlanClaims:
    """The claims of one campaign's plans: one configuration and driver in one archive (picklable).

    Parameters
    ----------
    root : Path
        The archive's root.
    config_digest : str
        The configuration's digest (:meth:`twomass.config.Config.digest`).
    driver : str
        The driver's name.
    """

    root: Path
    config_digest: str
    driver: str

    def path(self, plan_key: str) -> Path:
        """The claim file of a plan."""
        digest = hashlib.sha256(json.dumps([self.driver, self.config_digest, plan_key]).encode()).hexdigest()[:32]
        return Layout(self.root).claims_dir / f"{digest}{CLAIM_SUFFIX}"

    @contextlib.contextmanager
    def hold(self, plan_key: str, wait: bool) -> Iterator[bool]:
        """Claim a plan for the duration of the ``with`` block.

        Parameters
        ----------
        plan_key : str
            The plan.
        wait : bool
            Wait while another live process holds the claim; else give up at once.

        Yields
        ------
        bool
            True if this process holds the claim; False if another one does (only without ``wait``).

        Raises
        ------
        ArchiveError
            If the claim file cannot be created (a read-only archive).
        """
        path = self.path(plan_key)
        try:
            path.parent.mkdir(exist_ok=True)
            fd = hold_file(path, wait)
        except OSError as exc:
            raise ArchiveError(f"cannot claim plan {plan_key} in {path.parent}: {reason(exc)}") from None
        if fd is None:
            yield False
            return
        try:
            with contextlib.suppress(OSError):  # who holds it, for people; the lock is what counts
                os.ftruncate(fd, 0)
                doc = {"plan_key": plan_key, "driver": self.driver, "config_digest": self.config_digest,
                       "pid": os.getpid(), "host": socket.gethostname(), "since_utc": utc_now()}
                os.write(fd, (json.dumps(doc) + "\n").encode())
            yield True
        finally:
            release_file(fd, path)


def claim_files(layout: Layout) -> list[Path]:
    """The claim files in the archive's ``.claims/``, sorted (held or stale)."""
    try:
        return sorted(p for p in layout.claims_dir.iterdir() if p.name.endswith(CLAIM_SUFFIX))
    except (FileNotFoundError, NotADirectoryError):
        return []


def claim_held(path: Path) -> bool:
    """True if a live process holds the claim ``path``."""
    return held(path)


def remove_stale_claim(path: Path) -> bool:
    """Remove the claim file ``path`` if no process holds it (taking it over for an instant, as a claimant would).

    Returns
    -------
    bool
        True if it was stale and is removed.

    Raises
    ------
    OSError
        If it cannot be opened or removed (a read-only archive).
    """
    if not path.exists():
        return False
    fd = hold_file(path, wait=False)
    if fd is None:
        return False
    try:
        os.unlink(path)
    finally:
        os.close(fd)
    return True
