"""``twomass sweep``: spec -> points -> Dask -> chunks -> ``points.parquet`` -> kept runs -> report."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..archive import open_archive
from ..config import Config
from ..design import Controller
from ..errors import InputError, RunAborted
from ..status import RunStatus
from .execute import (
    Cluster,
    SweepRun,
    check_address,
    connect,
    design_controllers,
    plan_for_point,
    run_points,
    validate_spec,
)
from .linear import design_boundary, twin_boundary
from .points import Point, truth_config
from .report import build_report
from .spec import SweepSpec
from .store import SweepStore

__all__ = ["SweepResult", "criterion_text", "keep_worst", "run_sweep"]


def criterion_text(spec: SweepSpec) -> str:
    """The stability criterion of ``spec`` in one paragraph."""
    c = spec.verdict
    return (f"Over two windows of {c.window_s:g} s at the end of each run (prev, last) a run is unstable if the stroke watchdog "
            f"ended it (watchdog) or its command or measurement became non-finite (diverged); or if in last the actuator "
            f"is at a limit (command at u_min/u_max or the active mass at an end stop) in >= {c.limit_fraction:.3g} of the samples "
            f"(saturated); or, for tracking (whose excitation is over before the windows), if std(e) over last is "
            f">= {c.decay_ratio:g} x std(e) over prev and >= {c.floor_mm:g} mm (not-decaying: a "
            f"growing or sustained oscillation). Otherwise it is stable.")



@dataclass
class SweepResult:
    """What ``twomass sweep --json`` prints (:meth:`to_dict`) and more."""

    name: str
    directory: Path
    points: int
    complete: int
    stable: int
    run: SweepRun
    boundaries: dict[str, dict[str, dict[str, Any]]]
    linear: dict[str, Any]
    files: list[str]
    kept: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        first = next(iter(self.boundaries.values()), {})
        return {
            "sweep": self.name,
            "points": self.points,
            "complete": self.complete,
            "stable": self.stable,
            "ran": self.run.ran,
            "skipped": self.run.skipped,
            "boundary": {c: b["boundary"] for c, b in first.items()},
            "linear_boundary": {c: v["design"] for c, v in self.linear.items()},
            "linear_boundary_twin": {c: v["twin"] for c, v in self.linear.items()},
            "boundaries": self.boundaries,
            "directory": str(self.directory),
            "files": self.files,
            "kept": self.kept,
            "tasks": self.run.tasks,
            "workers": self.run.workers,
            "exec_s": self.run.exec_s,
            "overhead_fraction": self.run.overhead_fraction,
        }


def linear_predictions(cfg: Config, spec: SweepSpec, ctrls: Mapping[str, Controller]) -> dict[str, Any]:
    """Per controller: the design-model prediction and, per protocol, the linearised-twin prediction."""
    out: dict[str, Any] = {}
    for name, ctrl in ctrls.items():
        f, dm = design_boundary(cfg, ctrl)
        tw = {p: twin_boundary(cfg, ctrl, p) for p in spec.protocols}
        out[name] = {"design": f, "design_dm_s": dm, "twin": {p: v[0] for p, v in tw.items()},
                     "twin_dm_s": {p: v[1] for p, v in tw.items()}}
    return out


def keep_worst(spec: SweepSpec, cfg: Config, ctrls: Mapping[str, Controller], points: Any, archive: Any, n: int) -> list[dict[str, Any]]:
    """Archive the ``n`` worst runs (largest e_RMS) per protocol and controller as ordinary runs (MCAP + parquet).

    Each is re-run through the ordinary engine on its drawn twin (repetition ``draw + 1``, the point's
    seed); its e_RMS is reported beside the sweep's.  A point whose run the archive holds complete already
    (the same plan on the same twin: a resumed sweep, or another sweep that kept it) is not run again: its
    run is reported.  Each plan is claimed while it runs, as a campaign claims its plans
    (:func:`twomass.engine.resume.claimed`), so that sweeps at the same time do not archive it twice.
    """
    from ..archive.claims import PlanClaims
    from ..drivers.sim import SimDriver
    from ..engine import RunFailure, RunResult, RunSummary, execute
    from ..engine.resume import claimed
    from ..evaluate.metrics import run_metrics
    from ..experiments.plan import ExperimentPlan
    from .points import draw_truth

    kept: list[dict[str, Any]] = []
    if n <= 0:
        return kept
    for (proto, ctrl), g in points.groupby(["protocol", "controller"], sort=False):
        worst = g.sort_values(["e_rms_mm", "index"], ascending=[False, True], na_position="first").head(n)
        for row in worst.itertuples(index=False):
            p = Point(int(row.index), str(proto), str(ctrl), float(row.delay_factor), int(row.draw), int(row.seed))
            tcfg = truth_config(cfg, draw_truth(spec, cfg, p.draw), p.draw)
            plan = plan_for_point(tcfg, ctrls[p.controller], p)

            def run(plan: ExperimentPlan = plan, tcfg: Config = tcfg) -> RunResult:
                try:
                    return execute(plan, SimDriver(tcfg), archive, tcfg)
                except RunAborted as exc:
                    return RunFailure(plan.key, RunStatus(exc.status), str(exc), exc.run_id)

            claims = PlanClaims(archive.root, tcfg.digest(), SimDriver.name)
            res = claimed(plan, archive, tcfg, claims, True, run)  # waits while another process holds the claim
            if isinstance(res, RunSummary):  # run now, or complete in the archive already
                run_id, e_rms, status = res.run_id, res.e_rms_mm, str(res.status)
            else:  # the run did not complete (the watchdog ended it): archived as it ended
                if isinstance(res, RunFailure) and res.run_id is not None:
                    run_id = res.run_id
                else:  # the archive's latest run of the plan
                    df = archive.runs(protocol=p.protocol, controller=p.controller)
                    df = df[df["plan_key"] == plan.key].sort_values("started_utc")
                    run_id = str(df["run_id"].iloc[-1])
                smp = archive.samples(run_id, columns=["t_s", "r_m", "y_m", "u_V"])
                e_rms = run_metrics(smp["t_s"].to_numpy(), smp["r_m"].to_numpy(), smp["y_m"].to_numpy(), smp["u_V"].to_numpy(),
                                    plan.eval_start_s, plan.eval_stop_s).e_rms_mm
                status = str(res.status if isinstance(res, RunFailure) else RunStatus.FAILED)
            kept.append({"key": p.key, "run_id": run_id, "status": status, "verdict": str(row.verdict),
                         "e_rms_mm_sweep": float(row.e_rms_mm), "e_rms_mm_run": float(e_rms)})
    return kept


def run_sweep(spec: SweepSpec, cfg: Config, archive: str | Path | None = None, scheduler: str | None = None,
              workers: int | None = None, keep_samples: int = 0, batch_points: int | None = None,
              controllers: Mapping[str, Controller] | None = None,
              on_progress: Callable[[int, int], None] | None = None,
              cluster_factory: Callable[[], Cluster] | None = None, dashboard: bool = False,
              on_dashboard: Callable[[str], None] | None = None) -> SweepResult:
    """Run (or resume) a sweep into ``<archive>/sweeps/<name>/`` and write its report.

    ``dashboard``: the embedded cluster serves Dask's dashboard; ``on_dashboard(url)`` is told the link of the
    cluster's dashboard (also a scheduler's), once it is up.

    Raises
    ------
    ConfigError, InputError
        An invalid spec for this configuration, a different spec under an existing name, bad options.
    DriverError
        An unreachable scheduler, no workers, a failed task.
    ArchiveError
        A missing or read-only archive, an unreadable chunk.
    """
    if keep_samples < 0:
        raise InputError(f"--keep-samples must be >= 0, got {keep_samples}")
    if batch_points is not None and batch_points < 1:
        raise InputError(f"--batch-points must be >= 1, got {batch_points}")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if scheduler is not None:
        check_address(scheduler)
        if workers is not None:
            raise InputError("--workers sizes the embedded cluster; with --scheduler the cluster's own workers run the sweep")
    validate_spec(spec, cfg)
    factory = cluster_factory or (lambda: connect(scheduler, workers, dashboard=dashboard))
    # reach the cluster before anything is written (an unreachable scheduler fails in seconds, leaves no sweeps/NAME/)
    probe = factory() if scheduler is not None else None
    try:
        arch = open_archive(archive, create=True)
        store = SweepStore(arch.sweep_dir(spec.name), spec, cfg)
    except BaseException:
        if probe is not None:
            probe.close()
        raise
    with store:
        ctrls = dict(controllers) if controllers is not None else None
        try:
            if ctrls is None:
                ctrls = design_controllers(cfg, spec.controllers)
        finally:
            if probe is not None:
                probe.close()
        def cluster_up(cl: Cluster) -> None:
            if on_dashboard is not None and cl.dashboard_link:
                on_dashboard(cl.dashboard_link)

        run = run_points(spec, cfg, store, factory, ctrls, batch_points=batch_points, on_progress=on_progress, on_cluster=cluster_up)
        table = store.compact()
        pts = table.to_pandas()
        lin = linear_predictions(cfg, spec, ctrls)
        kept = keep_worst(spec, cfg, ctrls, pts, arch, keep_samples)
        rep = build_report(spec, pts, lin, store.report_dir, criterion_text(spec))
        return SweepResult(name=spec.name, directory=store.root, points=len(pts),
                           complete=int((pts["status"] == RunStatus.COMPLETE).sum()), stable=int(np.sum(pts["stable"])), run=run,
                           boundaries=rep["boundaries"], linear=lin, files=rep["files"], kept=kept)
