"""Running many plans: here one after the other, or on a :class:`~twomass.processes.WorkerPool`.

Pool workers end with the command: a terminated parent forwards SIGTERM to
them, and on Linux they get SIGTERM from the kernel when the parent dies, also
by SIGKILL (:mod:`twomass.processes`).  A terminated worker archives its
in-flight run as aborted and exits; it takes no more work.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future
from concurrent.futures import wait as futures_wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from ..archive import open_archive
from ..archive.claims import PlanClaims
from ..config import Config
from ..drivers import DriverSpec, Warmable
from ..errors import DriverError, RunAborted, TwomassError
from ..experiments.plan import ExperimentPlan
from ..experiments.planset import PlanSet
from ..processes import WorkerPool
from ..status import RunStatus
from .context import RunContext
from .execute import RunFailure, RunResult, check_loops, execute
from .resume import claimed, completed_keys, summary_from_archive

__all__ = ["PlanOrder", "run_plans"]


class PlanOrder:
    """Results handed on in the plans' order while they arrive in any: ``order.add(result)`` as each run ends (the
    ``on_result`` of :func:`run_plans`) calls ``emit`` for it and every later one that is ready, once all before
    it have been handed on; :meth:`flush` hands on what is still held (after a plan that never ended).

    Parameters
    ----------
    keys : sequence of str
        The plans' keys, in order (:meth:`~twomass.experiments.planset.PlanSet.keys`).
    emit : callable
        What receives each result.
    """

    def __init__(self, keys: Sequence[str], emit: Callable[[RunResult], None]) -> None:
        self._index = {key: i for i, key in enumerate(keys)}
        self._emit = emit
        self._held: dict[int, RunResult] = {}
        self._next = 0
        self._extra = len(self._index)

    def add(self, result: RunResult) -> None:
        """One result, as it arrives (a key not among the plans' is handed on after them all)."""
        i = self._index.get(result.plan_key)
        if i is None:
            i, self._extra = self._extra, self._extra + 1
        self._held[i] = result
        self._hand_on()

    def flush(self) -> None:
        """Hand on every result still held, in order."""
        for i in sorted(self._held):
            self._next = max(self._next, i)
            self._hand_on()

    def _hand_on(self) -> None:
        while self._next in self._held:
            self._emit(self._held.pop(self._next))
            self._next += 1


@dataclass(frozen=True)
class PlanTask:
    """What a pool worker needs to run one plan (picklable)."""

    plan: ExperimentPlan
    cfg: Config
    root: str
    driver: DriverSpec
    controller_doc: bytes | None
    claims: PlanClaims | None
    wait: bool


def _work(task: PlanTask) -> RunResult | None:
    """Run one plan in a pool worker (a run's own error is its :class:`RunFailure`)."""
    archive = open_archive(task.root)

    def run() -> RunResult:
        driver = task.driver.make(task.cfg)
        try:
            return execute(task.plan, driver, archive, task.cfg, task.controller_doc)
        except TwomassError as exc:
            return RunFailure.of(task.plan.key, exc)

    try:
        return claimed(task.plan, archive, task.cfg, task.claims, task.wait, run)
    except TwomassError as exc:  # the claim failed (a read-only archive), or the complete run there is unreadable
        return RunFailure(task.plan.key, RunStatus.FAILED, str(exc))


MAX_BROKEN_POOLS = 3
"""How often worker processes may die under a command before it gives up (each time the plans they held are lost)."""


def _lost(key: str) -> RunFailure:
    """The result of the plan ``key`` whose worker process died (killed): failed, and a resumed campaign runs it again."""
    return RunFailure(key, RunStatus.FAILED, f"lost: the worker process running plan {key} died (killed, e.g. by the "
                                             "OOM killer); its partial files are left for gc, and a resumed campaign runs it again")


def run_plans(plans: Sequence[ExperimentPlan], cfg: Config, ctx: RunContext, *, resume: bool = False,
              controller_docs: dict[str, bytes] | None = None, on_result: Callable[[RunResult], None] | None = None,
              keep_going: bool = True) -> list[RunResult]:
    """Run many plans into ``ctx.archive``, skipping those already complete there (``resume``).

    ``plans`` may be a :class:`~twomass.experiments.PlanSet`: each plan is then built when it is handed to a
    driver (in a pool, when it is submitted), so that memory stays flat however many there are.

    Before anything runs or is archived, plans whose loop the model predicts unstable are refused on
    hardware unless ``ctx.allow_unstable`` (:func:`~twomass.engine.check_loops`), and the driver is
    reached (:meth:`~twomass.drivers.DriverSpec.preflight`).  The plans run in
    ``ctx.processes_for(n)`` processes (one: here, one after the other), each writing its own runs
    into the shared archive.  Results come back in plan order; a run that did not complete yields a
    :class:`RunFailure` (with ``keep_going=False`` the first one ends the work: no further plan starts).

    With ``resume`` every plan is claimed before it runs (:mod:`twomass.archive.claims`),
    so that other processes resuming into the same archive at the same time
    split the plans with this one: the plans another process holds are left for
    last, then waited for, and taken from the archive once complete (or run
    here, if that process died or its run did not complete).

    Raises
    ------
    InputError
        A plan refused on hardware.
    DriverError
        The driver cannot be reached.
    """
    plans = PlanSet.of(plans)  # a plan is built when it is handed to a driver, never all up front
    check_loops(plans.headers(), ctx.driver, ctx.allow_unstable)
    ctx.driver.preflight(cfg)  # an unreachable target ends here, before anything is archived
    archive = ctx.archive
    docs = controller_docs or {}
    done = completed_keys(archive, cfg, ctx.driver.name) if resume else {}
    claims = PlanClaims(archive.root, cfg.digest(), ctx.driver.name) if resume else None
    results: list[RunResult | None] = [None] * len(plans)
    todo = []
    for i, key in enumerate(plans.keys()):
        if key in done:
            results[i] = summary = summary_from_archive(archive, plans[i], done[key])
            if on_result:
                on_result(summary)
        else:
            todo.append(i)
    failed = False

    def arrived(i: int, res: RunResult | None, left: list[int]) -> None:
        nonlocal failed
        if res is None:  # claimed by another process: waited for in the second pass
            left.append(i)
            return
        results[i] = res
        failed = failed or isinstance(res, RunFailure)
        if on_result:
            on_result(res)

    def more() -> bool:
        return keep_going or not failed

    workers = ctx.processes_for(len(todo))
    if workers > 1:
        warming = ctx.driver.make(cfg)
        if isinstance(warming, Warmable):  # once here, not once per forked worker (the twin's kernel: 0.4 s)
            warming.warm(plans[todo[0]])
        pool = WorkerPool(workers)
        futs: dict[Future, int] = {}
        broken = 0
        try:
            for wait in (False, True):
                left: list[int] = []
                queue = list(todo)
                while (queue and more()) or futs:
                    # one plan queued beyond those running (no worker waits for work), never more: after an
                    # error (a full disk) only the plans already handed to the pool run, not every plan left
                    while queue and more() and len(futs) <= workers:
                        i = queue.pop(0)
                        plan = plans[i]  # built now, just in time
                        task = PlanTask(plan, cfg, str(archive.root), ctx.driver, docs.get(plan.controller_name), claims, wait)
                        futs[pool.submit(_work, task)] = i
                    finished, _ = futures_wait(futs, return_when=FIRST_COMPLETED)
                    lost = False
                    for fut in sorted(finished, key=futs.__getitem__):
                        i = futs.pop(fut)
                        try:
                            res = fut.result()
                        except BrokenProcessPool:
                            res, lost = _lost(plans.key(i)), True
                        arrived(i, res, left)
                    if lost:  # a worker died (the OOM killer, a kill -9): the pool is gone with every plan it held
                        for i in sorted(futs.values()):
                            arrived(i, _lost(plans.key(i)), left)
                        futs.clear()
                        broken += 1
                        pool.close()
                        if broken > MAX_BROKEN_POOLS:
                            raise DriverError(f"the worker processes died {broken} times; last lost: {plans.key(i)}")
                        pool = WorkerPool(workers)  # the others go on in a new one
                todo = sorted(left)
        except KeyboardInterrupt:  # also Terminated: the workers archive their runs as aborted and exit
            for f in futs:
                f.cancel()
            pool.terminate()
            raise
        except BaseException:  # a worker's error that is not a run's (a full disk, a file-size limit): nothing more
            for f in futs:     # is submitted; what the pool holds (running, or the one queued) ends as it will
                f.cancel()
            raise
        finally:
            pool.close()
    else:
        driver = ctx.driver.make(cfg)
        for wait in (False, True):
            left = []
            for i in todo:
                if not more():
                    break
                plan = plans[i]

                def run(plan: ExperimentPlan = plan) -> RunResult:
                    try:
                        return execute(plan, driver, archive, cfg, docs.get(plan.controller_name), observers=ctx.observers)
                    except RunAborted as exc:
                        return RunFailure.of(plan.key, exc)

                arrived(i, claimed(plan, archive, cfg, claims, wait, run), left)
            todo = left
    return [r for r in results if r is not None]

