"""How a run ended: the one home of the status names written to the archive."""

from __future__ import annotations

from enum import StrEnum

__all__ = ["RunStatus"]


class RunStatus(StrEnum):
    """Status of a run, as the archive's index stores it (a ``str``: ``RunStatus.COMPLETE == "complete"``).

    - ``COMPLETE``: the plan ran to its last sample; only complete runs are evaluated.
    - ``ABORTED``: stopped before its end, by the operator (Ctrl-C), the host, or a
      safety limit of the target (stroke watchdog, lost host); ``reason`` says which.
    - ``FAILED``: the driver or the archive raised an error; ``reason`` holds it.
    - ``RUNNING``: a run in progress (held by a driver, never archived).
    """

    COMPLETE = "complete"
    ABORTED = "aborted"
    FAILED = "failed"
    RUNNING = "running"
