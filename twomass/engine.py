"""The run engine: executes plans on a driver and streams the samples into the archive.

Plans are data (:mod:`twomass.experiments`), drivers reach the hardware
(:mod:`twomass.drivers`), the archive stores (:mod:`twomass.archive`); the
engine only connects them, like bluesky's RunEngine.  Every run is archived,
also when it is aborted or fails; Ctrl-C and SIGTERM (:class:`~twomass.errors.Terminated`,
raised by the CLI's handler) stop the driver safely first.

Pool workers end with the campaign: a terminated parent forwards SIGTERM to
them, and on Linux they get SIGTERM from the kernel when the parent dies
(``PR_SET_PDEATHSIG``), also by SIGKILL.  A terminated worker archives its
in-flight run as aborted and exits; it takes no more work.

A resuming :func:`run_plans` (the campaign) claims each plan before it runs
it (:mod:`twomass.archive.claims`), so that campaigns started on one archive
at the same time split the plans and every plan gets one complete run.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass
from multiprocessing import get_all_start_methods, get_context
from typing import Any

import numpy as np

from . import __version__
from .archive import Archive, open_archive
from .archive.claims import PlanClaims
from .config import Config
from .design.stage import LABELS, describe_loop
from .drivers import HARDWARE_DRIVERS, Driver, Stoppable, Warmable, make_driver
from .errors import DesignWarning, DriverError, InputError, RunAborted, Terminated, TwomassError
from .evaluate.metrics import run_metrics
from .experiments.plan import ExperimentPlan
from .record import RunObserver, log_times_ns
from .status import RunStatus

__all__ = ["RunFailure", "RunResult", "RunSummary", "check_loops", "completed_keys", "execute", "pool_size", "run_meta",
           "run_plans"]


@dataclass(frozen=True)
class RunSummary:
    """One line per run, as ``twomass run --json`` prints it."""

    run_id: str
    protocol: str
    controller: str
    delay_factor: float
    tau_s: float
    repetition: int
    seed: int
    e_rms_mm: float
    e_max_mm: float
    u_max_V: float
    status: str
    reason: str = ""
    skipped: bool = False

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


@dataclass(frozen=True)
class RunFailure:
    """A plan whose run did not complete: what :func:`run_plans` gives in its place.

    ``status`` is how the run ended (aborted or failed), ``error`` the one-line
    reason, ``run_id`` the archived partial run when there is one.
    """

    plan_key: str
    status: RunStatus
    error: str

    def to_dict(self) -> dict[str, Any]:
        return {"run_id": None, "plan_key": self.plan_key, "status": str(self.status), "error": self.error}


RunResult = RunSummary | RunFailure
"""One entry of :func:`run_plans`' results."""


def check_loops(plans: Sequence[ExperimentPlan], driver_name: str, allow_unstable: bool = False) -> None:
    """Refuse, before anything runs, plans whose closed loop the model predicts unstable on a hardware driver.

    Each plan carries the model's prediction at its own delay (:attr:`ExperimentPlan.loop`).  On a driver of
    :data:`~twomass.drivers.HARDWARE_DRIVERS` such a plan is refused unless ``allow_unstable``; elsewhere (the
    twin, where sweeps explore instability on purpose) it runs, with one :class:`~twomass.errors.DesignWarning`
    per controller and delay.

    Raises
    ------
    InputError
        ``refusing to run on the rig: C_FO at 1.1 tau_n: unstable (2 closed-loop roots ...), phase margin ...``.
    """
    unstable: dict[tuple[str, float], ExperimentPlan] = {}
    for plan in plans:
        if plan.predicted_unstable:
            unstable.setdefault((plan.controller_name, plan.delay_factor), plan)
    if not unstable:
        return
    texts = [describe_loop(LABELS.get(name, name), f, plan.loop) for (name, f), plan in unstable.items()]
    if driver_name in HARDWARE_DRIVERS and not allow_unstable:
        more = f" (and {len(texts) - 1} more controller/delay pair{'s' if len(texts) > 2 else ''})" if len(texts) > 1 else ""
        raise InputError(f"refusing to run on the {driver_name}: {texts[0]} on the configured model{more}; "
                         "--allow-unstable runs it anyway")
    for text in texts:  # from here (stacklevel 1): Python's registry shows each text once, whoever checks again
        warnings.warn(DesignWarning(f"{text} on the configured model: the run may diverge"), stacklevel=1)


def run_meta(plan: ExperimentPlan, cfg: Config, driver_name: str, driver_info: dict | None = None) -> dict[str, Any]:
    """The metadata recorded with a run (the MCAP ``run`` record and the index row)."""
    d = plan.describe()
    return {
        "protocol": plan.protocol,
        "controller": plan.controller_name,
        "delay_factor": plan.delay_factor,
        "tau_s": plan.tau_s,
        "repetition": plan.repetition,
        "seed": plan.seed,
        "driver": driver_name,
        "Ts_s": plan.Ts_s,
        "eval_start_s": plan.eval_start_s,
        "eval_stop_s": plan.eval_stop_s,
        "plan_key": plan.key,
        "config_digest": cfg.digest(),
        "design_spec": plan.design_spec,
        "parameters": cfg.to_dict(),
        "plan": d,
        "driver_info": driver_info or {},
        "software_version": __version__,
    }


def _attachments(plan: ExperimentPlan, cfg: Config, controller_doc: bytes | None) -> dict[str, tuple[str, bytes]]:
    att = {
        "config.toml": ("application/toml", cfg.to_toml().encode()),
        "plan.json": ("application/json", json.dumps(plan.describe(), indent=1).encode()),
    }
    if plan.controller is not None:
        doc = controller_doc or json.dumps(plan.controller.to_dict(), indent=1).encode()
        att["controller.json"] = ("application/json", doc)
    return att


def execute(plan: ExperimentPlan, driver: Driver, archive: Archive, cfg: Config, controller_doc: bytes | None = None,
            progress: Callable[[int, int], None] | None = None, observers: Sequence[RunObserver] = ()) -> RunSummary:
    """Run one plan on ``driver`` and archive it (also when it ends early).

    Parameters
    ----------
    observers : sequence of RunObserver
        Told of the run's start, of every batch of samples and of its end (the live view).

    Raises
    ------
    RunAborted
        If the driver reported an abort or failed (the partial run is archived first).
    KeyboardInterrupt
        After stopping the driver safely and archiving the partial run as aborted
        (:class:`~twomass.errors.Terminated` too, with its reason).
    """
    info = driver.describe()
    writer = archive.begin_run(run_meta(plan, cfg, driver.name, info), _attachments(plan, cfg, controller_doc))
    for obs in observers:
        obs.run_started(writer.meta, writer.start_ns)
    Ts = plan.Ts_s
    ys, us = [], []
    status, reason = RunStatus.FAILED, ""

    def finish(st: str, why: str, extra: dict | None = None) -> dict:
        row = writer.finish(st, why, extra)
        for obs in observers:
            obs.run_finished(st, why, writer.count)
        return row

    try:
        driver.load(plan)
        batches = driver.run()  # held, not only iterated: an exception raised here would otherwise close it while
        for batch in batches:   # unwinding, before the handlers below stop the driver with the reason
            published_ns = time.time_ns()
            k = np.arange(batch.k0, batch.k0 + len(batch), dtype=np.int64)
            cols = {"t_s": k * Ts, "r_m": plan.r_m[k], "y_m": batch.y_m, "u_V": batch.u_V,
                    "u_ff_V": plan.u_ff_V[k], "d_V": plan.d_V[k], "x1_m": batch.x1_m}
            writer.append({"k": k, **cols}, published_ns)
            if observers:
                log_ns = log_times_ns(writer.start_ns, k, Ts)
                for obs in observers:
                    obs.samples(k, cols, log_ns)
            ys.append(batch.y_m)
            us.append(batch.u_V)
            if progress:
                progress(int(k[-1]) + 1, plan.n_samples)
        end = driver.end
        status, reason = (end.status, end.reason) if end else (RunStatus.FAILED, "driver reported no end")
        extra = {"driver_end": end.info if end else {}}
    except KeyboardInterrupt as exc:
        _safe_stop(driver)
        finish(RunStatus.ABORTED, exc.reason if isinstance(exc, Terminated) else "interrupted (Ctrl-C)")
        raise
    except DriverError as exc:
        _safe_stop(driver)
        st = exc.status if isinstance(exc, RunAborted) else RunStatus.ABORTED
        row = finish(st, str(exc))
        raise RunAborted(f"run {row['run_id']} {st}: {exc}", status=st) from None
    except BaseException as exc:
        _safe_stop(driver)
        if Terminated.signalled:  # SIGTERM's Terminated was swallowed (a C callback) and became this error
            finish(RunStatus.ABORTED, Terminated().reason)
            raise Terminated() from exc
        finish(RunStatus.FAILED, f"{type(exc).__name__}: {exc}")
        raise
    row = finish(status, reason, extra)
    n = sum(a.size for a in ys)
    y = np.concatenate(ys) if ys else np.zeros(0)
    u = np.concatenate(us) if us else np.zeros(0)
    m = run_metrics(np.arange(n) * Ts, plan.r_m[:n], y, u, plan.eval_start_s, plan.eval_stop_s)
    summary = RunSummary(run_id=row["run_id"], protocol=plan.protocol, controller=plan.controller_name,
                         delay_factor=plan.delay_factor, tau_s=plan.tau_s, repetition=plan.repetition, seed=plan.seed,
                         e_rms_mm=m.e_rms_mm, e_max_mm=m.e_max_mm, u_max_V=m.u_max_V, status=status, reason=reason)
    if status != RunStatus.COMPLETE:
        raise RunAborted(f"run {row['run_id']} {status}: {reason}", status=status)
    return summary


def _safe_stop(driver: Stoppable) -> None:
    with contextlib.suppress(Exception):  # the run is being archived as aborted anyway
        driver.stop(success=False)


def completed_keys(archive: Archive, cfg: Config, driver_name: str) -> dict[str, str]:
    """``plan_key -> run_id`` of the complete runs made with this configuration and driver."""
    df = archive.runs(status=RunStatus.COMPLETE, driver=driver_name)
    df = df[df["config_digest"] == cfg.digest()]
    return dict(zip(df["plan_key"], df["run_id"], strict=False))


def _summary_from_archive(archive: Archive, plan: ExperimentPlan, run_id: str) -> RunSummary:
    s = archive.samples(run_id, columns=["t_s", "r_m", "y_m", "u_V"])
    m = run_metrics(s["t_s"].to_numpy(), s["r_m"].to_numpy(), s["y_m"].to_numpy(), s["u_V"].to_numpy(), plan.eval_start_s, plan.eval_stop_s)
    return RunSummary(run_id=run_id, protocol=plan.protocol, controller=plan.controller_name, delay_factor=plan.delay_factor,
                      tau_s=plan.tau_s, repetition=plan.repetition, seed=plan.seed, e_rms_mm=m.e_rms_mm,
                      e_max_mm=m.e_max_mm, u_max_V=m.u_max_V, status=RunStatus.COMPLETE, skipped=True)


def _claimed(plan: ExperimentPlan, archive: Archive, cfg: Config, claims: PlanClaims | None, wait: bool,
             run: Callable[[], RunResult]) -> RunResult | None:
    """``run()`` the plan holding its claim, unless the archive got a complete run of it meanwhile.

    Parameters
    ----------
    claims : PlanClaims, optional
        None: no claims (the plan runs whatever the archive holds).
    wait : bool
        Wait while another process holds the plan's claim; else give up at once.

    Returns
    -------
    RunResult or None
        The run's result, the complete run another process made (as a skipped
        summary), or None if another process holds the claim (without ``wait``).
    """
    if claims is None:
        return run()
    with claims.hold(plan.key, wait) as mine:
        if not mine:
            return None
        run_id = completed_keys(archive, cfg, claims.driver).get(plan.key)  # another campaign may have completed it
        return _summary_from_archive(archive, plan, run_id) if run_id else run()


PR_SET_PDEATHSIG = 1
"""``prctl`` option (linux/prctl.h): the signal a process gets when its parent dies."""

TERMINATED_EXIT = 128 + signal.SIGTERM
"""Exit status of a worker (and of the CLI) ended by SIGTERM."""


class _Worker:
    """A pool worker's state: whether it is running a plan (SIGTERM then raises :class:`Terminated`, else it exits)."""

    busy = False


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
        ``min(workers, n_plans, os.cpu_count())``, at least 1.
    """
    return max(1, min(workers, n_plans, os.cpu_count() or 1))


def _on_worker_signal(signum: int, frame: object) -> None:
    """A pool worker's SIGTERM/SIGINT handler: interrupt the running plan (archived as aborted), or exit at once when idle."""
    if not _Worker.busy:
        os._exit(TERMINATED_EXIT)
    _Worker.busy = False
    Terminated.signalled = signum == signal.SIGTERM
    for sig in (signal.SIGTERM, signal.SIGINT):  # a second signal while the partial run is archived: ignored
        signal.signal(sig, signal.SIG_IGN)
    raise Terminated("interrupted (Ctrl-C)" if signum == signal.SIGINT else "terminated (SIGTERM)")


def _init_worker(parent_pid: int) -> None:
    """Pool initializer: end with the parent (``PR_SET_PDEATHSIG`` on Linux) and handle SIGTERM.

    Parameters
    ----------
    parent_pid : int
        The campaign's process; if it is already gone (it died before the
        death signal was set), the worker exits at once.
    """
    for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C on a terminal reaches the whole process group
        signal.signal(sig, _on_worker_signal)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl: no signal will come
        os._exit(TERMINATED_EXIT)


def _worker(args: tuple) -> RunResult | None:
    """Run one plan in a pool worker; a terminated worker exits once its partial run is archived."""
    _Worker.busy = True
    try:
        return _work(args)
    except Terminated:  # the partial run is archived; this process takes no more work
        sys.stderr.flush()
        os._exit(TERMINATED_EXIT)
    finally:
        _Worker.busy = False


def _work(args: tuple) -> RunResult | None:
    """Run one plan in a pool worker (:func:`_worker`)."""
    plan, cfg, root, driver_name, driver_opts, controller_doc, claims, wait = args
    archive = open_archive(root)

    def run() -> RunResult:
        driver = make_driver(driver_name, cfg, **driver_opts)
        try:
            return execute(plan, driver, archive, cfg, controller_doc)
        except TwomassError as exc:
            return RunFailure(plan.key, RunStatus(getattr(exc, "status", RunStatus.FAILED)), str(exc))

    try:
        return _claimed(plan, archive, cfg, claims, wait, run)
    except TwomassError as exc:  # the claim failed (a read-only archive), or the complete run there is unreadable
        return RunFailure(plan.key, RunStatus.FAILED, str(exc))


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """Send SIGTERM to the pool's worker processes (each archives its in-flight run as aborted)."""
    procs = dict(getattr(pool, "_processes", None) or {})  # ProcessPoolExecutor keeps no public list
    for pid in procs:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)


def run_plans(plans: Sequence[ExperimentPlan], cfg: Config, archive: Archive, driver_name: str = "sim",
              driver_opts: dict | None = None, workers: int = 1, resume: bool = True,
              controller_docs: dict[str, bytes] | None = None,
              on_result: Callable[[RunResult], None] | None = None,
              observers: Sequence[RunObserver] = (), allow_unstable: bool = False) -> list[RunResult]:
    """Run many plans, skipping those already complete in the archive (``resume``).

    With ``workers > 1`` the plans run in that many processes (at most one per
    plan left and per core: :func:`pool_size`), each writing its own runs into
    the shared archive; with ``observers`` (which live in this
    process) they run here, one after the other.  Results come back in plan
    order; a run that did not complete yields a :class:`RunFailure`.

    With ``resume`` every plan is claimed before it runs (:mod:`twomass.archive.claims`),
    so that other processes resuming into the same archive at the same time
    split the plans with this one: the plans another process holds are left for
    last, then waited for, and taken from the archive once complete (or run
    here, if that process died or its run did not complete).

    Plans whose loop the model predicts unstable are refused on a hardware driver unless
    ``allow_unstable`` (:func:`check_loops`).
    """
    check_loops(plans, driver_name, allow_unstable)
    driver_opts = driver_opts or {}
    docs = controller_docs or {}
    done = completed_keys(archive, cfg, driver_name) if resume else {}
    claims = PlanClaims(archive.root, cfg.digest(), driver_name) if resume else None
    results: list[RunResult | None] = [None] * len(plans)
    todo = []
    for i, plan in enumerate(plans):
        if plan.key in done:
            results[i] = summary = _summary_from_archive(archive, plan, done[plan.key])
            if on_result:
                on_result(summary)
        else:
            todo.append(i)

    def arrived(i: int, res: RunResult | None, left: list[int]) -> None:
        if res is None:  # claimed by another process: waited for in the second pass
            left.append(i)
            return
        results[i] = res
        if on_result:
            on_result(res)

    workers = pool_size(workers, len(todo))
    if workers > 1 and not observers:
        ctx = get_context("fork") if "fork" in get_all_start_methods() else get_context("spawn")
        warming: Driver = make_driver(driver_name, cfg, **driver_opts)
        if isinstance(warming, Warmable):  # once here, not once per forked worker (the twin's kernel: 0.4 s)
            warming.warm(plans[todo[0]])
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(os.getpid(),)) as pool:
            futs: dict = {}
            try:
                for wait in (False, True):
                    left: list[int] = []
                    queue = list(todo)
                    while queue or futs:
                        # one plan queued beyond those running (no worker waits for work), never more: after an
                        # error (a full disk) only the plans already handed to the pool run, not every plan left
                        while queue and len(futs) <= workers:
                            i = queue.pop(0)
                            futs[pool.submit(_worker, (plans[i], cfg, str(archive.root), driver_name, driver_opts,
                                                       docs.get(plans[i].controller_name), claims, wait))] = i
                        finished, _ = futures_wait(futs, return_when=FIRST_COMPLETED)
                        for fut in sorted(finished, key=futs.__getitem__):
                            arrived(futs.pop(fut), fut.result(), left)
                    todo = sorted(left)
            except KeyboardInterrupt:  # also Terminated: the workers archive their runs as aborted and exit
                for f in futs:
                    f.cancel()
                _terminate_workers(pool)
                raise
            except BaseException:  # a worker's error that is not a run's (a full disk, a file-size limit): nothing more
                for f in futs:     # is submitted; what the pool holds (running, or the one queued) ends as it will
                    f.cancel()
                raise
    else:
        driver = make_driver(driver_name, cfg, **driver_opts)
        for wait in (False, True):
            left = []
            for i in todo:
                plan = plans[i]

                def run(plan: ExperimentPlan = plan) -> RunResult:
                    try:
                        return execute(plan, driver, archive, cfg, docs.get(plan.controller_name), observers=observers)
                    except RunAborted as exc:
                        return RunFailure(plan.key, RunStatus(exc.status), str(exc))

                arrived(i, _claimed(plan, archive, cfg, claims, wait, run), left)
            todo = left
    return [r for r in results if r is not None]
