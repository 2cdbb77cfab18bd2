"""Errors that end a command with a one-line message and exit code 2.

Every error a user can cause (bad configuration, bad arguments, a damaged or
read-only archive, an unreachable target) is a :class:`TwomassError`; the CLI
prints ``error: <message>`` and exits with :attr:`TwomassError.exit_code`.
"""

from __future__ import annotations

from .status import RunStatus


class TwomassError(Exception):
    """Base of all errors reported to the user as one line."""

    exit_code = 2


class ConfigError(TwomassError):
    """Invalid parameters: names the offending key."""


class InputError(TwomassError):
    """An invalid argument or experiment request."""


class DesignError(TwomassError):
    """A controller cannot be designed from the given ingredients."""


class ArchiveError(TwomassError):
    """The archive is missing, read-only, or a run cannot be found."""


class DriverError(TwomassError):
    """A driver could not run a plan (unreachable target, lost link, ...)."""


class RunAborted(DriverError):
    """A run ended early; the partial run is archived with this reason."""

    def __init__(self, reason: str, status: RunStatus = RunStatus.ABORTED) -> None:
        super().__init__(reason)
        self.reason = reason
        self.status = status
