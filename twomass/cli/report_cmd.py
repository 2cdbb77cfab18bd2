"""``twomass evaluate`` and ``twomass report``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .common import ARCHIVE_HELP, Command, complete_run_id, config, console, emit_json, say

if TYPE_CHECKING:
    from ..report.build import Report



def print_report(rep: Report) -> None:
    """The comparison table (rich) and what the report did, on stdout."""
    from ..report.render import to_rich

    compare = None if rep.compare_archive is None else str(rep.compare_archive)
    console().print(to_rich(rep.cells, compare_paper=rep.compare_paper, compare=compare))
    say(f"runs from driver source '{rep.source}', configuration {rep.config_digest}; "
              f"{len(rep.evaluation.evaluated)} run(s) evaluated now")
    if compare is not None:
        n = len(rep.compare_evaluation.evaluated) if rep.compare_evaluation is not None else 0
        say(f"compared with {compare}: runs from driver source '{rep.compare_source}', {n} run(s) evaluated there now")
    if rep.missing:
        say(f"{len(rep.missing)} cell group(s) missing; these commands would fill them:")
        for c in rep.commands:
            say(f"  {c}")
    for note in rep.notes:
        say(f"note: {note}")
    for p in rep.problems:
        say(f"skipped damaged run {p['run_id']}: {p['problem']}")
    for p in rep.compare_problems:
        say(f"skipped damaged run {p['run_id']} of the compare archive: {p['problem']}")
    say(f"report written to {rep.out_dir} ({len(rep.files)} files; open {Path(rep.out_dir) / 'index.html'})")


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` and ``report`` to ``app``."""

    @app.command("evaluate", cls=Command)
    def evaluate(
        run_ids: Annotated[list[str] | None, typer.Argument(metavar="RUN_ID...", help="Runs to evaluate (default with --all: every complete run).",
                                                                autocompletion=complete_run_id)] = None,
        all_: Annotated[bool, typer.Option("--all", help="Evaluate every complete run that is missing or stale.")] = False,
        force: Annotated[bool, typer.Option("--force", help="Recompute even up-to-date metrics.")] = False,
        archive: Annotated[Path | None, typer.Option("--archive", metavar="DIR", help=ARCHIVE_HELP)] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    ) -> None:
        """Compute e_RMS, |e_max| and |u_max| of archived runs into the archive's metrics table (idempotent)."""
        from ..archive import open_archive
        from ..errors import InputError
        from ..evaluate.evaluation import evaluate_archive

        if not run_ids and not all_:
            raise InputError("name run ids or pass --all")
        ev = evaluate_archive(open_archive(archive), None if all_ and not run_ids else run_ids, force=force)
        if as_json:
            emit_json(ev.to_dict())
            return
        say(f"evaluated {len(ev.evaluated)}, up to date {len(ev.up_to_date)}, skipped {len(ev.skipped)}")
        for r in ev.rows.itertuples(index=False):
            say(f"  {r.run_id}: e_RMS {r.e_rms_mm:.4f} mm  |e_max| {r.e_max_mm:.4f} mm  |u_max| {r.u_max_V:.4f} V")
        for p in ev.skipped:
            say(f"  skipped {p['run_id']}: {p['problem']}")

    @app.command("report", cls=Command)
    def report(
        archive: Annotated[Path | None, typer.Option("--archive", metavar="DIR", help=ARCHIVE_HELP)] = None,
        out: Annotated[Path | None, typer.Option("--out", metavar="DIR", help="Report directory (default <archive>/report).")] = None,
        compare_paper: Annotated[bool, typer.Option("--compare-paper", help="Put the paper's measured values beside each cell.")] = False,
        compare_archive: Annotated[Path | None, typer.Option(
            "--compare-archive", metavar="DIR",
            help="Put another archive's value of each cell beside it, with rel_diff = (this - other) / other, "
                 "and overlay its runs ('P.') in the time responses (its driver: auto; nothing is written into it).")] = None,
        driver: Annotated[str, typer.Option("--driver", metavar="SOURCE",
                                            help="Runs of: auto (measured if any, else sim), sim, rig, import, measured, any.")] = "auto",
        any_config: Annotated[bool, typer.Option("--any-config", help="Include runs made with other configurations.")] = False,
        run_missing: Annotated[bool, typer.Option("--run-missing", help="Run the experiments of missing cells first (driver sim).")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    ) -> None:
        """Evaluate what is missing; write the comparison table (terminal, Markdown, LaTeX, CSV, JSON), the figures and index pages.

        --compare-archive DIR puts a second archive's cells beside these (same --config and --any-config, its driver
        chosen by auto) with rel_diff = (this - other) / other, in every format, and overlays its runs in the figures.

        A figure is drawn again only when what it shows changed since the last report into the same directory (its runs,
        the configuration, the drawing code; recorded in .figures.json there).
        """
        from ..report.designfigs import drawing_ahead

        cfg = config()
        # first thing: the design figures are drawn while the rest is imported and evaluated (with --run-missing, on
        # the core the runs leave idle)
        with drawing_ahead(cfg, background=run_missing):
            from ..archive import open_archive, resolve_path
            from ..archive.layout import REPORT, Layout
            from ..outputs import check_out_dir
            from ..report.build import build_report, check_driver_choice, open_compare_archive

            check_driver_choice(driver)  # every option is checked before anything is written
            layout = Layout(resolve_path(archive))
            if out is not None:
                layout.check_output_path(out, allow={REPORT})  # never into runs/, samples/, index/, sweeps/
                check_out_dir(out, "--out", allow={REPORT})
            other = open_compare_archive(layout, compare_archive, out) if compare_archive is not None else None
            arch = open_archive(archive, create=run_missing)
            if run_missing:
                from ..campaign import run_campaign  # the campaign designs controllers: only load it to run
                from ..engine import RunContext

                run_campaign(cfg, RunContext(arch, workers=2))  # what the archive lacks of the campaign, on the twin
            rep = build_report(cfg, arch, out, compare_paper=compare_paper, driver=driver, any_config=any_config,
                               compare_archive=other)
        if as_json:
            emit_json(rep.to_dict())
        else:
            print_report(rep)
