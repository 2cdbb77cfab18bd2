"""``twomass sweep``: a robustness sweep on Dask (embedded cluster or ``--scheduler``), and its benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from .common import ARCHIVE_OPT, Command, config, emit_json, err_console, fmt, progress, say


def _print(res: dict[str, Any]) -> None:
    """The sweep's result as plain lines on stdout."""
    say(f"sweep {res['sweep']}: {res['points']} points ({res['ran']} run now, {res['skipped']} already stored), "
              f"{res['complete']} complete, {res['stable']} stable")
    for proto, per in res["boundaries"].items():
        for ctrl, b in per.items():
            lin = res["linear_boundary"].get(ctrl)
            tw = res["linear_boundary_twin"].get(ctrl, {}).get(proto)
            cens = {"above": " (every grid point stable)", "below": " (already the smallest factor fails)"}.get(b["censored"] or "", "")
            say(f"  {proto:<11} {ctrl:<4} boundary {fmt(b['boundary'])}{cens}   linear: design model {fmt(lin)}, "
                f"twin at set point {fmt(tw)}")
    for k in res["kept"]:
        say(f"  kept {k['key']} as run {k['run_id']} ({k['status']}, e_RMS {fmt(k['e_rms_mm_run'])} mm)")
    say(f"  results and report in {res['directory']}")


def _bench(points: int, as_json: bool) -> None:
    """Run the sweep benchmark; its numbers on stdout, its progress on stderr."""
    from ..bench.sweep import LABELS, sweep_bench

    def note(message: str) -> None:
        say(f"bench: {message} ...", err=True)

    res = sweep_bench(config(), points=points, progress=None if as_json else note)
    if as_json:
        emit_json(res)
        return
    for key, label, unit in LABELS:
        v = res.get(key)
        if v is not None:
            say(f"{label:<62} {v:>12.4g} {unit}")


def register(app: typer.Typer) -> None:
    """Add ``sweep`` to ``app``."""

    @app.command("sweep", cls=Command)
    def sweep(
        spec: Path | None = typer.Argument(None, metavar="SPEC", help="The sweep spec (TOML), see README."),
        scheduler: str | None = typer.Option(None, "--scheduler", metavar="tcp://HOST:PORT",
                                             help="A Dask scheduler (default: an embedded cluster)."),
        workers: int | None = typer.Option(None, "--workers", metavar="N", help="Worker processes of the embedded cluster (default: one per core)."),
        archive: Path | None = ARCHIVE_OPT,
        keep_samples: int = typer.Option(0, "--keep-samples", metavar="N", help="Archive the N worst runs per protocol and controller as ordinary runs."),
        batch_points: int | None = typer.Option(None, "--batch-points", metavar="N",
                                                help="Points per Dask task (default: about four tasks per worker, 16..512)."),
        bench: bool = typer.Option(False, "--bench", help="Instead: the sweep benchmark (a 10 000-run tracking sweep, 1 vs 2 workers, memory, storage)."),
        bench_points: int = typer.Option(10000, "--bench-points", metavar="N", help="With --bench: points of the large sweep."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    ) -> None:
        """Run a robustness sweep: the nominal controllers over a delay grid and Monte Carlo draws of the twin's truth.

        Results go to <archive>/sweeps/<name>/ (points.parquet, the spec, the versions, the report).  Run again with
        the same spec, a killed sweep runs only its missing points."""
        from ..errors import InputError

        if bench:
            if spec is not None:
                raise InputError("--bench runs its own sweeps; give no SPEC")
            if bench_points < 100:
                raise InputError(f"--bench-points must be >= 100, got {bench_points}")
            _bench(bench_points, as_json)
            return
        if spec is None:
            raise InputError("missing SPEC (the sweep spec file)")
        from ..sweep import load_spec
        from ..sweep.run import run_sweep

        sp = load_spec(spec)
        cfg = config()
        interactive = not as_json and err_console().is_terminal  # on a pipe: no bar, no dashboard (bokeh takes a second)
        with progress(not as_json, unit="runs") as bar:
            task = bar.add_task(f"sweep {sp.name}", total=sp.n_points)

            def on_progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            def on_dashboard(url: str) -> None:
                bar.console.print(f"sweep: Dask dashboard at {url}", markup=False, highlight=False)

            result = run_sweep(sp, cfg, archive=archive, scheduler=scheduler, workers=workers, keep_samples=keep_samples,
                               batch_points=batch_points, on_progress=on_progress, dashboard=interactive,
                               on_dashboard=on_dashboard if not as_json else None)
        res = result.to_dict()
        if as_json:
            emit_json({k: res[k] for k in ("sweep", "points", "complete", "boundary", "linear_boundary", "files")}
                      | {k: res[k] for k in ("stable", "ran", "skipped", "linear_boundary_twin", "boundaries", "directory",
                                             "kept", "tasks", "workers", "exec_s", "overhead_fraction")})
            return
        _print(res)
