"""Stage 4: drivers that execute plans — ``sim`` (the nonlinear twin) and ``rig`` (a real-time target)."""

from __future__ import annotations

from .base import (
    Describable,
    Driver,
    Loadable,
    RunEnd,
    Runnable,
    SampleBatch,
    Stoppable,
    Warmable,
)
from .spec import DRIVERS, HARDWARE_DRIVERS, DriverSpec

__all__ = [
    "DRIVERS",
    "HARDWARE_DRIVERS",
    "Describable",
    "Driver",
    "DriverSpec",
    "Loadable",
    "RunEnd",
    "Runnable",
    "SampleBatch",
    "Stoppable",
    "Warmable",
]
