"""Writing TOML: nested tables of numbers, strings and lists, through ``tomli-w``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import tomli_w

__all__ = ["dumps_toml"]


def _plain(value: Any) -> Any:
    """Tuples as lists, mappings as dicts (what ``tomli_w`` writes)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def dumps_toml(data: Mapping[str, Any], comment: str = "") -> str:
    """TOML text of ``data``, with each line of ``comment`` as a leading ``#`` line.

    Parameters
    ----------
    data : mapping
        Nested mappings of numbers, strings, booleans and lists (tuples are written as lists).
    comment : str
        Written above the data, one ``# `` line per line.

    Returns
    -------
    str
        TOML that ``tomllib.loads`` reads back to ``data`` (floats round-trip exactly).
    """
    head = "".join(f"# {c}\n" for c in comment.splitlines()) if comment else ""
    return head + tomli_w.dumps(_plain(data))
