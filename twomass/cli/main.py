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
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn, TextIO

import typer

from .. import __version__
from ..errors import Terminated, TwomassError, TwomassWarning
from ..processes import end_with_parent_if_asked, install_sigterm, limit_blas_threads, terminated
from . import common
from .common import state

ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.ENAMETOOLONG, errno.EROFS, errno.EACCES, errno.EPERM,
                                errno.EDQUOT, errno.ENOTDIR, errno.ELOOP, errno.EMFILE, errno.ENFILE})
"""What the machine refuses (a full disk, a file-size limit, a name too long, a read-only file system, no
permission): an error of the environment, exit 2 with its one line.  The archive's writes are atomic, so
nothing archived is lost; a half-written run stays a temporary file that ``archive gc`` removes."""

COMMANDS: dict[str, tuple[str, str | None]] = {
    "design": ("design_cmd", None),
    "run": ("run_cmd", None),
    "campaign": ("run_cmd", None),
    "bench": ("bench_cmd", None),
    "evaluate": ("report_cmd", None),
    "report": ("report_cmd", None),
    "sweep": ("sweep_cmd", None),
    "archive": ("archive_cmd", "List, show, verify, repair, export, import and clean up archived runs."),
    "identify": ("identify_cmd", "Identify k_u, the eigenfrequency, k_m; validate the model."),
    "rig": ("rig_cmd", "The real-time target: its emulator and a connectivity check."),
    "live": ("live_cmd", "The live view in Foxglove: its layout."),
}
"""Every command (or command group, with its help) and the module under ``twomass.cli`` that defines it, in
the order ``twomass --help`` lists them.  A module with ``register(app)`` adds its commands to the app; a
group's module has its own ``app``."""

ROOT_OPTIONS_WITH_VALUE = frozenset({"--config", "-c"})
"""The root options that take a value (skipped when looking for the command's name)."""
ROOT_OPTIONS_EAGER = frozenset({"--help", "--version", "--install-completion", "--show-completion"})
"""The root options that answer before any command runs (``twomass --help run`` prints the root's help, which lists
every command)."""


def _version(value: bool) -> None:
    """``--version``: print it and exit."""
    if value:
        typer.echo(f"twomass {__version__}")
        raise typer.Exit(0)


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


def command_name(args: list[str]) -> str | None:
    """The command that ``args`` invoke (``archive`` for ``-c x.toml archive list``), or None (help, a typo)."""
    it = iter(args)
    for a in it:
        if a in ROOT_OPTIONS_WITH_VALUE:
            next(it, None)
        elif a.split("=", 1)[0] in ROOT_OPTIONS_EAGER:
            return None
        elif not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_app(names: list[str] | None = None) -> typer.Typer:
    """The ``twomass`` app with the commands ``names`` (default: all of them).

    A command's module is imported only when the command is in the app: ``archive list``
    does not import the design, run or report commands (about 25 ms of start-up)."""
    import importlib

    app = typer.Typer(
        cls=common.RootGroup,
        add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
        help="Experiment manager and data archive for the non-collocated two-mass oscillator "
             "(FO loop shaping vs. 2DOF H-infinity with a dominant input delay).",
    )
    app.callback()(_root)
    done: set[str] = set()
    for name, (module, group_help) in COMMANDS.items():
        if (names is not None and name not in names) or (group_help is None and module in done):
            continue
        mod = importlib.import_module(f"{__package__}.{module}")
        if group_help is None:
            mod.register(app)
        else:
            app.add_typer(mod.app, name=name, help=group_help)
        done.add(module)
    return app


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


def _interrupted() -> int:
    """Print the one line of an interrupted or terminated command; return its exit code."""
    if terminated():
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
    limit_blas_threads()  # before numpy loads (twomass.processes.BLAS_THREAD_VARIABLES)
    end_with_parent_if_asked()  # a command that twomass started ends with it
    args = sys.argv[1:] if argv is None else list(argv)
    with install_sigterm():  # SIGTERM is Ctrl-C (in the main thread; elsewhere no handler can be set)
        return _main(args)


def run() -> NoReturn:
    """The ``twomass`` console script and ``python -m twomass``: :func:`main`, then leave the process.

    Once the command is done (its files closed, its pools joined, the ``atexit`` handlers run and the
    output flushed) the process ends with ``os._exit``, without the interpreter's and the native
    libraries' teardown: pyarrow's thread pools can abort in it now and then, after all the work, with
    "terminate called without an active exception" and SIGABRT instead of the command's exit code
    (apache/arrow#34314).  Where a non-daemon thread is still running, the process leaves the ordinary
    way, which waits for it."""
    import atexit

    code = main()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)
    atexit._run_exitfuncs()  # what the interpreter would run at exit: temporary directories, multiprocessing, logging
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: the output is lost
            code = code or 1
    os._exit(code)


def _warning_printer() -> Callable[..., None]:
    """A ``warnings.showwarning`` for one command: a :class:`~twomass.errors.TwomassWarning` is one
    ``warning: ...`` line on stderr, each text once (the library may check a design many times, and
    Python's own once-per-location registry is reset whenever a filter changes); others as usual."""
    shown: set[str] = set()
    original = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: TextIO | None = None,
             line: str | None = None) -> None:
        if not issubclass(category, TwomassWarning):
            original(message, category, filename, lineno, file, line)
        elif str(message) not in shown:
            shown.add(str(message))
            print(_printable(f"warning: {message}"), file=sys.stderr)

    return show


def _main(args: list[str]) -> int:
    """:func:`main` without the SIGTERM handler, the library's warnings shown as ``warning:`` lines."""
    with warnings.catch_warnings():
        warnings.simplefilter("always", TwomassWarning)  # :func:`_warning_printer` shows each text once
        warnings.showwarning = _warning_printer()
        return _command(args)


def _command(args: list[str]) -> int:
    """Run the command of ``args``; errors become their one line and exit code."""
    args = common.optional_values(args)
    try:
        name = None if os.environ.get("_TWOMASS_COMPLETE") else command_name(args)  # shell completion needs them all
        app = build_app(None if name is None else [name])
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
        if terminated():  # the handler's Terminated was swallowed and turned into another error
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
    run()
