"""Running the paper's experiments: single protocol requests and the whole campaign.

Orchestration only: designs the controllers, builds the plans
(:mod:`twomass.experiments`), runs them through :mod:`twomass.engine` into the
archive, and for the campaign evaluates and reports.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from .archive import Archive, resolve_path
from .archive import open as open_archive
from .config import Config
from .design import CONTROLLERS, build_controller, check_controller
from .design.export import controller_documents
from .drivers import preflight
from .engine import RunResult, run_plans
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


def prepare_protocol(cfg: Config, protocol: str, controllers: Sequence[str], delay_factors: Sequence[float] | None = None,
                     repetitions: int | None = None, seed: int | None = None,
                     amplitude_V: float | None = None) -> tuple[list, dict[str, bytes]]:
    """Validate a ``twomass run`` request and build its plans (nothing runs yet)."""
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol '{protocol}' (choose from {', '.join(PROTOCOLS)})")
    names = expand_controllers(controllers)
    if repetitions is not None:
        check_repetitions(repetitions, "--reps")
    check_request(cfg, [protocol], delay_factors, repetitions, seed)  # before the designs, which take seconds
    ctrls = {n: build_controller(cfg, n) for n in names}
    plans = campaign_plans(cfg, ctrls, [protocol], delay_factors, repetitions, seed, amplitude_V)
    return plans, controller_documents(cfg, ctrls)


def prepare_campaign(cfg: Config) -> tuple[list, dict[str, bytes]]:
    """The campaign's plans: both controllers x both protocols x the delays x the repetitions."""
    ctrls = {n: build_controller(cfg, n) for n in CONTROLLERS}
    return campaign_plans(cfg, ctrls), controller_documents(cfg, ctrls)


def execute_plans(cfg: Config, plans: list, docs: dict[str, bytes], archive: Archive | str | Path | None = None,
                  driver: str = "sim", target: str | None = None, workers: int = 1, resume: bool = False,
                  on_result: Callable[[RunResult], None] | None = None, observers: Sequence[RunObserver] = (),
                  realtime: bool = False) -> list[RunResult]:
    """Run prepared plans into the archive (created if missing).

    ``observers`` watch every run (the live view; the runs then go one after the
    other); ``realtime`` paces driver ``sim`` at ``Ts`` (the rig always runs in real time).
    """
    preflight(driver, cfg, target)  # an unreachable target ends here, before anything is archived
    arch = archive if isinstance(archive, Archive) else open_archive(resolve_path(archive), create=True)
    opts: dict = {"target": target} if driver == "rig" else ({"realtime": True} if realtime else {})
    return run_plans(plans, cfg, arch, driver, opts, workers=workers if driver == "sim" else 1, resume=resume,
                     controller_docs=docs, on_result=on_result, observers=observers)


def run_protocol(cfg: Config, protocol: str, controllers: Sequence[str], delay_factors: Sequence[float] | None = None,
                 repetitions: int | None = None, seed: int | None = None, amplitude_V: float | None = None,
                 archive: Archive | str | Path | None = None, driver: str = "sim", target: str | None = None,
                 workers: int = 1, on_result: Callable[[RunResult], None] | None = None,
                 observers: Sequence[RunObserver] = (), realtime: bool = False) -> list[RunResult]:
    """``twomass run``: one protocol, the given controllers, delays and repetitions; every run archived.

    ``observers`` and ``realtime``: see :func:`execute_plans`."""
    plans, docs = prepare_protocol(cfg, protocol, controllers, delay_factors, repetitions, seed, amplitude_V)
    return execute_plans(cfg, plans, docs, archive, driver, target, workers, resume=False, on_result=on_result,
                         observers=observers, realtime=realtime)


def run_campaign(cfg: Config, archive: Archive | str | Path | None = None, driver: str = "sim", target: str | None = None,
                 workers: int = 2, on_result: Callable[[RunResult], None] | None = None,
                 observers: Sequence[RunObserver] = (), realtime: bool = False) -> list[RunResult]:
    """The whole paper.  Runs already complete in the archive (same plan, configuration and
    driver) are not repeated, so a killed campaign resumes where it stopped.

    ``observers`` and ``realtime``: see :func:`execute_plans`."""
    plans, docs = prepare_campaign(cfg)
    return execute_plans(cfg, plans, docs, archive, driver, target, workers, resume=True, on_result=on_result,
                         observers=observers, realtime=realtime)


def fill_missing(cfg: Config, archive: Archive, driver: str = "sim", target: str | None = None, workers: int = 2,
                 on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Run the campaign plans whose runs the archive lacks (same configuration and driver)."""
    return run_campaign(cfg, archive, driver, target, workers, on_result)
