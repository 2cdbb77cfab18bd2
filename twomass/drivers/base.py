"""What the engine needs from a driver, one capability per Protocol (after bluesky).

A driver loads an :class:`~twomass.experiments.ExperimentPlan`, runs it while
handing out the recorded samples in batches, describes itself for the run's
record, and can always be stopped; ``stop(success=False)`` puts the hardware
into its safe state.  :class:`Driver` is exactly what the engine calls.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..experiments.plan import ExperimentPlan
from ..status import RunStatus

__all__ = ["Describable", "Driver", "Loadable", "RunEnd", "Runnable", "SampleBatch", "Stoppable", "Warmable", "check_batch"]



@dataclass(frozen=True)
class SampleBatch:
    """Samples ``k0 .. k0 + len - 1`` as recorded by the driver.

    ``y_m`` measured load position [m], ``u_V`` command (after the limits) [V],
    ``x1_m`` active-mass position [m] (NaN where the driver cannot know it).
    """

    k0: int
    y_m: np.ndarray
    u_V: np.ndarray
    x1_m: np.ndarray

    def __len__(self) -> int:
        return int(self.y_m.size)


def check_batch(plan: ExperimentPlan, batch: SampleBatch) -> str | None:
    """What in ``batch`` ``plan``'s limits forbid (a non-finite or out-of-limits ``u`` [V] or ``y`` [m]); None if nothing.

    See :meth:`~twomass.experiments.plan.Limits.violation`, the check ``archive import`` uses too.
    """
    return plan.limits.violation(batch.u_V, batch.y_m, batch.k0)


@dataclass(frozen=True)
class RunEnd:
    """How a run ended: ``status`` is complete, aborted or failed; ``reason`` says why."""

    status: RunStatus
    reason: str = ""
    n_samples: int = 0
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Loadable(Protocol):
    def load(self, plan: ExperimentPlan) -> None:
        """Prepare the plan (upload it to a target); nothing moves yet."""


@runtime_checkable
class Runnable(Protocol):
    def run(self) -> Iterator[SampleBatch]:
        """Start the loaded plan and yield its samples in order; ``self.end`` tells how it ended."""

    @property
    def end(self) -> RunEnd | None: ...


@runtime_checkable
class Stoppable(Protocol):
    def stop(self, success: bool = False) -> None:
        """End the run now; with ``success=False`` bring the hardware to its safe output."""


@runtime_checkable
class Describable(Protocol):
    def describe(self) -> dict[str, Any]:
        """What executes the run (driver, target, versions), recorded with every run."""


@runtime_checkable
class Warmable(Protocol):
    def warm(self, plan: ExperimentPlan) -> None:
        """Make ready what every run of ``plan``'s kind needs (compiled code), without running it; the
        engine calls it before it forks workers, so that they share it instead of each preparing it."""


@runtime_checkable
class Driver(Loadable, Runnable, Stoppable, Describable, Protocol):
    """Everything :func:`twomass.engine.execute` calls on a driver."""

    name: str
