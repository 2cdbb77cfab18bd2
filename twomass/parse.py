"""Numbers a user types (command-line options, ``--grid``, ``--delay`` lists): parsed strictly, in one place.

Python's ``float("1_0")`` is 10 and ``int("1_0")`` too, so ``--delay 1_0`` ran at factor 10; and a list
``"1,,2"`` silently lost its empty item.  Here a number is plain decimal text -- digits, one ``.``, an
exponent -- and a list has no empty item; anything else is a one-line error naming the option.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from .errors import InputError

__all__ = ["parse_float", "parse_int", "split_items"]

FLOAT_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
INT_RE = re.compile(r"[+-]?\d+")


def parse_float(text: str, what: str) -> float:
    """``text`` as a finite float.

    Raises
    ------
    InputError
        ``--delay takes a number (digits, '.', an exponent), got '1_0'``.
    """
    s = str(text).strip()
    value = float(s) if FLOAT_RE.fullmatch(s) else _python_float(s)
    if value is not None and not math.isfinite(value):  # 'nan', 'inf', '1e400'
        raise InputError(f"{what} takes a finite number, got '{text}'")
    if value is None or not FLOAT_RE.fullmatch(s):
        raise InputError(f"{what} takes a number (digits, '.', an exponent), got '{text}'")
    return value


def _python_float(s: str) -> float | None:
    """What Python's ``float`` makes of ``s`` (None: nothing)."""
    try:
        return float(s)
    except ValueError:
        return None


def parse_int(text: str, what: str) -> int:
    """``text`` as an int (decimal digits, an optional sign).

    Raises
    ------
    InputError
        ``--reps takes a whole number, got '1_0'``.
    """
    s = str(text).strip()
    if not INT_RE.fullmatch(s):
        raise InputError(f"{what} takes a whole number, got '{text}'")
    return int(s)


def split_items(values: Iterable[str] | None, what: str) -> list[str]:
    """``--x a --x b`` and ``--x a,b`` as one list; an empty item (``"1,,2"``, a trailing ``,``) is refused.

    Raises
    ------
    InputError
        ``--delay has an empty item in '1,,2'``.
    """
    out: list[str] = []
    for v in values or []:
        parts = [p.strip() for p in str(v).split(",")]
        if any(not p for p in parts):
            raise InputError(f"{what} has an empty item in '{v}'")
        out.extend(parts)
    return out
