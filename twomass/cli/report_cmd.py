"""``twomass evaluate`` and ``twomass report``."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .common import config, console, emit_json


def print_report(rep) -> None:
    from ..report.render import to_rich

    con = console()
    con.print(to_rich(rep.cells, compare_paper=getattr(rep, "_compare_paper", False)))
    con.print(f"runs from driver source '{rep.source}', configuration {rep.config_digest}; "
              f"{len(rep.evaluation.evaluated)} run(s) evaluated now")
    if rep.missing:
        con.print(f"{len(rep.missing)} cell group(s) missing; these commands would fill them:")
        for c in rep.commands:
            con.print(f"  {c}")
    for n in rep.notes:
        con.print(f"note: {n}")
    for p in rep.problems:
        con.print(f"skipped damaged run {p['run_id']}: {p['problem']}")
    con.print(f"report written to {rep.out_dir} ({len(rep.files)} files; open {Path(rep.out_dir) / 'index.html'})")


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    def evaluate(
        run_ids: Optional[List[str]] = typer.Argument(None, help="Runs to evaluate (default with --all: every complete run)."),
        all_: bool = typer.Option(False, "--all", help="Evaluate every complete run that is missing or stale."),
        force: bool = typer.Option(False, "--force", help="Recompute even up-to-date metrics."),
        archive: Optional[Path] = typer.Option(None, "--archive", help="Archive directory (default $TWOMASS_ARCHIVE or ./twomass-archive)."),
        as_json: bool = typer.Option(False, "--json"),
    ) -> None:
        """Compute e_RMS, |e_max| and |u_max| of archived runs into the archive's metrics table (idempotent)."""
        from ..archive import open as open_archive
        from ..errors import InputError
        from ..evaluate.evaluation import evaluate_archive

        if not run_ids and not all_:
            raise InputError("name run ids or pass --all")
        ev = evaluate_archive(open_archive(archive), None if all_ and not run_ids else run_ids, force=force)
        if as_json:
            emit_json(ev.to_dict())
            return
        con = console()
        con.print(f"evaluated {len(ev.evaluated)}, up to date {len(ev.up_to_date)}, skipped {len(ev.skipped)}")
        for r in ev.rows.itertuples(index=False):
            con.print(f"  {r.run_id}: e_RMS {r.e_rms_mm:.4f} mm  |e_max| {r.e_max_mm:.4f} mm  |u_max| {r.u_max_V:.4f} V")
        for p in ev.skipped:
            con.print(f"  skipped {p['run_id']}: {p['problem']}")

    @app.command("report")
    def report(
        archive: Optional[Path] = typer.Option(None, "--archive", help="Archive directory (default $TWOMASS_ARCHIVE or ./twomass-archive)."),
        out: Optional[Path] = typer.Option(None, "--out", help="Report directory (default <archive>/report)."),
        compare_paper: bool = typer.Option(False, "--compare-paper", help="Put the paper's measured values beside each cell."),
        driver: str = typer.Option("auto", "--driver", help="Runs of: auto (measured if any, else sim), sim, rig, import, measured, any."),
        any_config: bool = typer.Option(False, "--any-config", help="Include runs made with other configurations."),
        run_missing: bool = typer.Option(False, "--run-missing", help="Run the experiments of missing cells first (driver sim)."),
        as_json: bool = typer.Option(False, "--json"),
    ) -> None:
        """Evaluate what is missing; write the comparison table (terminal, Markdown, LaTeX, CSV, JSON), the figures and index pages."""
        from ..archive import open as open_archive
        from ..campaign import fill_missing
        from ..report.build import build_report

        from ..outputs import ensure_out_dir

        cfg = config()
        arch = open_archive(archive, create=run_missing)
        if out is not None:
            arch.check_output_path(out)  # never into runs/, samples/ or index/
            ensure_out_dir(out, "--out")
        if run_missing:
            fill_missing(cfg, arch, driver="sim")
        rep = build_report(cfg, arch, out, compare_paper=compare_paper, driver=driver, any_config=any_config)
        rep._compare_paper = compare_paper
        if as_json:
            emit_json(rep.to_dict())
        else:
            print_report(rep)
