"""``twomass archive list|show|verify|gc|export|import``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import console, emit_json, fmt

app = typer.Typer(no_args_is_help=True)

ARCHIVE_OPT = typer.Option(None, "--archive", help="Archive directory (default $TWOMASS_ARCHIVE or ./twomass-archive).")


def _open(path: Optional[Path], create: bool = False):
    from ..archive import open as open_archive

    return open_archive(path, create=create)


@app.command("list")
def list_runs(
    protocol: Optional[str] = typer.Option(None, "--protocol"),
    controller: Optional[str] = typer.Option(None, "--controller"),
    delay: Optional[float] = typer.Option(None, "--delay", help="Delay factor tau/tau_n."),
    status: Optional[str] = typer.Option(None, "--status", help="complete, aborted or failed."),
    driver: Optional[str] = typer.Option(None, "--driver"),
    archive: Optional[Path] = ARCHIVE_OPT,
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """List archived runs (finished ones: complete, aborted, failed)."""
    a = _open(archive)
    t = a.runs_table(protocol=protocol, controller=controller, delay_factor=delay, status=status, driver=driver)
    keys = ("run_id", "protocol", "controller", "delay_factor", "repetition", "seed", "driver", "status", "samples", "mcap")
    rows = [dict(zip(keys, vals)) for vals in zip(*(t.column(k).to_pylist() for k in keys))]
    for r in rows:
        r["mcap"] = str(a.root / r["mcap"])
    if as_json:
        emit_json({"runs": rows})
        return
    from rich.table import Table

    t = Table(title=f"{len(rows)} runs in {a.root}", title_justify="left")
    for col in ("run_id", "protocol", "controller", "delay", "rep", "seed", "driver", "status", "samples"):
        t.add_column(col)
    for r in rows:
        t.add_row(r["run_id"], r["protocol"], r["controller"], f"{r['delay_factor']:g}", str(r["repetition"]),
                  str(r["seed"]), r["driver"], r["status"], str(r["samples"]))
    console().print(t)


@app.command("show")
def show(run_id: str = typer.Argument(...), archive: Optional[Path] = ARCHIVE_OPT, as_json: bool = typer.Option(False, "--json")) -> None:
    """Show one run: its index row and the metadata recorded in its MCAP file."""
    from ..archive import check_run_id

    check_run_id(run_id)
    a = _open(archive)
    row = {k: (v.item() if hasattr(v, "item") else v) for k, v in a.row(run_id).to_dict().items()}
    meta = a.metadata(run_id)
    doc = {"run": row, "metadata": meta, "attachments": sorted(a.attachments(run_id))}
    if as_json:
        emit_json(doc)
        return
    con = console()
    for k, v in row.items():
        con.print(f"{k:>18}: {fmt(v)}")
    con.print(f"{'attachments':>18}: {', '.join(doc['attachments'])}")
    plan = meta.get("plan", {})
    con.print(f"{'plan':>18}: {plan.get('n_samples')} samples at Ts = {plan.get('Ts_s')} s, "
              f"delay {plan.get('delay_samples')} samples, eval [{plan.get('eval_start_s')}, {plan.get('eval_stop_s')}] s")


@app.command("verify")
def verify(archive: Optional[Path] = ARCHIVE_OPT, deep: bool = typer.Option(False, "--deep", help="Also decode every message."),
           as_json: bool = typer.Option(False, "--json")) -> None:
    """Read every run file (CRC, schema, counts, sha256); list damaged files, orphans and leftovers. Exit 1 on problems."""
    rep = _open(archive).verify(deep=deep)
    if as_json:
        emit_json(rep.to_dict())
    else:
        con = console()
        con.print(f"checked {rep.checked} runs: {'ok' if rep.ok else f'{len(rep.problems)} problem(s)'}")
        for p in rep.problems:
            con.print(f"  problem  {p.get('run_id') or p.get('file')}: {p['problem']}")
        for p in rep.leftovers:
            con.print(f"  leftover {p['file']}: {p['problem']} (twomass archive gc removes it)")
    if not rep.ok:
        raise typer.Exit(1)


@app.command("gc")
def gc(archive: Optional[Path] = ARCHIVE_OPT, dry_run: bool = typer.Option(False, "--dry-run"), as_json: bool = typer.Option(False, "--json")) -> None:
    """Remove the leftovers of killed writes (never a finished run, never a run still being written)."""
    removed = _open(archive).gc(dry_run=dry_run)
    if as_json:
        emit_json({"removed": removed, "dry_run": dry_run})
        return
    con = console()
    for p in removed:
        con.print(f"{'would remove' if dry_run else 'removed'} {p}")
    con.print(f"{len(removed)} file(s)")


@app.command("export")
def export(run_id: str = typer.Argument(...), fmt_: str = typer.Option(..., "--format", help="csv, parquet or mat."),
           out: Optional[Path] = typer.Option(None, "--out", help="Output file (default <run_id>.<format>)."),
           archive: Optional[Path] = ARCHIVE_OPT, as_json: bool = typer.Option(False, "--json")) -> None:
    """Export one run's samples."""
    from ..archive import check_run_id
    from ..archive.exchange import export_run

    check_run_id(run_id)
    path = export_run(_open(archive), run_id, fmt_, out)
    if as_json:
        emit_json({"file": str(path)})
    else:
        console().print(f"wrote {path}")


@app.command("import")
def import_(file: Path = typer.Argument(..., help="CSV or .mat with named columns t, r, y, u [, u_ff, d, x1] in s, m, V."),
            protocol: str = typer.Option(..., "--protocol"), controller: str = typer.Option(..., "--controller"),
            delay: float = typer.Option(..., "--delay", help="Delay factor tau/tau_n of the measurement."),
            repetition: Optional[int] = typer.Option(None, "--rep"),
            eval_start: Optional[float] = typer.Option(None, "--eval-start", help="Evaluation window start [s] (default: the protocol's)."),
            eval_stop: Optional[float] = typer.Option(None, "--eval-stop", help="Evaluation window end [s]."),
            archive: Optional[Path] = ARCHIVE_OPT, as_json: bool = typer.Option(False, "--json")) -> None:
    """Bring in a measurement recorded elsewhere as a run of driver 'import'."""
    from .. import model
    from ..archive.exchange import check_import, import_measurement
    from .common import config

    cfg = config()
    if eval_start is None and eval_stop is None:
        p = cfg.protocol.tracking if protocol == "tracking" else cfg.protocol.disturbance
        window = (p.start_s, p.start_s + p.horizon_s)
    else:
        window = (eval_start, eval_stop)  # a missing end is the record's start or end
    check_import(file, protocol, controller, delay, repetition, window, cfg.rig)  # before the archive is even created
    row = import_measurement(_open(archive, create=True), file, protocol, controller, delay, repetition, window,
                             tau_n_s=model.nominal_delay(cfg.plant), extra={"config_digest": cfg.digest()}, rig=cfg.rig)
    if as_json:
        emit_json({"run_id": row["run_id"], "samples": row["samples"], "status": row["status"]})
    else:
        console().print(f"imported {file} as {row['run_id']} ({row['samples']} samples)")
