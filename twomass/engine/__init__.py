"""The run engine: executes plans on a driver and streams the samples into the archive.

Plans are data (:mod:`twomass.experiments`), drivers reach the hardware
(:mod:`twomass.drivers`), the archive stores (:mod:`twomass.archive`); the
engine only connects them, like bluesky's RunEngine.  By job:

* :mod:`.execute`: one plan on one driver into the archive (:func:`execute`), the
  run's metadata, its result, and the check of the plans' loops before anything runs;
* :mod:`.resume`: what the archive already holds, and plan claims between processes;
* :mod:`.plans`: many plans, here or on a worker pool (:func:`run_plans`);
* :mod:`.context`: how plans run (:class:`RunContext`).
"""

from .context import RunContext, pool_size
from .execute import RunFailure, RunResult, RunSummary, check_loops, execute, run_meta, summary_of
from .plans import PlanOrder, run_plans
from .resume import claimed, completed_keys, summary_from_archive

__all__ = [
    "PlanOrder",
    "RunContext",
    "RunFailure",
    "RunResult",
    "RunSummary",
    "check_loops",
    "claimed",
    "completed_keys",
    "execute",
    "pool_size",
    "run_meta",
    "run_plans",
    "summary_from_archive",
    "summary_of",
]
