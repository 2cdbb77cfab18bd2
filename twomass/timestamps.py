"""UTC timestamps: the one format twomass writes them in (ISO 8601, ``+00:00``)."""

from __future__ import annotations

from datetime import UTC, datetime

__all__ = ["parse_utc", "utc_from_ns", "utc_now"]


def utc_now(timespec: str = "microseconds") -> str:
    """The current UTC time as ISO 8601 (``2026-12-20T18:02:10.123456+00:00``; ``timespec="seconds"`` for notes)."""
    return datetime.now(UTC).isoformat(timespec=timespec)


def parse_utc(text: str | datetime) -> datetime:
    """A timestamp (ISO 8601, see :func:`utc_now`) as an aware UTC datetime.

    Raises
    ------
    ValueError
        If ``text`` is not an ISO 8601 time.
    """
    t = text if isinstance(text, datetime) else datetime.fromisoformat(str(text))
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def utc_from_ns(ns: int) -> str:
    """A time [ns since the epoch] as ISO 8601 UTC to the microsecond (see :func:`utc_now`)."""
    return datetime.fromtimestamp(ns // 10**9, UTC).replace(microsecond=(ns // 1000) % 10**6).isoformat(timespec="microseconds")
