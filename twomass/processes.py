"""Child processes: ending one within a bounded time."""

from __future__ import annotations

import subprocess

__all__ = ["stop_process"]


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0, terminate: bool = True) -> int:
    """End ``proc``: SIGTERM (unless ``terminate`` is False: it is ending by itself), wait up to
    ``timeout_s`` [s], then SIGKILL and reap it.  Returns its exit code."""
    if terminate and proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
