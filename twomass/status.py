"""How a run ended: the one home of the status names written to the archive."""

from __future__ import annotations

from enum import StrEnum

__all__ = ["RunStatus"]


class RunStatus(StrEnum):
    """Status of a run, as the archive's index stores it (a ``str``: ``RunStatus.COMPLETE == "complete"``).

    - ``COMPLETE``: the plan ran to its last sample; only complete runs are evaluated.
    - ``ABORTED``: stopped before its end, by the operator (Ctrl-C), the host, or a
      safety limit of the target (stroke watchdog, lost host); ``reason`` says which.
      A loop that diverged (a NaN or infinite command or measurement, which the clamp
      would let through) is such a safety trip too: the target applies its safe output
      and the reason starts with ``"diverged:"``; so does a host that refuses samples
      outside the plan's limits.  No separate status: to a control engineer a divergence
      is an interlock like the stroke watchdog, not a software failure (``FAILED``); it
      is excluded from evaluation like every non-complete run, and the rig protocol's
      three DONE statuses stay as they are.
    - ``FAILED``: the driver or the archive raised an error; ``reason`` holds it.
    - ``RUNNING``: a run in progress (held by a driver, never archived).
    """

    COMPLETE = "complete"
    ABORTED = "aborted"
    FAILED = "failed"
    RUNNING = "running"
