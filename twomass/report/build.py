"""``twomass report``: evaluate what is missing, then write the table, the figures and an index page.

Which runs make the table: complete runs of the tracking and disturbance
protocols made with the current configuration (its digest), from the measured
drivers (``rig``, ``import``) if the archive holds any, else from ``sim``;
``--driver`` chooses explicitly.  Figures overlay measured ('M.') and
simulated ('S.') runs of the same experiment where both exist.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from .. import __version__
from ..archive import Archive
from ..design import CONTROLLERS, build_controller
from ..errors import ArchiveError, InputError
from ..evaluate.evaluation import Evaluation, evaluate_archive
from ..evaluate.table import EXPERIMENTS, Cell, comparison_table, fill_commands, missing_cells
from ..params import Config
from . import render

__all__ = ["Report", "build_report", "select_runs", "MEASURED_DRIVERS", "DRIVER_CHOICES"]

MEASURED_DRIVERS = ("rig", "import")
DRIVER_CHOICES = ("auto", "sim", "rig", "import", "measured", "any")


@dataclass
class Report:
    """What the report wrote and found."""

    cells: list[Cell]
    files: list[str]
    source: str
    missing: list[tuple[str, str, float]]
    commands: list[str]
    problems: list[dict[str, str]]
    evaluation: Evaluation
    out_dir: Path
    archive: Path
    config_digest: str
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "cells": [c.to_dict() for c in self.cells],
            "files": self.files,
            "source": self.source,
            "missing": [{"experiment": e, "controller": c, "delay_factor": f} for e, c, f in self.missing],
            "commands": self.commands,
            "problems": self.problems,
            "evaluated": self.evaluation.evaluated,
            "archive": str(self.archive),
            "out_dir": str(self.out_dir),
            "config_digest": self.config_digest,
            "notes": self.notes,
        }


def _drivers_for(choice: str, metrics: pd.DataFrame) -> tuple[str, tuple[str, ...] | None]:
    if choice not in DRIVER_CHOICES:
        raise InputError(f"unknown --driver '{choice}' (choose from {', '.join(DRIVER_CHOICES)})")
    if choice == "any":
        return "any", None
    if choice == "measured":
        return "measured", MEASURED_DRIVERS
    if choice == "auto":
        has_measured = not metrics.empty and metrics["driver"].isin(MEASURED_DRIVERS).any()
        return ("measured", MEASURED_DRIVERS) if has_measured else ("sim", ("sim",))
    return choice, (choice,)


def select_runs(metrics: pd.DataFrame, cfg: Config, drivers: tuple[str, ...] | None, any_config: bool = False) -> pd.DataFrame:
    """Metrics rows of the table's protocols, the chosen drivers and (except imports) the current configuration."""
    if metrics.empty:
        return metrics
    m = metrics[metrics["protocol"].isin(EXPERIMENTS)]
    if drivers is not None:
        m = m[m["driver"].isin(drivers)]
    if not any_config:
        m = m[(m["config_digest"] == cfg.digest()) | (m["driver"] == "import")]
    return m.reset_index(drop=True)


def _png_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def _series(archive: Archive, rows: pd.DataFrame, label: str, style: str, color: str | None, panel: int, title: str | None = None) -> dict | None:
    if rows.empty:
        return None
    r = rows.sort_values("repetition").iloc[0]
    try:
        s = archive.samples(r["run_id"], columns=["t_s", "r_m", "y_m", "u_V"])
    except ArchiveError:
        return None
    d = {"t_s": s["t_s"].to_numpy(), "r_m": s["r_m"].to_numpy(), "y_m": s["y_m"].to_numpy(), "u_V": s["u_V"].to_numpy(),
         "label": label, "style": style, "color": color, "panel": panel, "run_id": r["run_id"]}
    if title:
        d["panel_title"] = title
    return d


def _run_figures(cfg: Config, archive: Archive, all_metrics: pd.DataFrame, drivers: tuple[str, ...] | None, out: Path) -> tuple[list[Path], list[str]]:
    """Time-response figures from archived runs; returns files and the run ids they show."""
    from .figures import COLORS, time_responses

    files: list[Path] = []
    shown: list[str] = []
    if all_metrics.empty:
        return files, shown
    m = all_metrics[(all_metrics["config_digest"] == cfg.digest()) | (all_metrics["driver"] == "import")]
    measured = m[m["driver"].isin(MEASURED_DRIVERS)]
    simulated = m[m["driver"] == "sim"]
    pool = m if drivers is None else m[m["driver"].isin(drivers)]
    if not measured.empty and not simulated.empty:
        sources = [("M. ", "-", measured), ("S. ", "--", simulated)]  # as in the paper's figures
    else:
        sources = [("", "-", pool)]
    names = {"fo": "C_FO", "hinf": "C∞"}

    def pick(df, proto, ctrl, f):
        return df[(df["protocol"] == proto) & (df["controller"] == ctrl) & np.isclose(df["delay_factor"], f)]

    # disturbance responses at tau_n, both controllers
    series = []
    for prefix, style, df in sources:
        for ctrl in CONTROLLERS:
            s = _series(archive, pick(df, "disturbance", ctrl, 1.0), f"{prefix}{names[ctrl]}", style, COLORS[ctrl], 0)
            if s:
                series.append(s)
    if series:
        dp = cfg.protocol.disturbance
        files += time_responses(series, out, "disturbance_response", "Input disturbance responses at τ = τn", "y",
                                (max(0.0, dp.start_s - 1.0), min(dp.start_s + 10.0, dp.start_s + dp.horizon_s)))
        shown += [s["run_id"] for s in series]
    # set-point responses and control signals: top C_inf, bottom C_FO; one line per delay
    series = []
    palette = ["tab:green", "tab:blue", "tab:purple", "tab:brown", "tab:olive"]
    for prefix, style, df in sources:
        for panel, ctrl in enumerate(("hinf", "fo")):
            for i, f in enumerate(cfg.protocol.delay_factors):
                s = _series(archive, pick(df, "tracking", ctrl, f), f"{prefix}τ = {f:g}τn", style, palette[i % len(palette)],
                            panel, f"set-point change with {names[ctrl]}")
                if s:
                    series.append(s)
    if series:
        tp = cfg.protocol.tracking
        window = (max(0.0, tp.start_s - 0.5), tp.start_s + tp.transition_s + 4.0)
        files += time_responses(series, out, "setpoint_response", "Set-point responses (top: C∞, bottom: C_FO)", "y", window)
        files += time_responses(series, out, "setpoint_control", "Control signals of the set-point responses", "u", window)
        shown += [s["run_id"] for s in series]
    return files, sorted(set(shown))


def build_report(cfg: Config, archive: Archive, out_dir: Path | None = None, compare_paper: bool = False,
                 driver: str = "auto", any_config: bool = False, figures: bool = True) -> Report:
    """Evaluate missing/stale runs, then write the table (terminal-ready cells, Markdown, LaTeX, CSV, JSON),
    the figures and ``index.md`` / ``index.html`` into ``out_dir`` (default ``<archive>/report``)."""
    out = Path(out_dir) if out_dir is not None else archive.root / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the report directory {out}: {exc.strerror}") from None
    ev = evaluate_archive(archive)
    from ..evaluate.evaluation import metrics_table

    all_metrics = metrics_table(archive)
    if not all_metrics.empty:
        ok = set(archive.runs(status="complete")["run_id"]) - {p["run_id"] for p in ev.skipped}
        all_metrics = all_metrics[all_metrics["run_id"].isin(ok)]
    source, drivers = _drivers_for(driver, all_metrics)
    sel = select_runs(all_metrics, cfg, drivers, any_config)
    cells = comparison_table(sel, cfg.protocol.delay_factors)
    missing = missing_cells(cells)
    arch_opt = "" if str(archive.root) == "twomass-archive" else f" --archive {archive.root}"
    cfg_opt = "".join(f" --config {p}" for p in cfg.sources)
    commands = [c.replace("twomass run", f"twomass{cfg_opt} run", 1) + arch_opt for c in fill_commands(missing, cfg.protocol.repetitions)]
    notes = []
    if not all_metrics.empty and sel.empty:
        other = all_metrics[all_metrics["protocol"].isin(EXPERIMENTS)]
        if not other.empty:
            notes.append(f"{len(other)} evaluated runs exist but none with this configuration ({cfg.digest()}) and "
                         f"driver source '{source}'; use --any-config or the --config they were made with")
    problems = [p for p in ev.skipped if not p["problem"].startswith("status ")]
    files: list[Path] = []
    tables = {
        "table.md": render.to_markdown(cells, compare_paper),
        "table.tex": render.to_latex(cells, compare_paper),
        "table_standalone.tex": render.to_latex_document(cells, compare_paper),
        "table.csv": render.to_csv(cells),
        "table.json": render.to_json(cells),
    }
    for name, text in tables.items():
        p = out / name
        p.write_text(text, encoding="utf-8")
        files.append(p)
    figs: list[Path] = []
    shown: list[str] = []
    if figures:
        from ..paper import printed_c_fo, printed_c_inf
        from .figures import design_figures

        ctrls = {n: build_controller(cfg, n) for n in CONTROLLERS}
        figs += design_figures(cfg, ctrls, out, {"fo": printed_c_fo(), "hinf": -printed_c_inf()[1]})
        rf, shown = _run_figures(cfg, archive, all_metrics, drivers, out)
        figs += rf
        figs += _identification_figure(cfg, archive, out)
    files += figs
    rep = Report(cells=cells, files=[], source=source, missing=missing, commands=commands, problems=problems,
                 evaluation=ev, out_dir=out, archive=archive.root, config_digest=cfg.digest(), notes=notes)
    md = out / "index.md"
    md.write_text(_index_markdown(rep, cfg, tables["table.md"], figs, shown), encoding="utf-8")
    page = out / "index.html"
    page.write_text(_index_html(rep, cfg, cells, compare_paper, figs, shown, sel), encoding="utf-8")
    files += [md, page]
    rep.files = [str(p) for p in files]
    return rep


def _identification_figure(cfg: Config, archive: Archive, out: Path) -> list[Path]:
    """The u_ss fit, once identification results are in the archive (table ``identify-ku``)."""
    try:
        t = archive.read_table("identify-ku")
    except ArchiveError:
        return []
    if t.empty:
        return []
    from .figures import uss_fit

    last = t.sort_values("identified_utc").iloc[-1] if "identified_utc" in t.columns else t.iloc[-1]
    points = json.loads(last["points"]) if isinstance(last.get("points"), str) else []
    coeffs = json.loads(last["u_ss_coeffs"]) if isinstance(last.get("u_ss_coeffs"), str) else None
    if not points or coeffs is None:
        return []
    return uss_fit(points, coeffs, (cfg.rig.x1_min_m, cfg.rig.x1_max_m), out)


def _figure_captions() -> dict[str, str]:
    return {
        "bode_open_loop": "Bode plot of the open loops L = C G e^{-τn s} (designed: solid; the paper's printed controllers: dashed)",
        "feedforward_magnitude": "Magnitude of the feedforward paths from r to u",
        "disturbance_sensitivity": "Magnitude of the disturbance sensitivity S_yd at τ = τn",
        "disturbance_response": "Input disturbance responses at τ = τn",
        "setpoint_response": "Set-point responses at the three delays (top: C∞, bottom: C_FO)",
        "setpoint_control": "Control signals of the set-point responses",
        "u_ss_fit": "Steady-state input voltage u_ss(x1) and its least-squares fit",
    }


def _index_markdown(rep: Report, cfg: Config, table_md: str, figs: Sequence[Path], shown: Sequence[str]) -> str:
    cap = _figure_captions()
    lines = [
        "# twomass report",
        "",
        f"Generated {datetime.now(timezone.utc).isoformat(timespec='seconds')} by twomass {__version__} from the archive "
        f"`{rep.archive}`; configuration digest `{rep.config_digest}`; runs from driver source **{rep.source}**.",
        "",
        "## Quantitative evaluation",
        "",
        table_md,
        "Each cell is the mean over the repetitions; `table.json` and `table.csv` list the run ids behind every cell.",
        "",
    ]
    if rep.missing:
        lines += ["**Missing cells.** These commands would fill them:", ""] + [f"    {c}" for c in rep.commands] + [""]
    for n in rep.notes:
        lines += [f"*Note:* {n}", ""]
    if rep.problems:
        lines += ["**Runs skipped as damaged:**", ""] + [f"- `{p['run_id']}`: {p['problem']}" for p in rep.problems] + [""]
    lines += ["## Figures", ""]
    for p in figs:
        if p.suffix == ".png":
            lines += [f"![{cap.get(p.stem, p.stem)}]({p.name})", "", f"*{cap.get(p.stem, p.stem)}* ([PDF]({p.with_suffix('.pdf').name}))", ""]
    if shown:
        lines += ["Runs shown in the time-response figures: " + ", ".join(f"`{r}`" for r in shown), ""]
    return "\n".join(lines)


def _index_html(rep: Report, cfg: Config, cells: Sequence[Cell], compare_paper: bool, figs: Sequence[Path],
                shown: Sequence[str], sel: pd.DataFrame) -> str:
    cap = _figure_captions()
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>twomass report</title><style>",
        "body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}",
        "table.cmp{border-collapse:collapse}table.cmp td,table.cmp th{border:1px solid #bbb;padding:3px 8px;text-align:right}",
        "table.cmp td:nth-child(-n+4),table.cmp th:nth-child(-n+4){text-align:left}.missing{color:#999}.paper{color:#666;font-size:85%}",
        "figure{margin:1.5em 0}img{max-width:100%}code{font-size:90%}table.runs{font-size:80%;border-collapse:collapse}",
        "table.runs td{border-bottom:1px solid #ddd;padding:1px 6px}",
        "</style></head><body>",
        "<h1>twomass report</h1>",
        f"<p>Generated {esc(datetime.now(timezone.utc).isoformat(timespec='seconds'))} by twomass {esc(__version__)} from the archive "
        f"<code>{esc(str(rep.archive))}</code>; configuration digest <code>{esc(rep.config_digest)}</code>; "
        f"runs from driver source <b>{esc(rep.source)}</b>. Hover a cell for n, the spread and its run ids.</p>",
        "<h2>Quantitative evaluation</h2>",
        render.to_html_table(cells, compare_paper),
        "<p>Green: best, orange: worst of the six cells of each experiment and metric (smaller is better)"
        + ("; in parentheses the paper's measured value." if compare_paper else ".") + "</p>",
    ]
    if rep.missing:
        parts.append("<p><b>Missing cells.</b> These commands would fill them:</p><pre>" + esc("\n".join(rep.commands)) + "</pre>")
    for n in rep.notes:
        parts.append(f"<p><i>Note:</i> {esc(n)}</p>")
    if rep.problems:
        parts.append("<p><b>Runs skipped as damaged:</b></p><ul>" + "".join(f"<li><code>{esc(p['run_id'])}</code>: {esc(p['problem'])}</li>" for p in rep.problems) + "</ul>")
    parts.append("<h2>Figures</h2>")
    for p in figs:
        if p.suffix == ".png":
            parts.append(f"<figure><img alt='{esc(p.stem)}' src='{_png_data_uri(p)}'><figcaption>{esc(cap.get(p.stem, p.stem))} "
                         f"(<a href='{esc(p.with_suffix('.pdf').name)}'>PDF</a>)</figcaption></figure>")
    if shown:
        parts.append("<p>Runs shown in the time-response figures: " + ", ".join(f"<code>{esc(r)}</code>" for r in shown) + "</p>")
    if not sel.empty:
        parts.append("<h2>Provenance: the runs behind the table</h2><table class='runs'><tr><th>run id</th><th>experiment</th>"
                     "<th>controller</th><th>delay</th><th>rep</th><th>driver</th><th>e_RMS [mm]</th><th>|e_max| [mm]</th><th>|u_max| [V]</th></tr>")
        for r in sel.sort_values(["protocol", "controller", "delay_factor", "repetition"]).itertuples(index=False):
            parts.append(f"<tr><td><code>{esc(r.run_id)}</code></td><td>{esc(r.protocol)}</td><td>{esc(r.controller)}</td>"
                         f"<td>{r.delay_factor:g}</td><td>{r.repetition}</td><td>{esc(r.driver)}</td><td>{r.e_rms_mm:.4f}</td>"
                         f"<td>{r.e_max_mm:.4f}</td><td>{r.u_max_V:.4f}</td></tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts)
