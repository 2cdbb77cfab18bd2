"""Running the paper's experiments: single protocol requests and the whole campaign.

Orchestration only: designs the controllers, builds the plans
(:mod:`twomass.experiments`), runs them through :mod:`twomass.engine` into the
archive, and for the campaign evaluates and reports.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

from .config import Config
from .design import CONTROLLERS, build_controller, check_controller, design_verdict, warn_if_violating
from .design.export import controller_documents
from .drivers import DriverSpec
from .engine import RunContext, RunResult, check_loops, run_plans
from .experiments import ExperimentPlan, PlanSet, campaign_plans
from .experiments.protocols import check_repetitions, check_request
from .names import check_protocol

__all__ = [
    "controller_documents",
    "execute_plans",
    "expand_controllers",
    "prepare_campaign",
    "prepare_protocol",
    "run_campaign",
    "run_protocol",
]


def expand_controllers(names: Iterable[str]) -> list[str]:
    out: list[str] = []
    for n in names:
        chosen = CONTROLLERS if check_controller(n, also=("all",)) == "all" else (n,)
        out.extend(c for c in chosen if c not in out)
    return out


def _designs(cfg: Config, names: Iterable[str]) -> dict:
    """The controllers by name, each checked against the specification (a violation warns, once)."""
    ctrls = {n: build_controller(cfg, n) for n in names}
    for ctrl in ctrls.values():
        warn_if_violating(ctrl, design_verdict(cfg, ctrl))
    return ctrls


def prepare_protocol(cfg: Config, protocol: str, controllers: Sequence[str], *, delay_factors: Sequence[float] | None = None,
                     repetitions: int | None = None, seed: int | None = None, amplitude_V: float | None = None,
                     driver: DriverSpec | None = None, allow_unstable: bool = False) -> tuple[PlanSet, dict[str, bytes]]:
    """Validate a ``twomass run`` request and build its plans (nothing runs yet, nothing is written).

    A plan whose loop the model predicts unstable is refused for a hardware ``driver`` unless
    ``allow_unstable`` (:func:`~twomass.engine.check_loops`)."""
    check_protocol(protocol)
    names = expand_controllers(controllers)
    if repetitions is not None:
        check_repetitions(repetitions, "--reps")
    check_request(cfg, [protocol], delay_factors, repetitions, seed)  # before the designs, which take seconds
    ctrls = _designs(cfg, names)
    plans = campaign_plans(cfg, ctrls, [protocol], delay_factors, repetitions, seed, amplitude_V)
    check_loops(plans.headers(), driver or DriverSpec(), allow_unstable)
    return plans, controller_documents(cfg, ctrls)


def prepare_campaign(cfg: Config, *, driver: DriverSpec | None = None, allow_unstable: bool = False) -> tuple[PlanSet, dict[str, bytes]]:
    """The campaign's plans: both controllers x both protocols x the delays x the repetitions (checked as
    :func:`prepare_protocol` checks them)."""
    ctrls = _designs(cfg, CONTROLLERS)
    plans = campaign_plans(cfg, ctrls)
    check_loops(plans.headers(), driver or DriverSpec(), allow_unstable)
    return plans, controller_documents(cfg, ctrls)


def execute_plans(cfg: Config, plans: Sequence[ExperimentPlan], docs: dict[str, bytes], ctx: RunContext, *, resume: bool = False,
                  on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Run prepared plans as ``ctx`` says (:func:`~twomass.engine.run_plans`)."""
    return run_plans(plans, cfg, ctx, resume=resume, controller_docs=docs, on_result=on_result)


def run_protocol(cfg: Config, protocol: str, controllers: Sequence[str], ctx: RunContext, *,
                 delay_factors: Sequence[float] | None = None, repetitions: int | None = None, seed: int | None = None,
                 amplitude_V: float | None = None, on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """``twomass run``: one protocol, the given controllers, delays and repetitions; every run archived."""
    plans, docs = prepare_protocol(cfg, protocol, controllers, delay_factors=delay_factors, repetitions=repetitions, seed=seed,
                                   amplitude_V=amplitude_V, driver=ctx.driver, allow_unstable=ctx.allow_unstable)
    return execute_plans(cfg, plans, docs, ctx, on_result=on_result)


def run_campaign(cfg: Config, ctx: RunContext, *, on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """The whole paper.  Runs already complete in the archive (same plan, configuration and
    driver) are not repeated, so a killed campaign resumes where it stopped; they are also
    what :func:`~twomass.report.build.build_report`'s ``--run-missing`` fills in."""
    plans, docs = prepare_campaign(cfg, driver=ctx.driver, allow_unstable=ctx.allow_unstable)
    return execute_plans(cfg, plans, docs, ctx, resume=True, on_result=on_result)
