"""``twomass``: identify -> design -> run -> evaluate/report, on the simulated twin or a real-time target.

The CLI only parses, shows progress and prints; every command calls a library
function (see each command's module).  Errors a user can cause end with a
one-line ``error: ...`` on stderr and exit code 2.  SIGTERM is handled like
Ctrl-C (the running plan is stopped safely and archived as aborted), then the
command exits 143 (Ctrl-C: 130).
"""

from __future__ import annotations

import errno
import os
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import typer

from .. import __version__
from ..errors import Terminated, TwomassError
from . import common
from .common import state

ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.ENAMETOOLONG, errno.EROFS, errno.EACCES, errno.EPERM,
                                errno.EDQUOT, errno.ENOTDIR, errno.ELOOP, errno.EMFILE, errno.ENFILE})
"""What the machine refuses (a full disk, a file-size limit, a name too long, a read-only file system, no
permission): an error of the environment, exit 2 with its one line.  The archive's writes are atomic, so
nothing archived is lost; a half-written run stays a temporary file that ``archive gc`` removes."""

app = typer.Typer(
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Experiment manager and data archive for the non-collocated two-mass oscillator "
         "(FO loop shaping vs. 2DOF H-infinity with a dominant input delay).",
)


def _version(value: bool) -> None:
    """``--version``: print it and exit."""
    if value:
        typer.echo(f"twomass {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    config: list[Path] | None = typer.Option(None, "--config", "-c", metavar="FILE",
                                             help="TOML file overriding the defaults (repeatable; later files win)."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """The options every command shares."""
    state.config_paths = list(config or [])
    state._cfg = None
    if state.config_paths:  # a bad --config is refused before any command starts its work
        common.config()


def _register() -> None:
    """Add every command and command group to ``app``."""
    from . import (
        archive_cmd,
        bench_cmd,
        design_cmd,
        identify_cmd,
        report_cmd,
        rig_cmd,
        run_cmd,
        sweep_cmd,
    )

    design_cmd.register(app)
    run_cmd.register(app)
    bench_cmd.register(app)
    report_cmd.register(app)
    sweep_cmd.register(app)
    app.add_typer(archive_cmd.app, name="archive", help="List, show, verify, export, import and clean up archived runs.")
    app.add_typer(identify_cmd.app, name="identify", help="Identify k_u, the eigenfrequency, k_m; validate the model.")
    app.add_typer(rig_cmd.app, name="rig", help="The real-time target: its emulator and a connectivity check.")


_register()


def _usage_message(exc: BaseException) -> str | None:
    """The one-line message of a click/typer usage error, or None if ``exc`` is not one."""
    fmt = getattr(exc, "format_message", None)
    if fmt is None or not hasattr(exc, "exit_code"):
        return None
    msg = " ".join(str(fmt()).split())
    ctx = getattr(exc, "ctx", None)
    if ctx is not None and getattr(ctx, "command_path", None):
        msg = f"{ctx.command_path}: {msg}"
    return msg


def _printable(line: str) -> str:
    """One line that any stderr encoding can print (undecodable input bytes come back as ``\\xff`` escapes)."""
    line = " ".join(line.splitlines())
    enc = getattr(sys.stderr, "encoding", None) or "utf-8"
    return line.encode(enc, "backslashreplace").decode(enc, "replace")


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    """SIGTERM handler: raise :class:`Terminated` where the command is, once (a repeated SIGTERM is ignored)."""
    if Terminated.signalled:
        return
    Terminated.signalled = True
    raise Terminated()


def _interrupted() -> int:
    """Print the one line of an interrupted or terminated command; return its exit code."""
    if Terminated.signalled:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        return Terminated.exit_code
    print("error: interrupted", file=sys.stderr)
    return 130


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``twomass`` console script; returns the exit code.

    Exit codes: 0 ok, 1 some runs did not complete (or ``verify`` found
    problems), 2 bad input or environment, 130 interrupted (Ctrl-C),
    143 terminated (SIGTERM).
    """
    args = sys.argv[1:] if argv is None else list(argv)
    Terminated.signalled = False
    old = None
    if threading.current_thread() is threading.main_thread():  # signal handlers can only be set there
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _main(args)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _main(args: list[str]) -> int:
    """:func:`main` without the SIGTERM handler."""
    try:
        rv = app(args=args, prog_name="twomass", standalone_mode=False)
        code = int(rv) if isinstance(rv, int) else 0
        if code == 130:  # typer turns Ctrl-C (and Terminated, a KeyboardInterrupt) into a bare exit code
            return _interrupted()
        return code
    except TwomassError as exc:
        print(_printable(f"error: {exc}"), file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return _interrupted()
    except BrokenPipeError:
        return 1
    except Exception as exc:
        if Terminated.signalled:  # the handler's Terminated was swallowed and turned into another error
            return _interrupted()
        if isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS:  # the machine refused: no space, a name too long, ...
            where = f": {exc.filename}" if exc.filename else ""
            print(_printable(f"error: {exc.strerror or os.strerror(exc.errno or 0)}{where}"), file=sys.stderr)
            return 2
        msg = _usage_message(exc)
        if msg is not None:
            print(_printable(f"error: {msg}"), file=sys.stderr)
            return int(getattr(exc, "exit_code", 2)) or 2
        if type(exc).__name__ == "Abort":
            print("error: aborted", file=sys.stderr)
            return 1
        if os.environ.get("TWOMASS_DEBUG"):
            raise
        print(_printable(f"error: internal error: {type(exc).__name__}: {exc} (run with TWOMASS_DEBUG=1 for the traceback)"),
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
