"""Running the paper's experiments: single protocol requests and the whole campaign.

Orchestration only: designs the controllers, builds the plans
(:mod:`twomass.experiments`), runs them through :mod:`twomass.engine` into the
archive, and for the campaign evaluates and reports.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from .archive import Archive, open_archive
from .config import Config
from .design import CONTROLLERS, build_controller, check_controller, design_verdict, warn_if_violating
from .design.export import controller_documents
from .drivers import preflight
from .engine import RunResult, check_loops, run_plans
from .errors import InputError
from .experiments import PROTOCOLS, campaign_plans
from .experiments.protocols import check_repetitions, check_request
from .record import RunObserver

__all__ = [
    "controller_documents",
    "execute_plans",
    "expand_controllers",
    "fill_missing",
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


def prepare_protocol(cfg: Config, protocol: str, controllers: Sequence[str], delay_factors: Sequence[float] | None = None,
                     repetitions: int | None = None, seed: int | None = None,
                     amplitude_V: float | None = None, driver: str = "sim",
                     allow_unstable: bool = False) -> tuple[list, dict[str, bytes]]:
    """Validate a ``twomass run`` request and build its plans (nothing runs yet, nothing is written).

    A plan whose loop the model predicts unstable is refused for ``driver`` ``rig`` unless
    ``allow_unstable`` (:func:`~twomass.engine.check_loops`)."""
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol '{protocol}' (choose from {', '.join(PROTOCOLS)})")
    names = expand_controllers(controllers)
    if repetitions is not None:
        check_repetitions(repetitions, "--reps")
    check_request(cfg, [protocol], delay_factors, repetitions, seed)  # before the designs, which take seconds
    ctrls = _designs(cfg, names)
    plans = campaign_plans(cfg, ctrls, [protocol], delay_factors, repetitions, seed, amplitude_V)
    check_loops(plans, driver, allow_unstable)
    return plans, controller_documents(cfg, ctrls)


def prepare_campaign(cfg: Config, driver: str = "sim", allow_unstable: bool = False) -> tuple[list, dict[str, bytes]]:
    """The campaign's plans: both controllers x both protocols x the delays x the repetitions (checked as
    :func:`prepare_protocol` checks them)."""
    ctrls = _designs(cfg, CONTROLLERS)
    plans = campaign_plans(cfg, ctrls)
    check_loops(plans, driver, allow_unstable)
    return plans, controller_documents(cfg, ctrls)


def execute_plans(cfg: Config, plans: list, docs: dict[str, bytes], archive: Archive | str | Path | None = None,
                  driver: str = "sim", target: str | None = None, workers: int = 1, resume: bool = False,
                  on_result: Callable[[RunResult], None] | None = None, observers: Sequence[RunObserver] = (),
                  realtime: bool = False, allow_unstable: bool = False) -> list[RunResult]:
    """Run prepared plans into the archive (created if missing).

    ``observers`` watch every run (the live view; the runs then go one after the
    other); ``realtime`` paces driver ``sim`` at ``Ts`` (the rig always runs in real time).
    A plan whose loop the model predicts unstable is refused on the rig unless ``allow_unstable``
    (:func:`~twomass.engine.check_loops`).
    """
    check_loops(plans, driver, allow_unstable)  # before the target is reached or anything is archived
    preflight(driver, cfg, target)  # an unreachable target ends here, before anything is archived
    arch = archive if isinstance(archive, Archive) else open_archive(archive, create=True)
    opts: dict = {"target": target} if driver == "rig" else ({"realtime": True} if realtime else {})
    return run_plans(plans, cfg, arch, driver, opts, workers=workers if driver == "sim" else 1, resume=resume,
                     controller_docs=docs, on_result=on_result, observers=observers, allow_unstable=allow_unstable)


def run_protocol(cfg: Config, protocol: str, controllers: Sequence[str], delay_factors: Sequence[float] | None = None,
                 repetitions: int | None = None, seed: int | None = None, amplitude_V: float | None = None,
                 archive: Archive | str | Path | None = None, driver: str = "sim", target: str | None = None,
                 workers: int = 1, on_result: Callable[[RunResult], None] | None = None,
                 observers: Sequence[RunObserver] = (), realtime: bool = False, allow_unstable: bool = False) -> list[RunResult]:
    """``twomass run``: one protocol, the given controllers, delays and repetitions; every run archived.

    ``observers``, ``realtime`` and ``allow_unstable``: see :func:`execute_plans`."""
    plans, docs = prepare_protocol(cfg, protocol, controllers, delay_factors, repetitions, seed, amplitude_V, driver, allow_unstable)
    return execute_plans(cfg, plans, docs, archive, driver, target, workers, resume=False, on_result=on_result,
                         observers=observers, realtime=realtime, allow_unstable=allow_unstable)


def run_campaign(cfg: Config, archive: Archive | str | Path | None = None, driver: str = "sim", target: str | None = None,
                 workers: int = 2, on_result: Callable[[RunResult], None] | None = None,
                 observers: Sequence[RunObserver] = (), realtime: bool = False, allow_unstable: bool = False) -> list[RunResult]:
    """The whole paper.  Runs already complete in the archive (same plan, configuration and
    driver) are not repeated, so a killed campaign resumes where it stopped.

    ``observers``, ``realtime`` and ``allow_unstable``: see :func:`execute_plans`."""
    plans, docs = prepare_campaign(cfg, driver, allow_unstable)
    return execute_plans(cfg, plans, docs, archive, driver, target, workers, resume=True, on_result=on_result,
                         observers=observers, realtime=realtime, allow_unstable=allow_unstable)


def fill_missing(cfg: Config, archive: Archive, driver: str = "sim", target: str | None = None, workers: int = 2,
                 on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Run the campaign plans whose runs the archive lacks (same configuration and driver)."""
    return run_campaign(cfg, archive, driver, target, workers, on_result)
