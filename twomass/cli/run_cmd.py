"""``twomass run`` and ``twomass campaign``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from .common import (
    ALLOW_UNSTABLE_OPT,
    ARCHIVE_OPT,
    DRIVER_OPT,
    LIVE_OPT,
    LIVE_WAIT_OPT,
    REALTIME_OPT,
    TARGET_OPT,
    Command,
    complete_controller,
    complete_protocol,
    config,
    emit_json,
    err_console,
    fmt,
    progress,
    result_line,
    say,
    split_list,
)

if TYPE_CHECKING:  # the engine imports the control toolbox: only when a command runs
    from collections.abc import Sequence

    from ..archive import Archive
    from ..config import Config
    from ..engine import RunContext, RunResult
    from ..experiments import ExperimentPlan



def _line(r: RunResult) -> str:
    """The one result line of a finished (or failed) run."""
    from ..engine import RunFailure

    if isinstance(r, RunFailure):
        return f"{r.plan_key}: {r.status}: {r.error}"
    tag = " (already archived)" if r.skipped else ""
    return (f"{r.run_id}  {r.protocol:<11} {r.controller:<4} τ={r.delay_factor:g}τn rep {r.repetition} seed {r.seed}: "
            f"e_RMS {fmt(r.e_rms_mm)} mm  |e_max| {fmt(r.e_max_mm)} mm  |u_max| {fmt(r.u_max_V)} V  {r.status}{tag}")


def _row(r: RunResult) -> dict[str, Any]:
    """A run's entry in the ``--json`` document."""
    from ..engine import RunFailure

    if isinstance(r, RunFailure):
        return r.to_dict()
    d = r.to_dict()
    return {k: d[k] for k in ("run_id", "protocol", "controller", "delay_factor", "tau_s", "repetition", "seed",
                              "e_rms_mm", "e_max_mm", "u_max_V", "status")} | ({"skipped": True} if r.skipped else {})


def _execute(cfg: Config, plans: Sequence[ExperimentPlan], docs: dict[str, bytes], ctx: RunContext, resume: bool, as_json: bool,
             title: str) -> list[RunResult]:
    """Run the plans with a progress bar (stderr) and one result line per finished run (stdout)."""
    from ..campaign import execute_plans
    from ..engine import PlanOrder
    from ..experiments.planset import PlanSet

    with progress(not as_json, unit="runs") as bar:
        task = bar.add_task(title, total=len(plans))
        lines = PlanOrder(PlanSet.of(plans).keys(), lambda r: None if as_json else result_line(bar, _line(r)))

        def done(r: RunResult) -> None:  # as each run ends (in parallel: in the order they end)
            bar.advance(task)
            lines.add(r)  # printed in the plans' order, each once it and all before it have ended

        results = execute_plans(cfg, plans, docs, ctx, resume=resume, on_result=done)  # in the plans' order
        lines.flush()
        return results


def _exit_if_failed(results: list[RunResult], as_json: bool) -> None:
    """Exit 1, with one line on stderr, if any run did not complete."""
    from ..engine import RunFailure

    failed = [r for r in results if isinstance(r, RunFailure)]
    if failed:
        # one plain line (a rich console would wrap it)
        print(f"error: {len(failed)} of {len(results)} runs did not complete: {failed[0].error}", file=sys.stderr)
        raise typer.Exit(1)


def _announce(line: str) -> None:
    """The live view's address, once, on stderr."""
    say(line, err=True)


def _archive(path: Path | None) -> Archive:
    """The archive at ``path`` (default ``$TWOMASS_ARCHIVE`` or ``./twomass-archive``), created if missing."""
    from ..archive import open_archive

    return open_archive(path, create=True)


def register(app: typer.Typer) -> None:
    """Add ``run`` and ``campaign`` to ``app``."""

    @app.command("run", cls=Command)
    def run(
        protocol: str = typer.Argument(..., metavar="PROTOCOL", help="tracking or disturbance.", autocompletion=complete_protocol),
        controller: list[str] = typer.Option(["all"], "--controller", metavar="NAME", help="fo, hinf or all (repeatable or comma-separated).",
                                             autocompletion=complete_controller),
        delay: list[str] | None = typer.Option(None, "--delay", metavar="FACTOR",
                                               help="Delay factors tau/tau_n (repeatable or comma-separated); default from the config."),
        reps: int | None = typer.Option(None, "--reps", metavar="N", help="Repetitions per delay; default from the config (3)."),
        driver: str = DRIVER_OPT,
        target: str | None = TARGET_OPT,
        seed: int | None = typer.Option(None, "--seed", metavar="SEED", help="Base seed; repetition i uses seed + i."),
        amplitude: float | None = typer.Option(None, "--amplitude", metavar="VOLTS", help="Disturbance peak [V] (disturbance protocol)."),
        archive: Path | None = ARCHIVE_OPT,
        workers: int | None = typer.Option(None, "--workers", metavar="N",
                                           help="Parallel processes (driver sim; default one per core); at most one per plan and per core."),
        live: str | None = LIVE_OPT,
        live_wait: float | None = LIVE_WAIT_OPT,
        realtime: bool = REALTIME_OPT,
        allow_unstable: bool = ALLOW_UNSTABLE_OPT,
        as_json: bool = typer.Option(False, "--json", help="Print the runs as JSON."),
    ) -> None:
        """Run one protocol's plans, archive every run, print one line per run (stdout; progress on stderr)."""
        from ..names import check_controller, check_protocol

        check_protocol(protocol)  # the names first, before anything heavy is imported: a typo is refused at once
        for name in split_list(controller, "--controller"):
            check_controller(name, also=("all",))
        from ..campaign import prepare_protocol
        from ..drivers import DriverSpec
        from ..engine import RunContext
        from ..errors import InputError
        from ..live import live_observers
        from ..parse import parse_float
        from ..processes import usable_cores

        cfg = config()
        factors = [parse_float(x, "--delay") for x in split_list(delay, "--delay")] if delay else None
        workers = usable_cores() if workers is None else workers  # the live view and the rig run one at a time anyway
        if workers < 1:
            raise InputError("--workers must be >= 1")
        spec = DriverSpec(driver, target, realtime)
        with live_observers(live, _announce, live_wait, err_console().is_terminal) as observers:  # a bad or busy address ends here, before any work
            plans, docs = prepare_protocol(cfg, protocol, split_list(controller, "--controller"), delay_factors=factors, repetitions=reps,
                                           seed=seed, amplitude_V=amplitude, driver=spec, allow_unstable=allow_unstable)
            spec.preflight(cfg)  # an unreachable target ends here, before the archive is created
            ctx = RunContext(_archive(archive), spec, workers, observers, allow_unstable)
            results = _execute(cfg, plans, docs, ctx, False, as_json, f"{protocol} runs")
        if as_json:
            emit_json({"runs": [_row(r) for r in results]})
        _exit_if_failed(results, as_json)

    @app.command("campaign", cls=Command)
    def campaign(
        archive: Path | None = ARCHIVE_OPT,
        out: Path | None = typer.Option(None, "--out", metavar="DIR", help="Report directory (default <archive>/report)."),
        driver: str = DRIVER_OPT,
        target: str | None = TARGET_OPT,
        workers: int | None = typer.Option(None, "--workers", metavar="N",
                                           help="Parallel processes (driver sim; default one per core); at most one per plan and per core."),
        live: str | None = LIVE_OPT,
        live_wait: float | None = LIVE_WAIT_OPT,
        realtime: bool = REALTIME_OPT,
        allow_unstable: bool = ALLOW_UNSTABLE_OPT,
        as_json: bool = typer.Option(False, "--json", help="Print runs and report as JSON."),
    ) -> None:
        """The whole paper: both controllers, both protocols, three delays, three repetitions; then evaluate and report.

        Runs already complete in the archive are not repeated (a killed campaign resumes)."""
        from contextlib import nullcontext

        from ..campaign import prepare_campaign
        from ..drivers import DriverSpec
        from ..engine import RunContext
        from ..errors import InputError
        from ..live import check_live_wait, live_observers, parse_live_address
        from ..processes import usable_cores
        from ..report.designfigs import drawing_ahead

        cfg = config()
        workers = usable_cores() if workers is None else workers  # the live view and the rig run one at a time anyway
        if workers < 1:
            raise InputError("--workers must be >= 1")
        spec = DriverSpec(driver, target, realtime)
        if live is not None:
            parse_live_address(live)  # a bad address ends here, before the archive is created
        check_live_wait(live, live_wait)
        if out is not None:
            from ..archive import resolve_path
            from ..archive.layout import REPORT, Layout
            from ..outputs import check_out_dir

            Layout(resolve_path(archive)).check_output_path(out, allow={REPORT})  # never into runs/, samples/, index/, sweeps/
            check_out_dir(out, "--out", allow={REPORT})
        # on the simulated rig, the report's design figures are drawn while the campaign prepares and runs (on hardware,
        # or paced, nothing may compete with the real-time link)
        with drawing_ahead(cfg, background=True) if spec.name == "sim" and not realtime else nullcontext():
            plans, docs = prepare_campaign(cfg, driver=spec, allow_unstable=allow_unstable)  # a refused plan ends here, before the archive is created
            spec.preflight(cfg)  # and an unreachable target
            arch = _archive(archive)
            with live_observers(live, _announce, live_wait, err_console().is_terminal) as observers:
                ctx = RunContext(arch, spec, workers, observers, allow_unstable)
                results = _execute(cfg, plans, docs, ctx, True, as_json, "campaign runs")
            report = _report_after_campaign(cfg, arch, out, as_json)
        if as_json:
            emit_json({"runs": [_row(r) for r in results], "report": report})
        _exit_if_failed(results, as_json)


def _report_after_campaign(cfg: Config, arch: Archive, out: Path | None, as_json: bool) -> dict[str, Any]:
    """Evaluate and report after a campaign; prints the report unless ``as_json``; returns its document."""
    from ..report.build import build_report
    from .report_cmd import print_report

    rep = build_report(cfg, arch, out)
    if not as_json:
        print_report(rep)
    return rep.to_dict()
