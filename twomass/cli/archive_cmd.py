"""``twomass archive list|show|verify|gc|export|import``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from .common import ARCHIVE_OPT, Command, complete_controller, complete_run_id, console, emit_json, fmt, say, stdout_is_terminal

if TYPE_CHECKING:
    from ..archive import Archive

app = typer.Typer(no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print the result as JSON.")
LIST_COLUMNS = ("run_id", "protocol", "controller", "delay", "rep", "seed", "driver", "status", "samples")


def _open(path: Path | None, create: bool = False) -> Archive:
    """The archive at ``path`` (default ``$TWOMASS_ARCHIVE`` or ``./twomass-archive``)."""
    from ..archive import open_archive

    return open_archive(path, create=create)


def _list_cells(r: dict[str, Any]) -> list[str]:
    """One run's cells in the order of :data:`LIST_COLUMNS`."""
    return [str(r["run_id"]), str(r["protocol"]), str(r["controller"]), f"{r['delay_factor']:g}", str(r["repetition"]),
            str(r["seed"]), str(r["driver"]), str(r["status"]), str(r["samples"])]


def list_lines(rows: list[dict[str, Any]], terminal: bool, width: int) -> list[str]:
    """The text of ``archive list``: run ids are never shortened.

    Parameters
    ----------
    rows : list of dict
        The runs (keys as in ``archive list --json``).
    terminal : bool
        Off a terminal: a header line and one tab-separated line per run, for
        ``cut``, ``awk`` and spreadsheets.  On a terminal: aligned columns; when
        they do not fit in ``width``, each run id gets a line of its own with the
        other columns aligned below it.
    width : int
        The terminal's width in columns.

    Returns
    -------
    list of str
        The lines to print.
    """
    cells = [_list_cells(r) for r in rows]
    if not terminal:
        return ["\t".join(LIST_COLUMNS)] + ["\t".join(c) for c in cells]
    widths = [max(len(x) for x in col) for col in zip(LIST_COLUMNS, *cells, strict=True)]

    def aligned(values: list[str] | tuple[str, ...], w: list[int]) -> str:
        return "  ".join(v.ljust(n) for v, n in zip(values, w, strict=True)).rstrip()

    if sum(widths) + 2 * (len(widths) - 1) <= width:
        return [aligned(LIST_COLUMNS, widths)] + [aligned(c, widths) for c in cells]
    out = [LIST_COLUMNS[0], "  " + aligned(LIST_COLUMNS[1:], widths[1:])]
    for c in cells:
        out += [c[0], "  " + aligned(c[1:], widths[1:])]
    return out


@app.command("list", cls=Command)
def list_runs(
    protocol: str | None = typer.Option(None, "--protocol", metavar="NAME", help="Only runs of this protocol (tracking, disturbance, identify-...)."),
    controller: str | None = typer.Option(None, "--controller", metavar="NAME", help="Only runs of this controller (fo or hinf).",
                                          autocompletion=complete_controller),
    delay: float | None = typer.Option(None, "--delay", metavar="FACTOR", help="Only runs at this delay factor tau/tau_n."),
    status: str | None = typer.Option(None, "--status", metavar="STATUS", help="Only runs that ended so: complete, aborted or failed."),
    driver: str | None = typer.Option(None, "--driver", metavar="NAME", help="Only runs of this driver: sim, rig or import."),
    archive: Path | None = ARCHIVE_OPT,
    as_json: bool = typer.Option(False, "--json", help="Print the runs as JSON."),
) -> None:
    """List archived runs (finished ones: complete, aborted, failed).

    On a terminal: aligned columns.  Piped or redirected: a header line, then one
    tab-separated line per run (full run ids; --json for programs)."""
    a = _open(archive)
    t = a.runs_table(protocol=protocol, controller=controller, delay_factor=delay, status=status, driver=driver)
    keys = ("run_id", "protocol", "controller", "delay_factor", "repetition", "seed", "driver", "status", "samples", "mcap")
    rows = [dict(zip(keys, vals, strict=True)) for vals in zip(*(t.column(k).to_pylist() for k in keys), strict=True)]
    root = str(a.root)
    for r in rows:
        r["mcap"] = os.path.join(root, r["mcap"])
    if as_json:
        emit_json({"runs": rows})
        return
    terminal = stdout_is_terminal()
    if terminal:
        say(f"{len(rows)} runs in {a.root}")
    for line in list_lines(rows, terminal, console().width):
        say(line)


@app.command("show", cls=Command)
def show(run_id: str = typer.Argument(..., metavar="RUN_ID", help="The run (see twomass archive list).", autocompletion=complete_run_id),
         archive: Path | None = ARCHIVE_OPT, as_json: bool = JSON_OPT) -> None:
    """Show one run: its index row and the metadata recorded in its MCAP file."""
    from ..archive import check_run_id

    check_run_id(run_id)
    a = _open(archive)
    row = {k: (v.item() if hasattr(v, "item") else v) for k, v in a.row(run_id).to_dict().items()}
    meta = a.metadata(run_id)
    attachments = sorted(a.attachments(run_id))
    if as_json:
        emit_json({"run": row, "metadata": meta, "attachments": attachments})
        return
    for k, v in row.items():
        say(f"{k:>18}: {fmt(v)}")
    say(f"{'attachments':>18}: {', '.join(attachments)}")
    plan = meta.get("plan", {})
    say(f"{'plan':>18}: {plan.get('n_samples')} samples at Ts = {plan.get('Ts_s')} s, "
        f"delay {plan.get('delay_samples')} samples, eval [{plan.get('eval_start_s')}, {plan.get('eval_stop_s')}] s")


def gc_hint(leftover: dict[str, Any]) -> str:
    """What ``gc`` does with a leftover of ``verify``: its ``removable`` flag, the one ``gc`` removes by."""
    return "twomass archive gc removes it" if leftover.get("removable") else "twomass archive gc keeps it"


@app.command("verify", cls=Command)
def verify(archive: Path | None = ARCHIVE_OPT, deep: bool = typer.Option(False, "--deep", help="Also decode every message."),
           as_json: bool = JSON_OPT) -> None:
    """Read every run file (CRC, schema, counts, sha256); list damaged files, orphans and leftovers. Exit 1 on problems."""
    rep = _open(archive).verify(deep=deep)
    if as_json:
        emit_json(rep.to_dict())
    else:
        say(f"checked {rep.checked} runs: {'ok' if rep.ok else f'{len(rep.problems)} problem(s)'}")
        for p in rep.problems:
            say(f"  problem  {p.get('run_id') or p.get('file')}: {p['problem']}")
        for p in rep.leftovers:
            say(f"  leftover {p['file']}: {p['problem']} ({gc_hint(p)})")
    if not rep.ok:
        raise typer.Exit(1)


@app.command("gc", cls=Command)
def gc(archive: Path | None = ARCHIVE_OPT, dry_run: bool = typer.Option(False, "--dry-run", help="Only list what would be removed."),
       as_json: bool = JSON_OPT) -> None:
    """Remove the leftovers of killed writes (never a finished run, never a run still being written)."""
    removed = _open(archive).gc(dry_run=dry_run)
    if as_json:
        emit_json({"removed": removed, "dry_run": dry_run})
        return
    for p in removed:
        say(f"{'would remove' if dry_run else 'removed'} {p}")
    say(f"{len(removed)} file(s)")


@app.command("repair", cls=Command)
def repair(archive: Path | None = ARCHIVE_OPT, dry_run: bool = typer.Option(False, "--dry-run", help="Only list what would be repaired."),
           as_json: bool = JSON_OPT) -> None:
    """Bring runs whose files disagree on their samples back to a consistent state: keep what every file holds,
    mark them aborted with the reason (a complete run short of its plan too)."""
    done, unreadable = _open(archive).repair(dry_run=dry_run)
    if as_json:
        emit_json({"repaired": [r.to_dict() for r in done], "unreadable": unreadable, "dry_run": dry_run})
    else:
        for r in done:
            say(f"{'would repair' if dry_run else 'repaired'} {r.run_id}: {r.reason}")
        for line in unreadable:
            say(f"unreadable, left alone: {line}")
        say(f"{len(done)} run(s)")
    if unreadable:
        raise typer.Exit(1)


@app.command("export", cls=Command)
def export(run_id: str = typer.Argument(..., metavar="RUN_ID", help="The run (see twomass archive list).", autocompletion=complete_run_id),
           fmt_: str = typer.Option(..., "--format", metavar="FORMAT", help="csv, parquet, mat or mcap."),
           out: Path | None = typer.Option(None, "--out", metavar="FILE", help="Output file (default <run_id>.<format>)."),
           archive: Path | None = ARCHIVE_OPT, as_json: bool = JSON_OPT) -> None:
    """Export one run's samples with its metadata.

    csv: exact shortest floats, metadata in FILE.meta.json beside it; parquet: zstd, metadata in the schema;
    mat: one variable per column, run_json and metadata_json; mcap: the run file with chunk and message indexes
    (Foxglove then opens it without loading it whole)."""
    from ..archive import check_run_id
    from ..archive.exchange import export_run, metadata_sidecar

    check_run_id(run_id)
    path = export_run(_open(archive), run_id, fmt_, out)
    files = [path, metadata_sidecar(path)] if fmt_ == "csv" else [path]
    if as_json:
        emit_json({"file": str(path), "files": [str(f) for f in files]})
    else:
        say(f"wrote {path}" + (f" and {files[1]}" if len(files) > 1 else ""))


@app.command("import", cls=Command)
def import_(file: Path = typer.Argument(..., metavar="FILE", help="CSV or .mat with named columns t, r, y, u [, u_ff, d, x1] in s, m, V."),
            protocol: str = typer.Option(..., "--protocol", metavar="NAME", help="The experiment measured: tracking or disturbance."),
            controller: str = typer.Option(..., "--controller", metavar="NAME", help="The controller that ran it: fo or hinf.",
                                           autocompletion=complete_controller),
            delay: float = typer.Option(..., "--delay", metavar="FACTOR", help="Delay factor tau/tau_n of the measurement."),
            repetition: int | None = typer.Option(None, "--rep", metavar="N", help="Repetition number (default: the next free one)."),
            eval_start: float | None = typer.Option(None, "--eval-start", metavar="SECONDS", help="Evaluation window start [s] (default: the protocol's)."),
            eval_stop: float | None = typer.Option(None, "--eval-stop", metavar="SECONDS", help="Evaluation window end [s]."),
            archive: Path | None = ARCHIVE_OPT, as_json: bool = JSON_OPT) -> None:
    """Bring in a measurement recorded elsewhere as a run of driver 'import'."""
    from .. import model
    from ..archive.exchange import check_import, import_measurement
    from .common import config

    cfg = config()
    window: tuple[float | None, float | None]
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
        say(f"imported {file} as {row['run_id']} ({row['samples']} samples)")
