"""``twomass sweep``: a robustness sweep on Dask (embedded cluster or ``--scheduler``), and its benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import config, console, emit_json, err_console, fmt, progress


def _print(res: dict[str, Any]) -> None:
    con = console()
    con.print(f"sweep {res['sweep']}: {res['points']} points ({res['ran']} run now, {res['skipped']} already stored), "
              f"{res['complete']} complete, {res['stable']} stable", highlight=False)
    for proto, per in res["boundaries"].items():
        for ctrl, b in per.items():
            lin = res["linear_boundary"].get(ctrl)
            tw = res["linear_boundary_twin"].get(ctrl, {}).get(proto)
            cens = {"above": " (every grid point stable)", "below": " (already the smallest factor fails)"}.get(b["censored"] or "", "")
            con.print(f"  {proto:<11} {ctrl:<4} boundary {fmt(b['boundary'])}{cens}   linear: design model {fmt(lin)}, "
                      f"twin at set point {fmt(tw)}", highlight=False)
    for k in res["kept"]:
        con.print(f"  kept {k['key']} as run {k['run_id']} ({k['status']}, e_RMS {fmt(k['e_rms_mm_run'])} mm)", highlight=False)
    con.print(f"  results and report in {res['directory']}", highlight=False)


def _bench(points: int, as_json: bool) -> None:
    from ..sweep.bench import LABELS, sweep_bench

    err = err_console()
    res = sweep_bench(config(), points=points, progress=(None if as_json else lambda m: err.print(f"bench: {m} ...")))
    if as_json:
        emit_json(res)
        return
    con = console()
    for key, label, unit in LABELS:
        v = res.get(key)
        if v is not None:
            con.print(f"{label:<62} {v:>12.4g} {unit}", highlight=False)


def register(app: typer.Typer) -> None:
    @app.command("sweep")
    def sweep(
        spec: Annotated[Path | None, typer.Argument(help="The sweep spec (TOML), see README.")] = None,
        scheduler: Annotated[str | None, typer.Option("--scheduler", help="tcp://HOST:PORT of a Dask scheduler (default: an embedded cluster).")] = None,
        workers: Annotated[int | None, typer.Option("--workers", help="Worker processes of the embedded cluster (default: one per core).")] = None,
        archive: Annotated[Path | None, typer.Option("--archive", help="Archive directory (default $TWOMASS_ARCHIVE or ./twomass-archive).")] = None,
        keep_samples: Annotated[int, typer.Option("--keep-samples", help="Archive the N worst runs per protocol and controller as ordinary runs.")] = 0,
        batch_points: Annotated[int | None, typer.Option("--batch-points", help="Points per Dask task (default: about four tasks per worker, 16..512).")] = None,
        bench: Annotated[bool, typer.Option("--bench", help="Instead: the sweep benchmark (a 10 000-run tracking sweep, 1 vs 2 workers, memory, storage).")] = False,
        bench_points: Annotated[int, typer.Option("--bench-points", help="With --bench: points of the large sweep.")] = 10000,
        as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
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
        with progress(not as_json) as bar:
            task = bar.add_task(f"sweep {sp.name}", total=sp.n_points)

            def on_progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            result = run_sweep(sp, cfg, archive=archive, scheduler=scheduler, workers=workers, keep_samples=keep_samples,
                               batch_points=batch_points, on_progress=on_progress)
        res = result.to_dict()
        if as_json:
            emit_json({k: res[k] for k in ("sweep", "points", "complete", "boundary", "linear_boundary", "files")}
                      | {k: res[k] for k in ("stable", "ran", "skipped", "linear_boundary_twin", "boundaries", "directory",
                                             "kept", "tasks", "workers", "exec_s", "overhead_fraction")})
            return
        _print(res)
