"""Shared bits of the command line: configuration, JSON output, tables, progress."""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from typer._click.types import ParamType
from typer.core import TyperCommand, TyperGroup

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress
    from typer import _click as click

    from ..config import Config

__all__ = [
    "config",
    "console",
    "emit_json",
    "err_console",
    "exit_with",
    "fmt",
    "jsonable",
    "progress",
    "result_line",
    "say",
    "split_list",
    "state",
    "stdout_is_terminal",
]


ARCHIVE_HELP = "Archive directory (default $TWOMASS_ARCHIVE or ./twomass-archive)."
ARCHIVE_OPT = typer.Option(None, "--archive", metavar="DIR", help=ARCHIVE_HELP)
DRIVER_OPT = typer.Option("sim", "--driver", metavar="NAME", help="sim (the twin of [sim], [sim.plant]) or rig.")
TARGET_OPT = typer.Option(None, "--target", metavar="HOST:PORT", help="The real-time target (driver rig).")
LIVE_OPT = typer.Option(None, "--live", metavar="[HOST:]PORT",
                        help="Stream every run to Foxglove while it executes: a Foxglove WebSocket server on HOST:PORT "
                             "(host default 127.0.0.1, e.g. --live 8765); the runs go one after the other.")
LIVE_WAIT_DEFAULT_S = 300.0
"""``--live-wait`` without SECONDS: five minutes, time to open Foxglove and connect (:func:`optional_values`)."""
LIVE_WAIT_OPT = typer.Option(None, "--live-wait", metavar="[SECONDS]",
                             help="With --live: hold each run's start until a viewer subscribes to /samples, at most SECONDS "
                                  f"(default {LIVE_WAIT_DEFAULT_S:g}; then the run starts anyway, saying so), so the viewer sees "
                                  "the run from its first sample.")
OPTIONAL_VALUES = {"--live-wait": LIVE_WAIT_DEFAULT_S}
"""Options whose value may be left out, and the value they then take."""


def optional_values(args: list[str]) -> list[str]:
    """``args`` with the value filled in after an option of :data:`OPTIONAL_VALUES` given bare (``--live-wait`` at the
    end, or before another option): the command-line parser has no optional values."""
    out: list[str] = []
    for i, a in enumerate(args):
        out.append(a)
        if a == "--":
            out.extend(args[i + 1:])
            break
        if a in OPTIONAL_VALUES:
            nxt = args[i + 1] if i + 1 < len(args) else None
            if nxt is None or (nxt.startswith("-") and not _is_number(nxt)):
                out.append(f"{OPTIONAL_VALUES[a]:g}")
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
REALTIME_OPT = typer.Option(False, "--realtime", help="Driver sim: pace the runs at Ts (a 21 s run takes 21 s), to watch "
                                                       "them with --live; the rig always runs in real time.")
ALLOW_UNSTABLE_OPT = typer.Option(False, "--allow-unstable",
                                  help="Driver rig: run plans whose closed loop the configured model predicts unstable "
                                       "(refused without it); the twin runs them with a warning.")
"""The options several commands share, declared once."""


class Command(TyperCommand):
    """A command whose help reads as usual on Unix: ``twomass run [OPTIONS] PROTOCOL``.

    Arguments show their metavar alone (typer would add ``{...}`` in the usage line
    and the Python type beside it); options keep typer's rendering, with the
    metavars every option declares (``FILE``, ``DIR``, ``HOST:PORT`` ...).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        strict_types(self.params)

    def collect_usage_pieces(self, ctx: click.Context) -> list[str]:
        """``[OPTIONS]``, then each argument as ``NAME`` (required) or ``[NAME]``."""
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":
                name = param.metavar or (param.name or "").upper()
                pieces.append(name if param.required else f"[{name}]")
        return pieces

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The Arguments and Options sections; an argument is listed by its metavar only."""
        args: list[tuple[str, str]] = []
        opts: list[tuple[str, str]] = []
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is None:
                continue
            if param.param_type_name == "argument":
                args.append((param.metavar or record[0], record[1]))
            else:
                opts.append(record)
        for title, records in (("Arguments", args), ("Options", opts)):
            if records:
                with formatter.section(title):
                    formatter.write_dl(records)


def complete_protocol(incomplete: str) -> list[str]:
    """Shell completion of a protocol name."""
    from ..names import PROTOCOLS

    return [p for p in PROTOCOLS if p.startswith(incomplete)]


def complete_controller(incomplete: str) -> list[str]:
    """Shell completion of a controller name (``all`` too: where a command takes it, it says so)."""
    from ..names import CONTROLLERS

    return [c for c in (*CONTROLLERS, "all") if c.startswith(incomplete)]


def complete_run_id(ctx: typer.Context, incomplete: str) -> list[str]:
    """Shell completion of a run id: those of the archive named so far on the line (``--archive``, else the default)."""
    from ..archive import open_archive
    from ..errors import TwomassError

    try:
        ids = open_archive(ctx.params.get("archive")).run_index.run_ids()
    except (TwomassError, OSError):
        return []
    return sorted(i for i in ids if i.startswith(incomplete))


class RootGroup(TyperGroup):
    """The ``twomass`` group: its own options (``--config``) are parsed as strictly as a command's."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        strict_types(self.params)


class _State:
    """What the root options of this invocation set (the ``--config`` files; the configuration, once loaded)."""

    def __init__(self) -> None:
        self.config_paths: list[Path] = []
        self._cfg: Config | None = None


state = _State()


def config() -> Config:
    """The configuration of this invocation (defaults, then every ``--config`` file in order)."""
    if state._cfg is None:
        from ..config import load_config  # imported here: `archive list` and the like never load the configuration (50 ms)
        from ..model import check_delays

        state._cfg = check_delays(load_config(state.config_paths))
    return state._cfg


_PLAIN = (str, int, bool, type(None))


def _plain(v: Any) -> bool:
    """Whether ``v`` is already strict JSON as it is (a string, int, bool, None or finite float)."""
    return isinstance(v, _PLAIN) or (type(v) is float and math.isfinite(v))


def jsonable(obj: Any) -> Any:
    """Make ``obj`` strict JSON: NaN/inf become null, numpy scalars and arrays become Python."""
    import numpy as np

    if _plain(obj):
        return obj
    if isinstance(obj, dict):
        return {str(k): v if _plain(v) else jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [v if _plain(v) else jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime):  # the index's timestamps
        return obj.isoformat(timespec="microseconds")
    return obj


def emit_json(obj: Any) -> None:
    """Print one JSON document on stdout: indented on a terminal, on one line when piped.

    The one-line form is what programs read, and its encoder is C (1000 runs in 5 ms instead of
    45).  Only the stream is asked whether it is a terminal: importing rich for it costs 30 ms."""
    isatty = getattr(sys.stdout, "isatty", None)
    indent = 1 if isatty is not None and isatty() else None
    sys.stdout.write(json.dumps(jsonable(obj), indent=indent, allow_nan=False) + "\n")
    sys.stdout.flush()


def _width(con: Console, default: int) -> int | None:
    """The width to give a console: its terminal's, else ``$COLUMNS``, else ``default``."""
    return None if con.is_terminal or os.environ.get("COLUMNS", "").strip().isdigit() else default


def console() -> Console:
    """The rich console on stdout, for tables.

    No markup (brackets such as ``[rad/s]`` are text) and no automatic highlighting
    (digits inside run ids stay uncoloured).  Off a terminal it is ``$COLUMNS`` wide,
    else 120 columns.
    """
    from rich.console import Console

    con = Console(highlight=False, markup=False)
    width = _width(con, 120)
    return con if width is None else Console(highlight=False, markup=False, width=width)


def err_console() -> Console:
    """The rich console on stderr, for progress and diagnostics (no markup, no highlighting)."""
    from rich.console import Console

    con = Console(stderr=True, highlight=False, markup=False)
    width = _width(con, 200)
    return con if width is None else Console(stderr=True, highlight=False, markup=False, width=width)


def stdout_is_terminal() -> bool:
    """Whether stdout is a terminal, as rich decides it (``TTY_COMPATIBLE`` and ``FORCE_COLOR`` count)."""
    return console().is_terminal


def say(line: str = "", *, err: bool = False) -> None:
    """Print one plain line on stdout (or stderr): no markup, no colours, no wrapping.

    Parameters
    ----------
    line : str
        The text; a terminal narrower than it wraps it, nothing else does.
    err : bool
        Print on stderr (diagnostics) instead of stdout (results).
    """
    stream = sys.stderr if err else sys.stdout
    stream.write(line + "\n")
    stream.flush()


def progress(enabled: bool = True, unit: str = "") -> Progress:
    """A transient rich progress bar on stderr -- done of total, the rate, the time taken and the time left; off when
    disabled or when stderr is not a terminal (``unit``: what the rate counts, e.g. ``"runs"``).

    Transient: it leaves nothing behind, so an error stays one line (off a
    terminal rich would still print an empty line when it stops).  stdout is not
    redirected into it: results printed with :func:`result_line` go to stdout.

    Parameters
    ----------
    enabled : bool
        False (e.g. with ``--json``) never shows the bar.

    Returns
    -------
    rich.progress.Progress
        To be used as a context manager.
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class Rate(ProgressColumn):
        """``12.3 runs/s`` once rich has measured a speed."""

        def render(self, task: Any) -> Text:
            speed = task.finished_speed or task.speed
            return Text("" if speed is None else f"{speed:.3g} {unit + '/s' if unit else '/s'}")

    con = err_console()
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(), Rate(),
                    TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=con,
                    disable=not (enabled and con.is_terminal), transient=True, redirect_stdout=False)


def result_line(bar: Progress, line: str) -> None:
    """Print one result line on stdout while ``bar`` may be showing on stderr.

    A live bar is taken down, the line written to stdout and the bar drawn again
    below it, so on a terminal the results scroll above the bar and neither is
    garbled; off a terminal (the bar is disabled) this is a plain ``print``.

    Parameters
    ----------
    bar : rich.progress.Progress
        The running progress bar of :func:`progress`.
    line : str
        The result, one line of plain text.
    """
    live = bar.live
    if live.is_started:
        live.stop()
        try:
            say(line)
        finally:
            live.start(refresh=True)
    else:
        say(line)


def fmt(v: Any, digits: int = 4) -> str:
    """A value for a table cell: floats to ``digits`` significant digits, None and non-finite as ``-``."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def split_list(values: Iterable[str] | None, what: str = "the option") -> list[str]:
    """Accept ``--x a --x b`` and ``--x a,b``; an empty item is refused (:func:`twomass.parse.split_items`)."""
    from ..parse import split_items

    return split_items(values, what)


class _StrictNumber(ParamType):
    """A number option parsed strictly (:mod:`twomass.parse`): no ``1_0``, no ``inf``."""

    def __init__(self, integer: bool) -> None:
        self.integer = integer
        self.name = "integer" if integer else "number"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, int if self.integer else (int, float)) and not isinstance(value, bool):
            return value  # a default
        from ..errors import InputError
        from ..parse import parse_float, parse_int

        what = _name(param)
        try:
            return parse_int(value, what) if self.integer else parse_float(value, what)
        except InputError as exc:  # click names the option: "Invalid value for '--reps': takes a whole number, got '1_0'"
            self.fail(str(exc).removeprefix(f"{what} "), param, ctx)


class _NonEmptyPath(ParamType):
    """A path option that refuses ``''`` (``Path('')`` is ``.``: ``--archive ''`` made the working directory an archive)."""

    def __init__(self, inner: ParamType) -> None:
        self.inner = inner
        self.name = inner.name

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, str) and not value.strip():
            self.fail("an empty path names no file or directory", param, ctx)
        return self.inner.convert(value, param, ctx)

    def shell_complete(self, ctx: click.Context, param: click.Parameter, incomplete: str) -> Any:
        return self.inner.shell_complete(ctx, param, incomplete)


def _name(param: click.Parameter | None) -> str:
    return param.opts[0] if param is not None and param.opts else "the option"


def strict_types(params: Iterable[click.Parameter]) -> None:
    """Parse every number and path parameter strictly: the one place that makes ``--delay 1_0``, ``--reps 1_0``
    and ``--archive ''`` one-line errors, for every command (:class:`Command`) and the root options."""
    from typer._click.types import FloatParamType, IntParamType
    from typer.models import TyperPath

    for p in params:
        if type(p.type) is IntParamType:
            p.type = _StrictNumber(integer=True)
        elif type(p.type) is FloatParamType:
            p.type = _StrictNumber(integer=False)
        elif isinstance(p.type, TyperPath):
            p.type = _NonEmptyPath(p.type)


def exit_with(code: int) -> None:
    """End the command with exit code ``code``."""
    raise typer.Exit(code)
