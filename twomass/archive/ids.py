"""Run ids: sortable by start time, safe as file names."""

from __future__ import annotations

import re
import secrets
from datetime import UTC, datetime

from ..errors import InputError

__all__ = ["RUN_ID_RE", "check_name", "check_run_id", "new_run_id"]

RUN_ID_RE = re.compile(r"^[0-9]{8}T[0-9]{12}Z(?:-[a-z0-9][a-z0-9.]*)+$")
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9-]*$")


def check_name(kind: str, value: str) -> str:
    """Protocol and controller names become path components: lowercase letters, digits, '-'."""
    if not isinstance(value, str) or not _NAME_RE.match(value) or len(value) > 40:
        raise InputError(f"invalid {kind} name {value!r} (use lowercase letters, digits and '-')")
    return value


def new_run_id(protocol: str, controller: str, delay_factor: float, repetition: int, now: datetime | None = None) -> str:
    """``<UTC time to the microsecond>Z-<protocol>-<controller>-d<delay>-r<rep>-<random>``."""
    now = now or datetime.now(UTC)
    stamp = now.strftime("%Y%m%dT%H%M%S%f") + "Z"
    rid = f"{stamp}-{check_name('protocol', protocol)}-{check_name('controller', controller)}-d{delay_factor:.3f}-r{int(repetition)}-{secrets.token_hex(3)}"
    return check_run_id(rid)


def check_run_id(run_id: str) -> str:
    """Refuse anything that is not a run id (in particular '/', '..', absolute paths)."""
    if not isinstance(run_id, str) or "/" in run_id or "\\" in run_id or ".." in run_id or not RUN_ID_RE.match(run_id) or len(run_id) > 160:
        raise InputError(f"invalid run id {run_id!r}")
    return run_id
