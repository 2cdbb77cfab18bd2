"""How plans run: one value (:class:`RunContext`) instead of a handful of loose parameters."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from ..archive import Archive
from ..drivers import DriverSpec
from ..errors import InputError
from ..processes import usable_cores
from ..record import RunObserver

__all__ = ["RunContext", "pool_size"]


def pool_size(workers: int, n_plans: int) -> int:
    """How many worker processes to start: ``workers``, capped at the plans and the cores.

    Parameters
    ----------
    workers : int
        The requested number (``--workers``).
    n_plans : int
        The plans left to run.

    Returns
    -------
    int
        ``min(workers, n_plans, usable_cores())``, at least 1.
    """
    return max(1, min(workers, n_plans, usable_cores()))


@dataclass(frozen=True)
class RunContext:
    """Where and how plans run.

    Attributes
    ----------
    archive : Archive
        Every run goes there.
    driver : DriverSpec
        Which driver runs the plans (default: the twin).
    workers : int
        Processes for the runs (``--workers``): used where the driver allows runs in parallel and
        nothing watches the runs live (:meth:`processes_for`).
    observers : sequence of RunObserver
        Watch every run while it executes (the live view); the runs then go one after the other.
    allow_unstable : bool
        Run on hardware plans whose loop the model predicts unstable (refused without it).

    Raises
    ------
    InputError
        ``workers < 1``.
    """

    archive: Archive
    driver: DriverSpec = field(default_factory=DriverSpec)
    workers: int = 1
    observers: Sequence[RunObserver] = ()
    allow_unstable: bool = False

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise InputError(f"--workers must be >= 1, got {self.workers}")

    def processes_for(self, n_plans: int) -> int:
        """The one serial-or-parallel choice: how many processes run ``n_plans`` plans (1: here, one after the other)."""
        if not self.driver.parallel or self.observers:
            return 1
        return pool_size(self.workers, n_plans)
