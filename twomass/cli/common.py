"""Shared bits of the command line: configuration, JSON output, tables, progress."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Iterable

import typer

from ..config import Config, load_config

__all__ = ["state", "config", "emit_json", "jsonable", "console", "err_console", "progress"]


class _State:
    config_paths: list[Path] = []
    _cfg: Config | None = None


state = _State()


def config() -> Config:
    """The configuration of this invocation (defaults, then every ``--config`` file in order)."""
    if state._cfg is None:
        state._cfg = load_config(state.config_paths)
    return state._cfg


def jsonable(obj: Any) -> Any:
    """Make ``obj`` strict JSON: NaN/inf become null, numpy scalars and arrays become Python."""
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if np is not None:
        if isinstance(obj, np.ndarray):
            return jsonable(obj.tolist())
        if isinstance(obj, np.generic):
            obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def emit_json(obj: Any) -> None:
    """Print one JSON document on stdout."""
    sys.stdout.write(json.dumps(jsonable(obj), indent=1, allow_nan=False) + "\n")
    sys.stdout.flush()


def console():
    from rich.console import Console

    con = Console()
    return con if con.is_terminal else Console(width=120)


def err_console():
    from rich.console import Console

    con = Console(stderr=True)
    return con if con.is_terminal else Console(stderr=True, width=200)


def progress(enabled: bool = True):
    """A transient rich progress bar on stderr; off when disabled or when stderr is not a terminal.

    Transient: it leaves nothing behind, so an error stays one line (off a
    terminal rich would still print an empty line when it stops).
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    con = err_console()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=con, disable=not (enabled and con.is_terminal), transient=True)


def fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def split_list(values: Iterable[str] | None) -> list[str]:
    """Accept ``--x a --x b`` and ``--x a,b``."""
    out: list[str] = []
    for v in values or []:
        out.extend(p.strip() for p in str(v).split(",") if p.strip())
    return out


def exit_with(code: int) -> None:
    raise typer.Exit(code)
