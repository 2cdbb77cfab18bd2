"""Resuming: what the archive already holds, and plan claims between processes.

A resuming run of many plans (the campaign) claims each plan before it runs it
(:mod:`twomass.archive.claims`), so that campaigns started on one archive at
the same time split the plans and every plan gets one complete run.
"""

from __future__ import annotations

from collections.abc import Callable

from ..archive import Archive
from ..archive.claims import PlanClaims
from ..config import Config
from ..experiments.plan import ExperimentPlan
from ..status import RunStatus
from .execute import RunResult, RunSummary, summary_of

__all__ = ["claimed", "completed_keys", "summary_from_archive"]


def completed_keys(archive: Archive, cfg: Config, driver_name: str) -> dict[str, str]:
    """``plan_key -> run_id`` of the complete runs made with this configuration and driver."""
    df = archive.runs(status=RunStatus.COMPLETE, driver=driver_name)
    df = df[df["config_digest"] == cfg.digest()]
    return dict(zip(df["plan_key"], df["run_id"], strict=False))


def summary_from_archive(archive: Archive, plan: ExperimentPlan, run_id: str) -> RunSummary:
    """The summary of ``plan``'s complete run ``run_id``, read back from the archive (``skipped``: not run now)."""
    s = archive.samples(run_id, columns=["t_s", "r_m", "y_m", "u_V"])
    return summary_of(plan, run_id, s["t_s"].to_numpy(), s["r_m"].to_numpy(), s["y_m"].to_numpy(), s["u_V"].to_numpy(),
                      RunStatus.COMPLETE, skipped=True)


def claimed(plan: ExperimentPlan, archive: Archive, cfg: Config, claims: PlanClaims | None, wait: bool,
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
        return summary_from_archive(archive, plan, run_id) if run_id else run()
