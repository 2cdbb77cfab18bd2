"""Running one plan: a driver executes it, its samples stream into the archive (like bluesky's RunEngine).

Plans are data (:mod:`twomass.experiments`), drivers reach the hardware
(:mod:`twomass.drivers`), the archive stores (:mod:`twomass.archive`); this
module only connects them.  Every run is archived, also when it is aborted or
fails; Ctrl-C and SIGTERM (:class:`~twomass.errors.Terminated`, raised by the
CLI's or a pool worker's handler: :mod:`twomass.processes`) stop the driver
safely first.
"""

from __future__ import annotations

import contextlib
import json
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import __version__
from ..archive import Archive
from ..config import Config
from ..design.stage import LABELS, describe_loop
from ..drivers import Driver, DriverSpec, Stoppable
from ..errors import DesignWarning, DriverError, InputError, RunAborted, Terminated
from ..evaluate.metrics import run_metrics
from ..experiments.plan import ExperimentPlan
from ..processes import terminated
from ..record import RunObserver, ViewerWait, log_times_ns
from ..status import RunStatus

__all__ = ["RunFailure", "RunResult", "RunSummary", "check_loops", "execute", "run_meta", "summary_of"]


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
    plan_key: str = ""
    """The plan's key (:attr:`~twomass.experiments.ExperimentPlan.key`): which plan of a request this run is."""

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


@dataclass(frozen=True)
class RunFailure:
    """A plan whose run did not complete: what :func:`~twomass.engine.run_plans` gives in its place.

    ``status`` is how the run ended (aborted or failed), ``error`` the one-line reason.
    """

    plan_key: str
    status: RunStatus
    error: str
    run_id: str | None = None
    """The run archived for it, if one was (an aborted run is; a lost plan is not)."""

    def to_dict(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "plan_key": self.plan_key, "status": str(self.status), "error": self.error}

    @classmethod
    def of(cls, plan_key: str, exc: BaseException) -> RunFailure:
        """The failure a run's exception (a :class:`~twomass.errors.RunAborted` names its status and archived run) stands for."""
        return cls(plan_key, RunStatus(getattr(exc, "status", RunStatus.FAILED)), str(exc), getattr(exc, "run_id", None))


RunResult = RunSummary | RunFailure
"""One entry of :func:`run_plans`' results."""


def check_loops(plans: Sequence[ExperimentPlan], driver: DriverSpec, allow_unstable: bool = False) -> None:
    """Refuse, before anything runs, plans whose closed loop the model predicts unstable on a hardware driver.

    Each plan carries the model's prediction at its own delay (:attr:`ExperimentPlan.loop`).  On a driver that
    moves hardware (:attr:`DriverSpec.hardware`) a closed-loop plan without a prediction for its delay is
    refused (fail closed), and one predicted unstable unless ``allow_unstable``; elsewhere (the
    twin, where sweeps explore instability on purpose) it runs, with one :class:`~twomass.errors.DesignWarning`
    per controller and delay.

    Raises
    ------
    InputError
        ``refusing to run on the rig: C_FO at 1.1 tau_n: unstable (2 closed-loop roots ...), phase margin ...``.
    """
    unstable: dict[tuple[str, float], ExperimentPlan] = {}
    for plan in plans:
        if driver.hardware and plan.controller is not None and not plan.loop_predicted:
            raise InputError(f"refusing to run on the {driver.name}: plan {plan.key} carries no prediction of its loop at its "
                             f"delay tau = {plan.tau_s:.4g} s (build it with its controller, e.g. at_delay(..., ctrl))")
        if plan.predicted_unstable:
            unstable.setdefault((plan.controller_name, plan.delay_factor), plan)
    if not unstable:
        return
    texts = [describe_loop(LABELS.get(name, name), f, plan.loop) for (name, f), plan in unstable.items()]
    if driver.hardware and not allow_unstable:
        more = f" (and {len(texts) - 1} more controller/delay pair{'s' if len(texts) > 2 else ''})" if len(texts) > 1 else ""
        raise InputError(f"refusing to run on the {driver.name}: {texts[0]} on the configured model{more}; "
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
        "config_sources": list(cfg.sources),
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
    Ts = plan.Ts_s
    ys, us = [], []
    status, reason = RunStatus.FAILED, ""
    told: list[RunObserver] = []  # the observers told of the start are told of the end

    def finish(st: str, why: str, extra: dict | None = None) -> dict:
        row = writer.finish(st, why, extra)
        for obs in told:
            obs.run_finished(st, why, writer.count)
        return row

    try:
        # --live-wait: held before the driver starts, so a viewer who comes now sees every sample; the run then
        # starts when the wait ends (its log times count from there, not from before the wait)
        waited = False
        for obs in observers:
            if isinstance(obs, ViewerWait):
                waited = obs.wait_for_viewer(writer.run_id) or waited
        if waited:
            writer.restart_clock()
        for obs in observers:
            obs.run_started(writer.meta, writer.start_ns)
            told.append(obs)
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
        raise RunAborted(f"run {row['run_id']} {st}: {exc}", status=st, run_id=row["run_id"]) from None
    except BaseException as exc:
        _safe_stop(driver)
        if terminated():  # SIGTERM's Terminated was swallowed (a C callback) and became this error
            finish(RunStatus.ABORTED, Terminated().reason)
            raise Terminated() from exc
        finish(RunStatus.FAILED, f"{type(exc).__name__}: {exc}")
        raise
    row = finish(status, reason, extra)
    n = sum(a.size for a in ys)
    y = np.concatenate(ys) if ys else np.zeros(0)
    u = np.concatenate(us) if us else np.zeros(0)
    summary = summary_of(plan, row["run_id"], np.arange(n) * Ts, plan.r_m[:n], y, u, status, reason)
    if status != RunStatus.COMPLETE:
        raise RunAborted(f"run {row['run_id']} {status}: {reason}", status=status, run_id=row["run_id"])
    return summary


def _safe_stop(driver: Stoppable) -> None:
    with contextlib.suppress(Exception):  # the run is being archived as aborted anyway
        driver.stop(success=False)


def summary_of(plan: ExperimentPlan, run_id: str, t_s: np.ndarray, r_m: np.ndarray, y_m: np.ndarray, u_V: np.ndarray,
               status: RunStatus, reason: str = "", skipped: bool = False) -> RunSummary:
    """The :class:`RunSummary` of a run of ``plan`` from its samples (times [s], r and y [m], u [V])."""
    m = run_metrics(t_s, r_m, y_m, u_V, plan.eval_start_s, plan.eval_stop_s)
    return RunSummary(run_id=run_id, protocol=plan.protocol, controller=plan.controller_name, delay_factor=plan.delay_factor,
                      tau_s=plan.tau_s, repetition=plan.repetition, seed=plan.seed, e_rms_mm=m.e_rms_mm, e_max_mm=m.e_max_mm,
                      u_max_V=m.u_max_V, status=status, reason=reason, skipped=skipped, plan_key=plan.key)
