"""Errors that end a command with a one-line message and exit code 2.

Every error a user can cause (bad configuration, bad arguments, a damaged or
read-only archive, an unreachable target) is a :class:`TwomassError`; the CLI
prints ``error: <message>`` and exits with :attr:`TwomassError.exit_code`.
"""

from __future__ import annotations

from .status import RunStatus


def reason(exc: BaseException) -> str:
    """The first line of an exception's message (or its type when it has none): what a one-line error quotes."""
    text = str(getattr(exc, "strerror", None) or exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class TwomassError(Exception):
    """Base of all errors reported to the user as one line."""

    exit_code = 2


class ConfigError(TwomassError):
    """Invalid parameters: names the offending key."""


class InputError(TwomassError):
    """An invalid argument or experiment request."""


class LimitError(InputError):
    """A plan's disturbance would reach a limit of the rig, predicted on the model.

    Attributes
    ----------
    limit : str
        The limit it reaches (e.g. ``"the stroke watchdog on y (rig.y_min_m..y_max_m)"``).
    admissible_V : float
        The largest admissible disturbance peak for this plan [V].
    """

    def __init__(self, message: str, limit: str, admissible_V: float) -> None:
        super().__init__(message)
        self.limit = limit
        self.admissible_V = admissible_V


class DesignError(TwomassError):
    """A controller cannot be designed from the given ingredients."""


class ArchiveError(TwomassError):
    """The archive is missing, read-only, or a run cannot be found."""


class DriverError(TwomassError):
    """A driver could not run a plan (unreachable target, lost link, ...)."""


class RunAborted(DriverError):
    """A run ended early; the partial run is archived with this reason."""

    def __init__(self, reason: str, status: RunStatus = RunStatus.ABORTED, run_id: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.status = status
        self.run_id = run_id
        """The archived run's id (None: nothing was archived)."""


class Terminated(KeyboardInterrupt):
    """The process got SIGTERM (``kill``, systemd, a scheduler): handled like Ctrl-C.

    A :class:`KeyboardInterrupt`, so that every interrupt path (the engine
    stops the driver safely and archives the partial run as aborted) also
    serves a termination; the CLI then exits with :attr:`exit_code` (128 + 15).
    Whether SIGTERM came (also where this exception was swallowed, as in a C
    callback) is :func:`twomass.processes.terminated`.
    """

    exit_code = 143

    def __init__(self, reason: str = "terminated (SIGTERM)") -> None:
        super().__init__(reason)
        self.reason = reason

    def __str__(self) -> str:
        return self.reason


class TwomassWarning(UserWarning):
    """Something the user should know that does not stop the command (the CLI prints ``warning: <message>``)."""


class DesignWarning(TwomassWarning):
    """A design violates the specification (``[design] min_phase_margin_deg``, ...), or a loop is unstable."""
