"""Running a sweep on Dask: an embedded ``LocalCluster`` or any cluster by address.

Work flows one way: the client (the process that runs ``twomass sweep``)
validates the spec, designs the controllers once, cuts the missing points into
tasks (:func:`~twomass.sweep.points.make_batches`) and submits them; each task
(:func:`run_batch`, on a worker) builds the plan once per delay factor, runs its
draws as lanes of the lean kernel (:mod:`twomass.drivers.lanes`) and returns a
few numbers per point; the client writes each task's result as one atomic chunk
(:class:`~twomass.sweep.store.SweepStore`).

Why the client writes: workers of a remote cluster need not see the archive's
filesystem, and one writer needs no coordination.  A task whose worker dies is
rescheduled by Dask; its future resolves once, so its chunk is written once
(and a rewrite would have the same name and content).  A killed client leaves
whole chunks only; run again, it skips their points.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..design import Controller, DiscreteController, build_controller
from ..drivers.lanes import run_lanes
from ..drivers.sim import twin_from_config
from ..errors import DriverError, InputError, TwomassError
from ..experiments import disturbance_plan, tracking_plan
from ..experiments.plan import ExperimentPlan
from ..experiments.protocols import at_delay, check_delay_factor, run_duration_s
from ..processes import usable_cores
from .criterion import VerdictCriterion, point_status
from .points import (
    Batch,
    Point,
    check_draws,
    draw_truth,
    make_batches,
    missing,
    sweep_points,
    truth_config,
)
from .spec import SweepSpec
from .store import SweepStore
from .verdict import classify, verdict_windows

__all__ = ["BatchJob", "SweepRun", "code_digest", "connect", "run_batch", "run_points", "validate_spec"]

DEFAULT_LANES = 64          # draws stepped together in one kernel call
MAX_POINTS_PER_TASK = 512   # about 5 s of work per task on one core
MIN_POINTS_PER_TASK = 16
CONNECT_TIMEOUT_S = 5.0     # reaching a scheduler given by --scheduler
WORKER_WAIT_S = 60.0        # a scheduler without workers for this long is an error


# ---------------------------------------------------------------------------- worker side

@dataclass(frozen=True)
class BatchJob:
    """Everything one task needs (shipped to a worker): the nominal configuration, the designed
    controller, the points and their drawn truths."""

    cfg: Config
    controller: Controller
    disc: DiscreteController
    crit: VerdictCriterion
    batch: Batch
    truths: Mapping[int, Mapping[str, float]]
    truth_keys: tuple[str, ...]
    lanes: int


_TEMPLATES: dict[tuple[str, str, str], ExperimentPlan] = {}  # one plan per (configuration, controller, protocol) per process


def quiet_from_s(cfg: Config, protocol: str) -> float | None:
    """When the protocol's excitation is over [s] (tracking: the end of the transition), None if it lasts."""
    if protocol == "tracking":
        tp = cfg.protocol.tracking
        return tp.start_s + tp.transition_s
    return None


def _plan(cfg: Config, ctrl: Controller, disc: DiscreteController, protocol: str, delay_factor: float, seed: int) -> ExperimentPlan:
    if protocol == "tracking":
        return tracking_plan(cfg, ctrl, delay_factor, 1, seed, disc=disc)
    # a sweep goes past the delays at which the linear model admits the amplitude: no saturation check
    return disturbance_plan(cfg, ctrl, delay_factor, 1, seed, disc=disc, check_saturation=False)


def _template(cfg: Config, ctrl: Controller, disc: DiscreteController, protocol: str, delay_factor: float) -> ExperimentPlan:
    key = (cfg.digest(), ctrl.name, protocol)
    plan = _TEMPLATES.get(key)
    if plan is None:
        if len(_TEMPLATES) > 8:
            _TEMPLATES.clear()
        plan = _TEMPLATES[key] = _plan(cfg, ctrl, disc, protocol, delay_factor, 0)
    return plan


def run_batch(job: BatchJob) -> dict[str, Any]:
    """Run one task's points (on a worker); returns the chunk's columns plus ``compute_s`` [s].

    The plan is built once per delay factor (from a per-process template), each draw's twin
    once per task, and the draws of a delay factor run together as lanes.
    """
    t0 = time.perf_counter()
    cfg, ctrl, b = job.cfg, job.controller, job.batch
    template = _template(cfg, ctrl, job.disc, b.protocol, b.groups[0][0])
    twins = {}
    discs = {}
    dist: dict[int, np.ndarray] = {}
    for p in b.points:
        if p.draw not in twins:
            twins[p.draw] = twin_from_config(truth_config(cfg, job.truths[p.draw], p.draw))
            discs[p.draw] = twins[p.draw].discretize(cfg.rig.Ts_s)
        if b.protocol == "disturbance" and p.seed not in dist:
            dist[p.seed] = _plan(cfg, ctrl, job.disc, b.protocol, b.groups[0][0], p.seed).d_V
    cols: dict[str, list[Any]] = {k: [] for k in ("key", "index", "protocol", "controller", "delay_factor", "tau_s", "draw", "seed",
                                                  "e_rms_mm", "e_max_mm", "u_max_V", "samples", "status", "stable", "verdict",
                                                  "sigma_prev_mm", "sigma_last_mm", "limit_fraction")}
    for key in job.truth_keys:
        cols[f"truth_{key}"] = []
    quiet = quiet_from_s(cfg, b.protocol)
    for f, pts in b.groups:
        plan = at_delay(cfg, template, f)
        windows = verdict_windows(plan, job.crit, quiet)
        for i in range(0, len(pts), job.lanes):
            lane_pts = pts[i:i + job.lanes]
            st = run_lanes(plan, [twins[p.draw] for p in lane_pts], [p.seed for p in lane_pts], windows,
                           [dist[p.seed] for p in lane_pts] if b.protocol == "disturbance" else None,
                           [discs[p.draw] for p in lane_pts])
            stable, verdict = classify(st, job.crit, growth_rule=quiet is not None)
            for j, p in enumerate(lane_pts):
                cols["key"].append(p.key)
                cols["index"].append(p.index)
                cols["protocol"].append(p.protocol)
                cols["controller"].append(p.controller)
                cols["delay_factor"].append(p.delay_factor)
                cols["tau_s"].append(plan.tau_s)
                cols["draw"].append(p.draw)
                cols["seed"].append(p.seed)
                for key in job.truth_keys:
                    cols[f"truth_{key}"].append(float(job.truths[p.draw][key]))
                cols["e_rms_mm"].append(float(st.e_rms_mm[j]))
                cols["e_max_mm"].append(float(st.e_max_mm[j]))
                cols["u_max_V"].append(float(st.u_max_V[j]))
                cols["samples"].append(int(st.samples[j]))
                cols["status"].append(point_status(bool(st.diverged[j]), bool(st.watchdog[j])))
                cols["stable"].append(bool(stable[j]))
                cols["verdict"].append(str(verdict[j]))
                cols["sigma_prev_mm"].append(float(st.sigma_prev_mm[j]))
                cols["sigma_last_mm"].append(float(st.sigma_last_mm[j]))
                cols["limit_fraction"].append(float(st.limit_fraction[j]))
    return {"batch_id": b.batch_id, "columns": cols, "compute_s": time.perf_counter() - t0, "pid": os.getpid()}


def code_digest() -> str:
    """sha256 (12 hex digits) of the sources that compute a sweep's numbers; client and workers must agree."""
    from .. import drivers

    base = Path(drivers.__file__).parent.parent
    h = hashlib.sha256()
    for rel in ("drivers/kernel.py", "drivers/lanes.py", "drivers/sim.py", "sweep/execute.py", "sweep/points.py",
                "sweep/verdict.py", "sweep/criterion.py", "experiments/protocols.py", "experiments/plan.py", "experiments/signals.py",
                "design/feedforward.py", "model/actuator.py", "model/plant.py", "evaluate/metrics.py"):
        h.update(rel.encode())
        h.update((base / rel).read_bytes())
    return h.hexdigest()[:12]


def _worker_identity() -> dict[str, str]:
    import twomass

    return {"twomass": twomass.__version__, "code": code_digest(), "path": str(Path(twomass.__file__).parent)}


# ---------------------------------------------------------------------------- client side

def _quiet_distributed() -> None:
    for name in ("distributed", "distributed.worker", "distributed.nanny", "distributed.scheduler", "distributed.core",
                 "distributed.comm", "distributed.client", "tornado", "bokeh"):
        logging.getLogger(name).setLevel(logging.ERROR)


def check_address(address: str) -> str:
    """``address`` as ``SCHEME://HOST:PORT`` (``tcp://`` if none is given).

    Raises
    ------
    InputError
        Not ``tcp|tls|ws|wss://HOST:PORT`` with a port in 1..65535.
    """
    addr = address.strip()
    if "://" not in addr:
        addr = "tcp://" + addr
    scheme, _, rest = addr.partition("://")
    host, _, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls", "ws", "wss") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--scheduler takes tcp://HOST:PORT, got {address!r}")
    return addr


@dataclass
class Cluster:
    """A connected Dask client (and the embedded cluster it owns, if any)."""

    client: Any
    address: str
    embedded: bool
    cluster: Any = None
    dashboard: bool = False
    """An embedded cluster started with its dashboard."""

    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    @property
    def dashboard_link(self) -> str | None:
        """The URL of the cluster's Dask dashboard (None: it serves none; the client's link names the default port even then)."""
        if self.embedded and not self.dashboard:
            return None
        try:
            if "dashboard" not in self.client.scheduler_info(n_workers=0).get("services", {}):
                return None
            link = self.client.dashboard_link
        except (AttributeError, KeyError, OSError, TypeError):
            return None
        return str(link) if link else None

    def worker_pids(self) -> list[int]:
        return [int(v) for v in self.client.run(os.getpid).values()]

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing after an error must not mask it
            self.client.close(timeout=5)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=10)


def connect(scheduler: str | None = None, workers: int | None = None, dashboard: bool = False) -> Cluster:
    """Start an embedded ``LocalCluster`` of ``workers`` processes (default: one per core), or connect to ``scheduler``.

    ``dashboard``: the embedded cluster serves Dask's dashboard on a free port (:attr:`Cluster.dashboard_link`;
    bokeh draws it); a scheduler's own dashboard is whatever it serves.

    Raises
    ------
    InputError
        A malformed address, or ``workers`` < 1, or ``workers`` with a scheduler.
    DriverError
        The scheduler cannot be reached, or has no worker within 60 s, or a worker runs other code.
    """
    from distributed import Client, LocalCluster

    _quiet_distributed()
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if scheduler is not None:
        if workers is not None:
            raise InputError("--workers sizes the embedded cluster; with --scheduler the cluster's own workers run the sweep")
        addr = check_address(scheduler)
        try:
            client = Client(addr, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            reason = " ".join(str(exc).split()) or type(exc).__name__
            raise DriverError(f"cannot reach the Dask scheduler at {addr}: {reason[:200]}") from None
        cl = Cluster(client=client, address=addr, embedded=False)
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            cl.close()
            raise DriverError(f"the Dask scheduler at {addr} has no worker (waited {WORKER_WAIT_S:g} s); start some with "
                              f"`dask worker {addr}`") from None
    else:
        n = workers or usable_cores()
        # the embedded workers log only what is CRITICAL: a task's error reaches the client as its exception, and what they
        # log at ERROR is their shutdown (under load, a heartbeat to a scheduler that has closed: a traceback on stderr
        # after a sweep that succeeded, seen in test_concurrency)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0" if dashboard else None,
                               silence_logs=logging.CRITICAL, death_timeout=30)
        client = Client(cluster, set_as_default=False)
        cl = Cluster(client=client, address=cluster.scheduler_address, embedded=True, cluster=cluster, dashboard=dashboard)
    _check_workers(cl)
    return cl


def _check_workers(cl: Cluster) -> None:
    want = _worker_identity()
    try:
        ids = cl.client.run(_worker_identity)
    except Exception as exc:
        cl.close()
        raise DriverError(f"the Dask workers at {cl.address} cannot run twomass ({type(exc).__name__}: {str(exc)[:200]})") from None
    for addr, got in ids.items():
        if got["twomass"] != want["twomass"] or got["code"] != want["code"]:
            cl.close()
            raise DriverError(f"Dask worker {addr} runs twomass {got['twomass']} (code {got['code']}, {got['path']}), this client "
                              f"{want['twomass']} (code {want['code']}, {want['path']}); install the same twomass on every worker")


def validate_spec(spec: SweepSpec, cfg: Config) -> None:
    """Every check that needs the configuration, before anything runs (delays, draws, verdict windows)."""
    for proto in spec.protocols:
        for f in spec.delay_factors:
            check_delay_factor(f, cfg, run_duration_s(cfg, proto))
    check_draws(spec, cfg)


@dataclass
class SweepRun:
    """What one invocation did: points run now, skipped (already stored), timings."""

    ran: int = 0
    skipped: int = 0
    tasks: int = 0
    workers: int = 0
    exec_s: float = 0.0
    compute_s: float = 0.0
    worker_pids: set[int] = field(default_factory=set)

    @property
    def overhead_fraction(self) -> float | None:
        """``1 - (sum of task compute time) / (workers x wall time of the execution)``: scheduling, transfer, idle."""
        if self.exec_s <= 0 or self.workers <= 0:
            return None
        return 1.0 - self.compute_s / (self.workers * self.exec_s)


def points_per_task(n_points: int, n_workers: int, lanes: int) -> int:
    """About four tasks per worker, each between 16 and 512 points (and at least one lane block)."""
    per = -(-n_points // max(1, 4 * n_workers))
    return int(min(MAX_POINTS_PER_TASK, max(MIN_POINTS_PER_TASK, min(lanes, n_points), per)))


def run_points(spec: SweepSpec, cfg: Config, store: SweepStore, cluster_factory: Callable[[], Cluster],
               controllers: Mapping[str, Controller], batch_points: int | None = None, lanes: int = DEFAULT_LANES,
               on_progress: Callable[[int, int], None] | None = None,
               on_cluster: Callable[[Cluster], None] | None = None) -> SweepRun:
    """Run the points of ``spec`` that ``store`` lacks on the cluster that ``cluster_factory`` connects to.

    Parameters
    ----------
    on_progress : callable, optional
        ``on_progress(done, total)`` after each stored task (counts of points).
    on_cluster : callable, optional
        Told the cluster once it is up (to show its dashboard's link).
    """
    points = sweep_points(spec)
    done = store.done_keys()
    todo = missing(points, done)
    run = SweepRun(skipped=len(points) - len(todo))
    if on_progress:
        on_progress(run.skipped, len(points))
    if not todo:
        return run
    truth_keys = tuple(u.key for u in spec.uncertainty)
    truths = {j: draw_truth(spec, cfg, j) for j in sorted({p.draw for p in todo})}
    discs = {n: c.discretize(cfg.rig.Ts_s) for n, c in controllers.items()}
    for proto in spec.protocols:  # the verdict windows fit the runs: refused here, not in a worker
        plan = _plan(cfg, next(iter(controllers.values())), next(iter(discs.values())), proto, spec.delay_factors[0], spec.seed + 1)
        verdict_windows(plan, spec.verdict, quiet_from_s(cfg, proto))
    with ExitStack() as stack:
        cl = cluster_factory()
        stack.callback(cl.close)
        if on_cluster:
            on_cluster(cl)
        nw = max(1, cl.n_workers())
        lanes = max(1, min(lanes, spec.draws))
        per = batch_points or points_per_task(len(todo), nw, lanes)
        batches = make_batches(todo, lanes, per)
        run.tasks, run.workers = len(batches), nw
        jobs = [BatchJob(cfg=cfg, controller=controllers[b.controller], disc=discs[b.controller], crit=spec.verdict, batch=b,
                         truths={p.draw: truths[p.draw] for p in b.points}, truth_keys=truth_keys, lanes=lanes) for b in batches]
        _execute(cl, spec, store, jobs, run, len(points), on_progress)
    return run


def _execute(cl: Cluster, spec: SweepSpec, store: SweepStore, jobs: Sequence[BatchJob], run: SweepRun, total: int,
             on_progress: Callable[[int, int], None] | None) -> None:
    client = cl.client
    pending = list(reversed(jobs))
    inflight: dict[Any, BatchJob] = {}
    t0 = time.perf_counter()
    stalled_since: float | None = None
    stored = run.skipped
    try:
        while pending or inflight:
            nw = cl.n_workers()
            while pending and len(inflight) < 2 * max(nw, 1) + 2:
                job = pending.pop()
                fut = client.submit(run_batch, job, key=f"twomass-sweep-{spec.name}-{job.batch.batch_id}", pure=False)
                inflight[fut] = job
            finished = _wait_any(list(inflight), timeout_s=5.0)
            if not finished:
                if nw == 0:
                    stalled_since = stalled_since or time.perf_counter()
                    if time.perf_counter() - stalled_since > WORKER_WAIT_S:
                        raise DriverError(f"the Dask cluster at {cl.address} has had no worker for {WORKER_WAIT_S:g} s; "
                                          f"{stored} of {total} points are stored, run the sweep again to continue")
                else:
                    stalled_since = None
                continue
            stalled_since = None
            for fut in finished:
                job = inflight.pop(fut)
                try:
                    out = fut.result()
                except TwomassError:
                    raise
                except Exception as exc:
                    raise DriverError(f"sweep task {job.batch.batch_id} failed: {type(exc).__name__}: "
                                      f"{' '.join(str(exc).split())[:300]}; {stored} of {total} points are stored") from None
                store.write_chunk(out["batch_id"], out["columns"])
                n = len(job.batch)
                run.ran += n
                run.compute_s += float(out["compute_s"])
                run.worker_pids.add(int(out["pid"]))
                stored += n
                if on_progress:
                    on_progress(stored, total)
    except BaseException:
        for fut in inflight:
            fut.cancel()
        raise
    finally:
        run.exec_s = time.perf_counter() - t0


def _wait_any(futures: Sequence[Any], timeout_s: float) -> list[Any]:
    """The futures that are done, waiting up to ``timeout_s`` [s] for the first (polled every 20 ms)."""
    end = time.perf_counter() + timeout_s
    while True:
        done = [f for f in futures if f.done()]
        if done or time.perf_counter() >= end:
            return done
        time.sleep(0.02)


def design_controllers(cfg: Config, names: Sequence[str]) -> dict[str, Controller]:
    """The nominal controllers, designed once on the client."""
    return {n: build_controller(cfg, n) for n in names}


def plan_for_point(cfg: Config, ctrl: Controller, point: Point) -> ExperimentPlan:
    """The ordinary plan of a point (repetition ``draw + 1``, the point's seed), as ``twomass run`` builds it."""
    disc = ctrl.discretize(cfg.rig.Ts_s)
    if point.protocol == "tracking":
        return tracking_plan(cfg, ctrl, point.delay_factor, point.draw + 1, point.seed, disc=disc)
    return disturbance_plan(cfg, ctrl, point.delay_factor, point.draw + 1, point.seed, disc=disc, check_saturation=False)
