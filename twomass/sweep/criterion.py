"""The sweep's stability criterion and its version: what a spec names and the verdict applies."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..status import RunStatus

__all__ = ["POINT_STATUSES", "VERDICTS", "VERDICT_VERSION", "VerdictCriterion", "point_status"]

VERDICT_VERSION = 2
"""Bump when the criterion changes: a sweep's digest includes it."""

VERDICTS = ("stable", "watchdog", "diverged", "saturated", "not-decaying")
"""The verdicts a sweep point can get (:func:`twomass.sweep.verdict.classify`)."""


@dataclass(frozen=True)
class VerdictCriterion:
    """The stability criterion (docs/design.md, "Stability verdict").

    Attributes
    ----------
    window_s : float
        Length [s] of the two windows ``prev`` and ``last`` at the end of each run.
    decay_ratio : float
        A tracking run whose error oscillation does not shrink below ``decay_ratio`` times
        its value in ``prev`` (std of ``e`` in ``last`` >= ``decay_ratio`` x in ``prev``) ... [-]
    floor_mm : float
        ... while it is at least ``floor_mm`` [mm], is unstable (growing or sustained oscillation).
    limit_fraction : float
        A run with the actuator at a limit (command at u_min/u_max or the active mass at an
        end stop) in at least this fraction of ``last`` is unstable (saturated limit cycle) [-].
    """

    window_s: float = 4.0
    decay_ratio: float = 0.95
    floor_mm: float = 0.05
    limit_fraction: float = 0.01

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


POINT_STATUSES = (str(RunStatus.COMPLETE), "watchdog", "diverged")
"""How a sweep point's run ended: to its end, at the stroke watchdog, or diverged (a non-finite sample)."""


def point_status(diverged: bool, watchdog: bool) -> str:
    """The :data:`POINT_STATUSES` entry of a lane that ``diverged`` or hit the ``watchdog`` (else complete)."""
    return POINT_STATUSES[2] if diverged else POINT_STATUSES[1] if watchdog else POINT_STATUSES[0]
