"""``twomass report``: evaluate what is missing, then write the table, the figures and an index page.

Which runs make the table: complete runs of the tracking and disturbance
protocols made with the current configuration (its digest), from the measured
drivers (``rig``, ``import``) if the archive holds any, else from ``sim``;
``--driver`` chooses explicitly.  Figures overlay measured ('M.') and
simulated ('S.') runs of the same experiment where both exist.

``--compare-archive DIR`` (``build_report(..., compare_archive=DIR)``) puts a
second archive's table beside this one: its runs are chosen by the same rules
(the current configuration's digest, the same ``--any-config``) with the driver
source chosen by "auto" (measured drivers if it holds any, else sim) whatever
``--driver`` says; what is missing in its metrics is evaluated, but no report
file is written into it.  Every cell then carries ``compare`` (the other
archive's mean, n, spread and run ids) and
``rel_diff = (mean - compare_mean) / compare_mean`` (None where either cell has
no runs or the compare mean is 0), in every output format; the time-response
figures draw its runs as a third series, 'P.' (dash-dotted).
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import __version__
from ..archive import Archive, open_archive
from ..archive.layout import LOCK, Layout
from ..archive.lock import hold_file, release_file
from ..config import Config
from ..errors import ArchiveError, InputError
from ..evaluate.evaluation import Evaluation, evaluate_archive
from ..evaluate.table import (
    EXPERIMENTS,
    Cell,
    attach_compare,
    comparison_table,
    fill_commands,
    missing_cells,
)
from ..files import atomic_write_bytes
from ..names import CONTROLLERS, DISPLAY
from ..timestamps import utc_now
from . import render
from .designfigs import design_figure_jobs, drawing_ahead
from .figcache import FigureJob, Produced, figure_key, produce

__all__ = [
    "COMPARE_PREFIX",
    "DRIVER_CHOICES",
    "MEASURED_DRIVERS",
    "Report",
    "Table2",
    "build_report",
    "check_driver_choice",
    "open_compare_archive",
    "other_configurations",
    "select_runs",
    "table2",
]

MEASURED_DRIVERS = ("rig", "import")
DRIVER_CHOICES = ("auto", "sim", "rig", "import", "measured", "any")
COMPARE_PREFIX = "P. "  # legend prefix of the compare archive's runs in the time-response figures
COMPARE_STYLE = "-."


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
    compare_paper: bool = False
    compare_archive: Path | None = None
    compare_source: str | None = None
    compare_missing: list[tuple[str, str, float]] = field(default_factory=list)
    compare_problems: list[dict[str, str]] = field(default_factory=list)
    compare_evaluation: Evaluation | None = None
    drawn: Produced | None = None

    @property
    def figures(self) -> Produced:
        """Which figures this report drew now, found up to date in ``out_dir``, or wrote from memory (stems)."""
        return self.drawn if self.drawn is not None else Produced()

    def to_dict(self) -> dict:
        """The report as plain data.  ``compare_archive`` is the compare archive's path or None; with one,
        every cell has ``compare`` (see :class:`twomass.evaluate.table.CompareValue`) and ``comparison``
        describes the other archive (its driver source, what was evaluated, missing or skipped there)."""
        comparison = None
        if self.compare_archive is not None:
            comparison = {
                "archive": str(self.compare_archive),
                "source": self.compare_source,
                "rel_diff": render.REL_DIFF_DEFINITION,
                "missing": [{"experiment": e, "controller": c, "delay_factor": f} for e, c, f in self.compare_missing],
                "problems": self.compare_problems,
                "evaluated": self.compare_evaluation.evaluated if self.compare_evaluation is not None else [],
            }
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
            "compare_archive": None if self.compare_archive is None else str(self.compare_archive),
            "comparison": comparison,
        }


def check_driver_choice(choice: str) -> str:
    """``choice`` if it is one of :data:`DRIVER_CHOICES`.

    Raises
    ------
    InputError
        ``unknown --driver 'bad' (choose from auto, sim, ...)``.
    """
    if choice not in DRIVER_CHOICES:
        raise InputError(f"unknown --driver '{choice}' (choose from {', '.join(DRIVER_CHOICES)})")
    return choice


def _drivers_for(choice: str, metrics: pd.DataFrame) -> tuple[str, tuple[str, ...] | None]:
    check_driver_choice(choice)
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


def other_configurations(archive: Archive, metrics: pd.DataFrame, cfg: Config | None = None) -> list[dict[str, Any]]:
    """The configurations the archive's runs of Table 2 were made with, other than ``cfg``'s (all of them without
    ``cfg``), most runs first: ``config_digest``, ``runs`` (how many), ``config_sources`` (the ``--config`` files of
    one of them, as its metadata records them; empty for runs made before they were recorded) and ``run_id`` (that run).
    Imported runs (no configuration) are left out."""
    if metrics.empty:
        return []
    m = metrics[metrics["protocol"].isin(EXPERIMENTS) & (metrics["driver"] != "import")]
    if cfg is not None:
        m = m[m["config_digest"] != cfg.digest()]
    out = []
    for digest, group in sorted(m.groupby("config_digest"), key=lambda g: (-len(g[1]), g[0])):
        run_id = str(group["run_id"].iloc[0])
        try:
            sources = [str(x) for x in archive.metadata(run_id).get("config_sources", [])]
        except ArchiveError:
            sources = []
        out.append({"config_digest": str(digest), "runs": int(len(group)), "config_sources": sources, "run_id": run_id})
    return out


def open_compare_archive(archive: Layout, compare: Archive | str | Path, out_dir: str | Path | None = None) -> Archive:
    """Open the archive given with ``--compare-archive`` and check it before any work is done.

    Raises
    ------
    ArchiveError
        If ``compare`` does not exist or is not a twomass archive.
    InputError
        If it is the same directory as ``archive``, or the report directory (``out_dir``, default
        ``<archive>/report``) lies inside it: no report file is ever written into the compare archive.
    """
    if isinstance(compare, Archive):
        other = compare
    else:
        if str(compare).strip() == "":
            raise InputError("--compare-archive must name an archive directory, got an empty path")
        try:
            other = open_archive(Path(compare))
        except ArchiveError as exc:
            raise ArchiveError(f"compare archive: {exc}") from None
    a, b = archive.root.resolve(strict=False), other.root.resolve(strict=False)
    same = a == b
    if not same:
        try:
            same = os.path.samefile(archive.root, other.root)
        except OSError:
            same = False
    if same:
        raise InputError(f"--compare-archive {other.root} is the same archive as --archive {archive.root}; "
                         "compare two different archives (e.g. a copy)")
    out = Path(out_dir) if out_dir is not None else archive.report_dir
    target = out.expanduser().resolve(strict=False)
    if target == b or b in target.parents:
        raise InputError(f"refusing to write the report to {out}: it is inside the compare archive {other.root}")
    return other


def _evaluated_metrics(archive: Archive) -> tuple[Evaluation, pd.DataFrame]:
    """Evaluate what is missing or stale; the metrics of complete runs that were not skipped as damaged
    (``Evaluation.rows``: the evaluated and the up-to-date runs, in the stored table's order)."""
    ev = evaluate_archive(archive)
    return ev, ev.rows


FIGURE_COLUMNS = ["t_s", "r_m", "y_m", "u_V"]
"""The sample columns the time-response figures draw (of the archive's :data:`~twomass.archive.schemas.SAMPLE_COLUMNS`)."""
TIME_CODE = ("report/figures.py", "report/build.py", "archive/store.py", "archive/mcapio.py")
"""The parts of twomass whose source enters the time-response figures' keys (they select, read and draw the samples)."""


@dataclass
class _Samples:
    """Samples of the runs shown in the time-response figures, read once when a figure has to be drawn."""

    loaded: dict[tuple[str, str], dict[str, np.ndarray] | None] = field(default_factory=dict)

    def load(self, archive: Archive, run_id: str) -> dict[str, np.ndarray] | None:
        """The run's :data:`FIGURE_COLUMNS` as arrays, None if they cannot be read."""
        k = (str(archive.root), run_id)
        if k not in self.loaded:
            try:
                s = archive.samples(run_id, columns=FIGURE_COLUMNS)
                self.loaded[k] = {c: s[c].to_numpy() for c in FIGURE_COLUMNS}
            except ArchiveError:
                self.loaded[k] = None
        return self.loaded[k]


@dataclass
class _Series:
    """One line of a time-response figure: which run, and how it is drawn."""

    archive: Archive
    run_id: str
    sha256: str
    style: dict[str, Any]

    def describe(self) -> dict[str, Any]:
        """What enters the figure's key: the run, its file's checksum and the drawing style."""
        return {"run_id": self.run_id, "sha256": self.sha256, **self.style}


def _series(archive: Archive, rows: pd.DataFrame, label: str, style: str, color: str | None, panel: int,
            title: str | None = None) -> _Series | None:
    """The line of the first repetition among ``rows`` (None if there are none)."""
    if rows.empty:
        return None
    r = rows.sort_values("repetition").iloc[0]
    d: dict[str, Any] = {"label": label, "style": style, "color": color, "panel": panel}
    if title:
        d["panel_title"] = title
    return _Series(archive, str(r["run_id"]), str(r.get("sha256", "")), d)


class _TimeFigure:
    """A time-response figure as a :class:`~twomass.report.figcache.FigureJob`: keyed by its lines, drawn from their samples."""

    def __init__(self, stem: str, series: list[_Series], samples: _Samples, draw: dict[str, Any]) -> None:
        from .figures import _row_key

        self.stem = stem
        self.series = series
        self.samples = samples
        self.draw = draw
        self.drawn: list[dict[str, Any]] = []
        key = figure_key(stem, {"series": [s.describe() for s in series], **draw}, TIME_CODE, ("numpy",))
        axes = len({(s.style["panel"], _row_key(s.style) if draw.get("signal") == "u" else "") for s in series})
        self.job = FigureJob(stem, key, self.render, self.prepare, cost=0.2 + 0.15 * axes + 0.03 * len(series))

    def prepare(self) -> None:
        self.drawn = []
        for s in self.series:
            data = self.samples.load(s.archive, s.run_id)
            if data is not None:
                self.drawn.append({**data, **s.style, "run_id": s.run_id})
        if len(self.drawn) < len(self.series):
            self.job.cacheable = False  # a run's samples are unreadable: never reuse this figure as complete

    def render(self, out: Path) -> list[Path]:
        from .figures import time_responses

        if not self.drawn:
            return []
        return time_responses(self.drawn, out, self.stem, **self.draw)

    def __getstate__(self) -> dict[str, Any]:
        """What :meth:`render` needs, once prepared (its samples), and nothing of the archive: sent to the drawing process."""
        return {"stem": self.stem, "drawn": self.drawn, "draw": self.draw}

    def shown(self) -> list[str]:
        """The runs the figure shows (all its lines unless some could not be read)."""
        if self.drawn or not self.job.cacheable:
            return [s["run_id"] for s in self.drawn]
        return [s.run_id for s in self.series]


def _run_figure_jobs(cfg: Config, archive: Archive, all_metrics: pd.DataFrame, drivers: tuple[str, ...] | None,
                     compare: tuple[Archive, pd.DataFrame, tuple[str, ...] | None] | None = None) -> list[_TimeFigure]:
    """The time-response figures of the archived runs (see :func:`_run_figures`), not drawn yet."""
    from .figures import COLORS

    def current(df: pd.DataFrame) -> pd.DataFrame:
        return df[(df["config_digest"] == cfg.digest()) | (df["driver"] == "import")]

    sources: list[tuple[Archive, str, str, pd.DataFrame]] = []
    if not all_metrics.empty:
        m = current(all_metrics)
        measured = m[m["driver"].isin(MEASURED_DRIVERS)]
        simulated = m[m["driver"] == "sim"]
        pool = m if drivers is None else m[m["driver"].isin(drivers)]
        if not measured.empty and not simulated.empty:
            sources = [(archive, "M. ", "-", measured), (archive, "S. ", "--", simulated)]  # as in the paper's figures
        else:
            prefix = ""
            if compare is not None and not pool.empty:  # beside 'P.' this archive's series need a name too
                prefix = "M. " if pool["driver"].isin(MEASURED_DRIVERS).all() else "S. " if (pool["driver"] == "sim").all() else "A. "
            sources = [(archive, prefix, "-", pool)]
    if compare is not None and not compare[1].empty:
        c_arch, c_metrics, c_drivers = compare
        cm = current(c_metrics)
        if c_drivers is not None:
            cm = cm[cm["driver"].isin(c_drivers)]
        sources.append((c_arch, COMPARE_PREFIX, COMPARE_STYLE, cm))
    if not sources:
        return []
    note = f"\n({COMPARE_PREFIX.strip()}: compare archive {compare[0].root.name})" if compare is not None else ""
    names = DISPLAY
    samples = _Samples()
    figs: list[_TimeFigure] = []

    def pick(df, proto, ctrl, f):
        return df[(df["protocol"] == proto) & (df["controller"] == ctrl) & np.isclose(df["delay_factor"], f)]

    # disturbance responses at tau_n, both controllers
    series = []
    for src, prefix, style, df in sources:
        for ctrl in CONTROLLERS:
            s = _series(src, pick(df, "disturbance", ctrl, 1.0), f"{prefix}{names[ctrl]}", style, COLORS[ctrl], 0)
            if s:
                series.append(s)
    if series:
        dp = cfg.protocol.disturbance
        figs.append(_TimeFigure("disturbance_response", series, samples, {
            "title": "Input disturbance responses at τ = τn" + note, "signal": "y",
            "window_s": (max(0.0, dp.start_s - 1.0), min(dp.start_s + 10.0, dp.start_s + dp.horizon_s))}))
    # set-point responses and control signals: top C_inf, bottom C_FO; one line per delay
    series = []
    palette = ["tab:green", "tab:blue", "tab:purple", "tab:brown", "tab:olive"]
    for src, prefix, style, df in sources:
        for panel, ctrl in enumerate(("hinf", "fo")):
            for i, f in enumerate(cfg.protocol.delay_factors):
                s = _series(src, pick(df, "tracking", ctrl, f), f"{prefix}τ = {f:g}τn", style, palette[i % len(palette)],
                            panel, f"set-point change with {names[ctrl]}")
                if s:
                    series.append(s)
    if series:
        tp = cfg.protocol.tracking
        window = (max(0.0, tp.start_s - 0.5), tp.start_s + tp.transition_s + 4.0)
        figs.append(_TimeFigure("setpoint_response", series, samples, {
            "title": "Set-point responses (top: C∞, bottom: C_FO)" + note, "signal": "y", "window_s": window}))
        jitter_period_s = 2 * np.pi / cfg.rig.jitter_freq_rad_s if cfg.rig.jitter_amplitude_V > 0 else None
        figs.append(_TimeFigure("setpoint_control", series, samples, {
            "title": "Control signals of the set-point responses" + note, "signal": "u", "window_s": window,
            "jitter_period_s": jitter_period_s}))
    return figs


def _run_figures(cfg: Config, archive: Archive, all_metrics: pd.DataFrame, drivers: tuple[str, ...] | None, out: Path,
                 compare: tuple[Archive, pd.DataFrame, tuple[str, ...] | None] | None = None,
                 workers: int | None = None) -> tuple[list[Path], list[str]]:
    """Time-response figures from archived runs; returns files and the run ids they show.

    ``compare``: (archive, its metrics, its drivers) of a compare archive, whose runs are drawn
    dash-dotted with the prefix 'P.' beside this archive's ('M.'/'S.').  Figures whose runs
    and drawing did not change since the last report into ``out`` are not drawn again.
    """
    figs = _run_figure_jobs(cfg, archive, all_metrics, drivers, compare)
    done = produce([f.job for f in figs], out, workers)
    return done.files, sorted({r for f in figs for r in f.shown()})


def build_report(cfg: Config, archive: Archive, out_dir: Path | None = None, compare_paper: bool = False,
                 driver: str = "auto", any_config: bool = False, figures: bool = True,
                 compare_archive: Archive | str | Path | None = None, workers: int | None = None) -> Report:
    """Evaluate missing/stale runs, then write the table (terminal-ready cells, Markdown, LaTeX, CSV, JSON),
    the figures and ``index.md`` / ``index.html`` into ``out_dir`` (default ``<archive>/report``).

    A figure is drawn only when what it shows changed since the last report into ``out_dir``
    (its runs and their files, the configuration, the drawing code; see :mod:`twomass.report.figcache`)
    and the figure store does not hold it from another report, in up to ``workers`` processes (default:
    up to 2); ``Report.figures`` says which were drawn, reused, copied or restored now.

    ``compare_archive``: a second archive (path or :class:`Archive`) whose table is put beside this one.
    Its runs follow the same rules (``cfg``'s digest, ``any_config``) with the driver source "auto"
    (measured if it has any, else sim), independent of ``driver``; its missing metrics are evaluated, but
    nothing else is written into it.  Each cell gets ``compare = CompareValue(mean, n, rel_diff, std,
    run_ids)`` with ``rel_diff = (mean - compare.mean) / compare.mean`` (None if either has no runs or
    the compare mean is 0), shown in every format, and the figures overlay its runs as 'P.'.  A missing
    compare archive, a directory that is not an archive, the same directory as ``archive`` or a report
    directory inside it raise :class:`ArchiveError` / :class:`InputError` before anything is done.
    """
    check_driver_choice(driver)  # every argument is checked before anything is written
    cmp_arch = open_compare_archive(archive, compare_archive, out_dir) if compare_archive is not None else None
    out = Path(out_dir) if out_dir is not None else archive.report_dir
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = hold_file(out / LOCK, wait=True)  # one report at a time into a directory; gc leaves its temporaries alone
    except OSError as exc:
        raise InputError(f"cannot create the report directory {out}: {exc.strerror}") from None
    assert fd is not None  # wait=True
    try:
        if not figures:
            return _write_report(cfg, archive, out, compare_paper, driver, any_config, figures, cmp_arch, workers)
        with drawing_ahead(cfg, workers):  # the design figures are drawn while the runs are evaluated
            return _write_report(cfg, archive, out, compare_paper, driver, any_config, figures, cmp_arch, workers)
    finally:
        release_file(fd, out / LOCK)


@dataclass
class Table2:
    """The paper's Table 2 of an archive, and what it was made from (:func:`table2`).

    Attributes
    ----------
    cells : list of Cell
        Every cell (experiment x controller x metric x delay), marked, with the paper's value.
    source : str
        The driver source its runs were taken from (``sim``, ``measured``, ...).
    drivers : tuple of str or None
        Those drivers (None: any).
    metrics : pandas.DataFrame
        The metrics of every evaluated complete run of the archive.
    selected : pandas.DataFrame
        The rows of ``metrics`` the cells are the means of.
    evaluation : Evaluation
        What was evaluated for it.
    compare : Table2 or None
        The compare archive's table (its cells are attached to ``cells`` as ``compare``).
    """

    cells: list[Cell]
    source: str
    drivers: tuple[str, ...] | None
    metrics: pd.DataFrame
    selected: pd.DataFrame
    evaluation: Evaluation
    compare: Table2 | None = None


def table2(cfg: Config, archive: Archive, driver: str = "auto", any_config: bool = False,
           compare_archive: Archive | None = None) -> Table2:
    """Table 2 of ``archive``: its complete runs evaluated (what is missing or stale first), those of ``cfg``'s
    configuration (unless ``any_config``) and ``driver``'s source selected, each cell their mean; with
    ``compare_archive``, its cells (driver source ``auto``) attached to each cell.  What ``twomass report``
    prints and writes, and what :meth:`twomass.catalog.Catalog.table` returns."""
    check_driver_choice(driver)
    ev, all_metrics = _evaluated_metrics(archive)
    source, drivers = _drivers_for(driver, all_metrics)
    sel = select_runs(all_metrics, cfg, drivers, any_config)
    cells = comparison_table(sel, cfg.protocol.delay_factors)
    cmp = None
    if compare_archive is not None:
        cmp = table2(cfg, compare_archive, "auto", any_config)
        attach_compare(cells, cmp.cells)
    return Table2(cells=cells, source=source, drivers=drivers, metrics=all_metrics, selected=sel, evaluation=ev, compare=cmp)


def _write_report(cfg: Config, archive: Archive, out: Path, compare_paper: bool, driver: str, any_config: bool, figures: bool,
                  cmp_arch: Archive | None, workers: int | None) -> Report:
    """:func:`build_report` holding the report directory's lock."""
    t2 = table2(cfg, archive, driver, any_config, cmp_arch)
    ev, all_metrics, source, drivers, sel, cells = t2.evaluation, t2.metrics, t2.source, t2.drivers, t2.selected, t2.cells
    missing = missing_cells(cells)
    arch_opt = "" if str(archive.root) == "twomass-archive" else f" --archive {archive.root}"
    cfg_opt = "".join(f" --config {p}" for p in cfg.sources)
    commands = [c.replace("twomass run", f"twomass{cfg_opt} run", 1) + arch_opt for c in fill_commands(missing, cfg.protocol.repetitions)]
    notes = []
    if not all_metrics.empty and sel.empty:
        others = other_configurations(archive, all_metrics, cfg)
        if others:
            listed = "; ".join(f"{o['config_digest']} ({', '.join(o['config_sources']) or 'its --config files unknown'}, "
                               f"{o['runs']} run{'s' if o['runs'] != 1 else ''})" for o in others)
            notes.append(f"this archive's runs of Table 2 were made with other configurations than this one ({cfg.digest()}): "
                         f"{listed}; select one with the --config file(s) it was made with, or all with --any-config")
        elif not all_metrics[all_metrics["protocol"].isin(EXPERIMENTS)].empty:
            notes.append(f"the archive's evaluated runs of this configuration ({cfg.digest()}) are not of driver source "
                         f"'{source}'; choose another with --driver")
    problems = [p for p in ev.skipped if not p["problem"].startswith("status ")]
    label = None
    cmp_ev = None
    cmp_source = None
    cmp_missing: list[tuple[str, str, float]] = []
    cmp_problems: list[dict[str, str]] = []
    cmp_sel = pd.DataFrame()
    cmp_fig = None
    if cmp_arch is not None and t2.compare is not None:
        label = str(cmp_arch.root)
        c2 = t2.compare
        cmp_ev, cmp_metrics, cmp_source, cmp_drivers, cmp_sel, cmp_cells = c2.evaluation, c2.metrics, c2.source, c2.drivers, c2.selected, c2.cells
        cmp_missing = missing_cells(cmp_cells)
        cmp_problems = [p for p in cmp_ev.skipped if not p["problem"].startswith("status ")]
        cmp_fig = (cmp_arch, cmp_metrics, cmp_drivers)
        if cmp_missing:
            notes.append(f"the compare archive {cmp_arch.root} (driver source '{cmp_source}', configuration {cfg.digest()}) has no runs for "
                         + ", ".join(f"{e} {c} {f:g}τn" for e, c, f in cmp_missing))
        if not cmp_metrics.empty and cmp_sel.empty and not cmp_metrics[cmp_metrics["protocol"].isin(EXPERIMENTS)].empty:
            notes.append(f"the compare archive has evaluated runs but none with this configuration ({cfg.digest()}); "
                         "use --any-config or the --config they were made with")
    files: list[Path] = []
    tables = {
        "table.md": render.to_markdown(cells, compare_paper, label),
        "table.tex": render.to_latex(cells, compare_paper, label),
        "table_standalone.tex": render.to_latex_document(cells, compare_paper, label),
        "table.csv": render.to_csv(cells, label),
        "table.json": render.to_json(cells),
    }
    for name, text in tables.items():
        files.append(atomic_write_bytes(out / name, text.encode()))
    figs: list[Path] = []
    shown: list[str] = []
    drawn: Produced | None = None
    if figures:
        time_figs = _run_figure_jobs(cfg, archive, all_metrics, drivers, cmp_fig)
        drawn = produce(design_figure_jobs(cfg) + [f.job for f in time_figs] + _identification_jobs(cfg, archive), out, workers)
        figs = drawn.files
        shown = sorted({r for f in time_figs for r in f.shown()})
    files += figs
    rep = Report(cells=cells, files=[], source=source, missing=missing, commands=commands, problems=problems,
                 evaluation=ev, out_dir=out, archive=archive.root, config_digest=cfg.digest(), notes=notes,
                 compare_paper=compare_paper, compare_archive=None if cmp_arch is None else cmp_arch.root, compare_source=cmp_source,
                 compare_missing=cmp_missing, compare_problems=cmp_problems, compare_evaluation=cmp_ev, drawn=drawn)
    cmp_ids = set(cmp_sel["run_id"]) if not cmp_sel.empty else set()
    if cmp_fig is not None and not cmp_fig[1].empty:
        cmp_ids |= set(cmp_fig[1]["run_id"])
    shown_cmp = [r for r in shown if r in cmp_ids]
    shown = [r for r in shown if r not in cmp_ids]
    md = atomic_write_bytes(out / "index.md", _index_markdown(rep, cfg, tables["table.md"], figs, shown, shown_cmp).encode())
    page = atomic_write_bytes(out / "index.html",
                              _index_html(rep, cfg, cells, compare_paper, figs, shown, sel, shown_cmp, cmp_sel).encode())
    files += [md, page]
    rep.files = [str(p) for p in files]
    return rep


def _identification_jobs(cfg: Config, archive: Archive) -> list[FigureJob]:
    """The u_ss fit, once identification results are in the archive (table ``identify-ku``); none before."""
    try:
        t = archive.read_table("identify-ku")
    except ArchiveError:
        return []
    if t.empty:
        return []
    last = t.sort_values("identified_utc").iloc[-1] if "identified_utc" in t.columns else t.iloc[-1]
    points = json.loads(last["points"]) if isinstance(last.get("points"), str) else []
    coeffs = json.loads(last["u_ss_coeffs"]) if isinstance(last.get("u_ss_coeffs"), str) else None
    if not points or coeffs is None:
        return []
    x1_range_m = (cfg.rig.x1_min_m, cfg.rig.x1_max_m)
    from functools import partial

    from .figures import uss_fit

    key = figure_key("u_ss_fit", {"points": points, "coeffs": coeffs, "x1_range_m": x1_range_m}, ("report/figures.py", "model"))
    return [FigureJob("u_ss_fit", key, partial(uss_fit, points, coeffs, x1_range_m))]  # picklable: drawn in the drawing process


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


def _index_markdown(rep: Report, cfg: Config, table_md: str, figs: Sequence[Path], shown: Sequence[str],
                    shown_cmp: Sequence[str] = ()) -> str:
    cap = _figure_captions()
    lines = [
        "# twomass report",
        "",
        (f"Generated {utc_now('seconds')} by twomass {__version__} from the archive "
        f"`{rep.archive}`; configuration digest `{rep.config_digest}`; runs from driver source **{rep.source}**."),
        "",
        "## Quantitative evaluation",
        "",
    ]
    if rep.compare_archive is not None:
        lines += [(f"Compared with the archive `{rep.compare_archive}` (runs from driver source **{rep.compare_source}**, "
                  f"selected by the same rules): after *vs* its mean, in parentheses the relative difference "
                  f"`{render.REL_DIFF_DEFINITION}`."), ""]
    lines += [
        table_md,
        "Each cell is the mean over the repetitions; `table.json` and `table.csv` list the run ids behind every cell"
        + (" (and behind its compare value)." if rep.compare_archive is not None else "."),
        "",
    ]
    if rep.missing:
        lines += ["**Missing cells.** These commands would fill them:", ""] + [f"    {c}" for c in rep.commands] + [""]
    for n in rep.notes:
        lines += [f"*Note:* {n}", ""]
    if rep.problems:
        lines += ["**Runs skipped as damaged:**", ""] + [f"- `{p['run_id']}`: {p['problem']}" for p in rep.problems] + [""]
    if rep.compare_problems:
        lines += ["**Runs of the compare archive skipped as damaged:**", ""] + [f"- `{p['run_id']}`: {p['problem']}" for p in rep.compare_problems] + [""]
    lines += ["## Figures", ""]
    if rep.compare_archive is not None and shown_cmp:
        lines += [f"Time responses: `{COMPARE_PREFIX.strip()}` (dash-dotted) are the runs of the compare archive `{rep.compare_archive}`.", ""]
    for p in figs:
        if p.suffix == ".png":
            lines += [f"![{cap.get(p.stem, p.stem)}]({p.name})", "", f"*{cap.get(p.stem, p.stem)}* ([PDF]({p.with_suffix('.pdf').name}))", ""]
    if shown:
        lines += ["Runs shown in the time-response figures: " + ", ".join(f"`{r}`" for r in shown), ""]
    if shown_cmp:
        lines += ["Runs of the compare archive shown: " + ", ".join(f"`{r}`" for r in shown_cmp), ""]
    return "\n".join(lines)


def _index_html(rep: Report, cfg: Config, cells: Sequence[Cell], compare_paper: bool, figs: Sequence[Path],
                shown: Sequence[str], sel: pd.DataFrame, shown_cmp: Sequence[str] = (), cmp_sel: pd.DataFrame | None = None) -> str:
    cap = _figure_captions()
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>twomass report</title><style>",
        "body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}",
        "table.cmp{border-collapse:collapse}table.cmp td,table.cmp th{border:1px solid #bbb;padding:3px 8px;text-align:right}",
        "table.cmp td:nth-child(-n+4),table.cmp th:nth-child(-n+4){text-align:left}.missing{color:#999}.paper{color:#666;font-size:85%}",
        ".cmpv{color:#246;font-size:85%}",
        "figure{margin:1.5em 0}img{max-width:100%}code{font-size:90%}table.runs{font-size:80%;border-collapse:collapse}",
        "table.runs td{border-bottom:1px solid #ddd;padding:1px 6px}",
        "</style></head><body>",
        "<h1>twomass report</h1>",
        (f"<p>Generated {esc(utc_now('seconds'))} by twomass {esc(__version__)} from the archive "
        f"<code>{esc(str(rep.archive))}</code>; configuration digest <code>{esc(rep.config_digest)}</code>; "
        f"runs from driver source <b>{esc(rep.source)}</b>. Hover a cell for n, the spread and its run ids.</p>"),
        "<h2>Quantitative evaluation</h2>",
        render.to_html_table(cells, compare_paper, None if rep.compare_archive is None else str(rep.compare_archive)),
        "<p>Green: best, orange: worst of the six cells of each experiment and metric (smaller is better)"
        + ("; in parentheses the paper's measured value." if compare_paper else ".") + "</p>",
    ]
    if rep.compare_archive is not None:
        parts.append(f"<p>Compared with the archive <code>{esc(str(rep.compare_archive))}</code> (runs from driver source "
                     f"<b>{esc(str(rep.compare_source))}</b>, selected by the same rules): after <i>vs</i> its mean, in parentheses "
                     f"the relative difference <code>{esc(render.REL_DIFF_DEFINITION)}</code>; the tooltip lists its runs too.</p>")
    if rep.missing:
        parts.append("<p><b>Missing cells.</b> These commands would fill them:</p><pre>" + esc("\n".join(rep.commands)) + "</pre>")
    for n in rep.notes:
        parts.append(f"<p><i>Note:</i> {esc(n)}</p>")
    if rep.problems:
        items = "".join(f"<li><code>{esc(p['run_id'])}</code>: {esc(p['problem'])}</li>" for p in rep.problems)
        parts.append(f"<p><b>Runs skipped as damaged:</b></p><ul>{items}</ul>")
    if rep.compare_problems:
        parts.append("<p><b>Runs of the compare archive skipped as damaged:</b></p><ul>"
                     + "".join(f"<li><code>{esc(p['run_id'])}</code>: {esc(p['problem'])}</li>" for p in rep.compare_problems) + "</ul>")
    parts.append("<h2>Figures</h2>")
    if rep.compare_archive is not None and shown_cmp:
        parts.append(f"<p>Time responses: <b>{esc(COMPARE_PREFIX.strip())}</b> (dash-dotted) are the runs of the compare archive "
                     f"<code>{esc(str(rep.compare_archive))}</code>.</p>")
    for p in figs:
        if p.suffix == ".png":
            parts.append(f"<figure><img alt='{esc(p.stem)}' src='{render.png_data_uri(p)}'><figcaption>{esc(cap.get(p.stem, p.stem))} "
                         f"(<a href='{esc(p.with_suffix('.pdf').name)}'>PDF</a>)</figcaption></figure>")
    if shown:
        parts.append("<p>Runs shown in the time-response figures: " + ", ".join(f"<code>{esc(r)}</code>" for r in shown) + "</p>")
    if shown_cmp:
        parts.append("<p>Runs of the compare archive shown: " + ", ".join(f"<code>{esc(r)}</code>" for r in shown_cmp) + "</p>")
    if not sel.empty:
        parts.append(_provenance_html("Provenance: the runs behind the table", sel))
    if cmp_sel is not None and not cmp_sel.empty:
        parts.append(_provenance_html(f"Provenance: the runs of the compare archive {rep.compare_archive}", cmp_sel))
    parts.append("</body></html>")
    return "\n".join(parts)


def _provenance_html(title: str, sel: pd.DataFrame) -> str:
    esc = html.escape
    parts = [(f"<h2>{esc(title)}</h2><table class='runs'><tr><th>run id</th><th>experiment</th>"
             "<th>controller</th><th>delay</th><th>rep</th><th>driver</th><th>e_RMS [mm]</th><th>|e_max| [mm]</th><th>|u_max| [V]</th></tr>")]
    r: Any  # an index row (pandas' itertuples)
    for r in sel.sort_values(["protocol", "controller", "delay_factor", "repetition"]).itertuples(index=False):
        parts.append(f"<tr><td><code>{esc(r.run_id)}</code></td><td>{esc(r.protocol)}</td><td>{esc(r.controller)}</td>"
                     f"<td>{r.delay_factor:g}</td><td>{r.repetition}</td><td>{esc(r.driver)}</td><td>{r.e_rms_mm:.4f}</td>"
                     f"<td>{r.e_max_mm:.4f}</td><td>{r.u_max_V:.4f}</td></tr>")
    parts.append("</table>")
    return "\n".join(parts)
