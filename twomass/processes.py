"""Processes and signals: the one home of how twomass starts, stops and signals processes.

* SIGTERM is handled like Ctrl-C (:func:`install_sigterm`): it raises
  :class:`~twomass.errors.Terminated` where the program is, once; :func:`terminated`
  says whether it came (also where that exception was swallowed, as in a C callback).
* Children end with their parent: :func:`die_with_parent` (``PR_SET_PDEATHSIG`` on
  Linux) in every worker and forked child, so that a parent killed even by SIGKILL
  takes them along.
* :class:`WorkerPool` is the one process pool (campaign runs, figures): forked where
  possible (:func:`fork_context`), one BLAS thread per worker, SIGTERM forwarded to
  the workers by :meth:`WorkerPool.terminate`; a worker that gets SIGTERM while it
  runs a task raises :class:`~twomass.errors.Terminated` there (the task cleans up,
  e.g. archives its partial run) and then exits; an idle one exits at once.
* :func:`stop_process` ends a child within a bounded time.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Callable, Iterator
from types import FrameType
from typing import TYPE_CHECKING, Any, Self, TypeVar

from .errors import Terminated

if TYPE_CHECKING:  # the CLI imports this module to handle SIGTERM: the pool's modules only where a pool is made
    import subprocess
    from concurrent.futures import Future
    from multiprocessing.context import ForkContext

__all__ = [
    "TERMINATED_EXIT",
    "WorkerPool",
    "can_fork",
    "child_env",
    "deferred_interrupts",
    "die_with_parent",
    "end_with_parent_if_asked",
    "fork_context",
    "install_sigterm",
    "limit_blas_threads",
    "stop_process",
    "terminated",
    "usable_cores",
]

T = TypeVar("T")

PR_SET_PDEATHSIG = 1
"""``prctl`` option (linux/prctl.h): the signal a process gets when its parent dies."""

TERMINATED_EXIT = 128 + signal.SIGTERM
"""Exit status of a process ended by SIGTERM (the CLI's, a worker's)."""

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS",)
"""One BLAS thread: the matrices are small (the H-infinity synthesis took 2-4 s beside a busy core with
OpenBLAS' threads, 0.15-0.4 s with one), and the pools give each core its own process.  Read when numpy
loads: the CLI sets it first thing, and children inherit it (forked ones the loaded library too)."""


class _State:
    """This process' signal state (module-private; read through :func:`terminated`)."""

    terminated = False   # SIGTERM arrived
    busy = False         # a pool worker running a task
    deferring = False    # inside deferred_interrupts(): an interrupt waits for its end
    pending: BaseException | None = None


def _interrupt(exc: BaseException) -> None:
    """Raise ``exc`` here, or hold it until the end of the :func:`deferred_interrupts` block that is running."""
    if _State.deferring:
        if _State.pending is None:
            _State.pending = exc
        return
    raise exc


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM for the duration of the block; their exception is raised as it ends.

    For the few steps that must happen together or not at all (one batch of a run into all its files,
    a run's commit): a signal never lands between them.  The handlers of :func:`install_sigterm`
    and of the pool's workers honour it; Python's own SIGINT handler is replaced by one that does.
    A block that raises an exception of its own keeps it (the held interrupt then waits for the
    next block, or is lost with the command that is failing anyway; :func:`terminated` still says
    that SIGTERM came).
    """
    if _State.deferring:  # nested: the outer block decides
        yield
        return
    _State.deferring, _State.pending = True, None
    try:
        yield
    finally:
        _State.deferring = False
    held, _State.pending = _State.pending, None
    if held is not None:
        raise held


def terminated() -> bool:
    """Whether this process got SIGTERM since :func:`install_sigterm` (or, in a worker, while it ran a task)."""
    return _State.terminated


def limit_blas_threads() -> None:
    """One BLAS thread for numpy if it loads after this call, here and in every child started after it
    (:data:`BLAS_THREAD_VARIABLES`; a value the user set is kept).  A library user's process is left alone."""
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    """Raise :class:`Terminated` where the program is, once (a repeated SIGTERM is ignored)."""
    if _State.terminated:
        return
    _State.terminated = True
    _interrupt(Terminated())


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    """Ctrl-C: :class:`KeyboardInterrupt`, as Python's own handler raises it, but held by :func:`deferred_interrupts`."""
    _interrupt(KeyboardInterrupt())


@contextlib.contextmanager
def install_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`~twomass.errors.Terminated` (once) and :func:`terminated`
    turns true, and Ctrl-C raises KeyboardInterrupt -- both held by :func:`deferred_interrupts`; the
    previous handlers come back after it.  Only the main thread can set a handler: elsewhere this does nothing."""
    import threading

    _State.terminated = False
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    old_int = signal.signal(signal.SIGINT, _on_sigint) if signal.getsignal(signal.SIGINT) is signal.default_int_handler else None
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux ``PR_SET_PDEATHSIG``;
    elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)


PARENT_PID_VARIABLE = "TWOMASS_PARENT_PID"
"""Set by :func:`child_env` for a twomass command started as a child: the command then ends with its parent."""


def child_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for a twomass command started as a child of this process: it ends when this one does
    (:func:`end_with_parent_if_asked`), which a ``preexec_fn`` could not do safely in a process with threads."""
    return {**(os.environ if env is None else env), PARENT_PID_VARIABLE: str(os.getpid())}


def end_with_parent_if_asked() -> None:
    """In a twomass command started by :func:`child_env`: end with the parent (``PR_SET_PDEATHSIG``), or at once if
    it is gone already; the variable is not passed on to this command's own children."""
    want = os.environ.pop(PARENT_PID_VARIABLE, None)
    if want is None:
        return
    die_with_parent()
    if str(os.getppid()) != want:  # the parent died before prctl: no signal will come
        os._exit(TERMINATED_EXIT)


def can_fork() -> bool:
    """Whether this process may fork children: fork exists, and this is not a daemon process (which may have none)."""
    import multiprocessing

    return "fork" in multiprocessing.get_all_start_methods() and not multiprocessing.current_process().daemon


def fork_context() -> ForkContext | None:
    """The ``fork`` context where :func:`can_fork`, else None (the callers then work in this process or spawn)."""
    import multiprocessing

    return multiprocessing.get_context("fork") if can_fork() else None


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0, terminate: bool = True) -> int:
    """End ``proc``: SIGTERM (unless ``terminate`` is False: it is ending by itself), wait up to
    ``timeout_s`` [s], then SIGKILL and reap it.  Returns its exit code."""
    import subprocess

    if terminate and proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


# ---------------------------------------------------------------------------- the worker pool

def _on_worker_signal(signum: int, frame: FrameType | None) -> None:
    """A pool worker's SIGTERM/SIGINT: interrupt the running task (held by :func:`deferred_interrupts`), or exit
    at once when idle."""
    if not _State.busy:
        os._exit(TERMINATED_EXIT)
    _State.busy = False
    _State.terminated = signum == signal.SIGTERM
    for sig in (signal.SIGTERM, signal.SIGINT):  # a second signal while the task cleans up: ignored
        signal.signal(sig, signal.SIG_IGN)
    _interrupt(Terminated("interrupted (Ctrl-C)" if signum == signal.SIGINT else "terminated (SIGTERM)"))


def _init_worker(parent_pid: int, pids: Any) -> None:
    """Pool initializer: one BLAS thread, SIGTERM/SIGINT handled, end with the parent, report the pid."""
    limit_blas_threads()
    _State.terminated = _State.busy = False
    for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C on a terminal reaches the whole process group
        signal.signal(sig, _on_worker_signal)
    die_with_parent()
    if os.getppid() != parent_pid:  # the parent died before prctl: no signal will come
        os._exit(TERMINATED_EXIT)
    pids.put(os.getpid())


def _in_worker(fn: Callable[..., T], args: tuple) -> T:
    """Run ``fn(*args)`` in a worker; a worker terminated during it exits once ``fn`` has cleaned up."""
    _State.busy = True
    try:
        return fn(*args)
    except Terminated:  # the task cleaned up (its partial run is archived); this process takes no more work
        sys.stderr.flush()
        os._exit(TERMINATED_EXIT)
    finally:
        _State.busy = False


class WorkerPool:
    """``workers`` processes (forked where possible, else spawned) that end with this one.

    Use as a context manager; :meth:`submit` a picklable function (with a fork
    context, the workers also inherit this process' memory at their start).
    :meth:`terminate` sends SIGTERM to every worker (each cleans up its task, then exits).
    """

    def __init__(self, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        fork = fork_context()
        ctx: Any = fork or multiprocessing.get_context("spawn")
        self._pids = ctx.SimpleQueue()
        self._known: set[int] = set()
        self._workers, self._forked, self._submitted = workers, fork is not None, 0
        self._executor = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(os.getpid(), self._pids))

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Cancel what has not started, wait for what runs, end the workers (again: nothing happens)."""
        self._executor.shutdown(wait=True, cancel_futures=True)

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Run ``fn(*args)`` in a worker (:class:`~concurrent.futures.Future`)."""
        fut = self._executor.submit(_in_worker, fn, args)
        self._submitted += 1
        return fut

    def terminate(self, wait_s: float = 1.0) -> None:
        """SIGTERM to every worker started so far: a busy one interrupts its task, which cleans up; an idle one exits.

        A worker forked a moment ago may not have said its pid yet; it is waited for, up to ``wait_s`` [s]
        (otherwise it would run its first task to the end before :meth:`close` could end it)."""
        import time

        started = self._workers if self._forked else min(self._workers, self._submitted)  # fork: all at the first submit
        want = started if self._submitted else 0
        end = time.monotonic() + wait_s
        while True:
            while not self._pids.empty():
                self._known.add(self._pids.get())
            if len(self._known) >= want or time.monotonic() > end:
                break
            time.sleep(0.002)
        for pid in self._known:
            if _is_child(pid):  # not a pid that a worker which ended left to another process
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGTERM)


def _is_child(pid: int) -> bool:
    """Whether ``pid`` is a child of this process (on Linux from ``/proc``; elsewhere assumed)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1]) == os.getpid()  # the field after the state: the parent
    except FileNotFoundError:
        return not os.path.isdir("/proc/self")  # no /proc at all: assume; a pid gone from /proc: not a child
    except (OSError, ValueError, IndexError):
        return False


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` where there is none), at least 1:
    what every "one per core" default (``--workers``, the figure workers, the evaluation threads) counts."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)

