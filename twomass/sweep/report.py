"""The sweep's report: figures (PNG, PDF) and tables (csv, md, json, html) next to its results.

Per protocol and controller, against the delay factor: the median and the
5-95 % band of e_RMS and |e_max| over the draws, the probability of
instability (the share of draws whose verdict is not ``stable``), and the
**stability boundary**: the largest delay factor of the grid up to which, at
every grid point, at least 95 % of the draws are stable (None when already the
smallest factor fails).  Beside it the linear predictions of
:mod:`twomass.sweep.linear`.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..files import atomic_write, atomic_write_bytes
from ..names import LABELS
from ..report.render import png_data_uri
from .spec import SweepSpec

__all__ = ["STABLE_SHARE", "boundaries", "build_report", "summary_table"]

STABLE_SHARE = 0.95
"""A grid point is stable when at least this share of its draws is."""


def summary_table(points: pd.DataFrame) -> pd.DataFrame:
    """One row per (protocol, controller, delay factor): counts, share stable, e_RMS and |e_max| percentiles."""
    rows = []
    for (proto, ctrl, f), g in points.groupby(["protocol", "controller", "delay_factor"], sort=True):
        er, em = g["e_rms_mm"].to_numpy(), g["e_max_mm"].to_numpy()
        rows.append({
            "protocol": proto, "controller": ctrl, "delay_factor": float(f),  # type: ignore[arg-type]  # a float column
            "draws": len(g),
            "stable": int(g["stable"].sum()), "stable_share": float(g["stable"].mean()),
            "p_unstable": float(1.0 - g["stable"].mean()), "watchdog": int((g["status"] == "watchdog").sum()),
            "diverged": int((g["status"] == "diverged").sum()),
            "e_rms_p5_mm": float(np.nanpercentile(er, 5)), "e_rms_median_mm": float(np.nanmedian(er)),
            "e_rms_p95_mm": float(np.nanpercentile(er, 95)),
            "e_max_p5_mm": float(np.nanpercentile(em, 5)), "e_max_median_mm": float(np.nanmedian(em)),
            "e_max_p95_mm": float(np.nanpercentile(em, 95)),
        })
    return pd.DataFrame(rows)


def boundaries(summary: pd.DataFrame) -> dict[str, dict[str, dict[str, Any]]]:
    """``{protocol: {controller: {"boundary": f or None, "censored": "above"|"below"|None}}}``.

    ``censored = "above"``: every grid point is stable (the boundary lies beyond the grid);
    ``"below"``: already the smallest factor is not.
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (proto, ctrl), group in summary.groupby(["protocol", "controller"], sort=False):
        g = group.sort_values("delay_factor")
        ok = (g["stable_share"] >= STABLE_SHARE - 1e-12).to_numpy()
        f = g["delay_factor"].to_numpy()
        entry: dict[str, Any]
        if not ok[0]:
            entry = {"boundary": None, "censored": "below"}
        elif ok.all():
            entry = {"boundary": float(f[-1]), "censored": "above"}
        else:
            entry = {"boundary": float(f[int(np.argmin(ok)) - 1]), "censored": None}
        out.setdefault(str(proto), {})[str(ctrl)] = entry
    return out


def _figures(summary: pd.DataFrame, bounds: Mapping[str, Any], linear: Mapping[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..report.figures import COLORS as colors

    labels = LABELS
    files: list[Path] = []
    for key, gp in summary.groupby("protocol", sort=False):
        proto = str(key)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        for ctrl, group in gp.groupby("controller", sort=False):
            g = group.sort_values("delay_factor")
            c = colors.get(str(ctrl))
            for ax, m in zip(axes, ("e_rms", "e_max"), strict=True):
                ax.fill_between(g["delay_factor"], g[f"{m}_p5_mm"], g[f"{m}_p95_mm"], color=c, alpha=0.2, lw=0)
                ax.plot(g["delay_factor"], g[f"{m}_median_mm"], color=c, label=f"{labels.get(str(ctrl), str(ctrl))} median, 5-95 %")
        for ax, title in zip(axes, ("e_RMS [mm]", "|e_max| [mm]"), strict=True):
            ax.set_xlabel("delay factor tau / tau_n")
            ax.set_ylabel(title)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle(f"{proto}: errors against the delay")
        files += _save(fig, out / f"{proto}_errors")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(6.5, 4), constrained_layout=True)
        for ctrl, group in gp.groupby("controller", sort=False):
            g = group.sort_values("delay_factor")
            c = colors.get(str(ctrl))
            ax.plot(g["delay_factor"], g["p_unstable"], "o-", ms=3, color=c, label=f"{labels.get(str(ctrl), str(ctrl))}")
            b = bounds[str(proto)][str(ctrl)]["boundary"]
            if b is not None:
                ax.axvline(b, color=c, ls="-", lw=0.8, alpha=0.7)
            lin = linear.get(str(ctrl), {})
            if lin.get("design") is not None:
                ax.axvline(lin["design"], color=c, ls="--", lw=1, label=f"{labels.get(str(ctrl), str(ctrl))} linear (design model)")
            tw = lin.get("twin", {}).get(str(proto))
            if tw is not None:
                ax.axvline(tw, color=c, ls=":", lw=1, label=f"{labels.get(str(ctrl), str(ctrl))} linear (twin at set point)")
        ax.axhline(1 - STABLE_SHARE, color="k", lw=0.6, ls="-.")
        ax.set_xlabel("delay factor tau / tau_n")
        ax.set_ylabel("probability of instability")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{proto}: instability (solid: boundary, >= 95 % stable)")
        files += _save(fig, out / f"{proto}_instability")
        plt.close(fig)
    return files


def _save(fig: Any, stem: Path) -> list[Path]:
    files = []
    for ext in ("png", "pdf"):
        path = stem.with_suffix("." + ext)

        def write(p: Path, e: str = ext) -> None:
            fig.savefig(p, format=e, dpi=130)

        atomic_write(path, write)
        files.append(path)
    return files


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines)


def _html_table(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>" for row in df.itertuples(index=False))
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def build_report(spec: SweepSpec, points: pd.DataFrame, linear: Mapping[str, Any], out: Path,
                 criterion_text: str) -> dict[str, Any]:
    """Write the report into ``out``; returns ``{"boundaries", "summary", "files"}``.

    Parameters
    ----------
    linear : mapping
        Per controller: ``{"design": f, "design_dm_s": s, "twin": {protocol: f}, "twin_dm_s": {protocol: s}}``.
    criterion_text : str
        The stability criterion in words (written into the report).
    """
    out.mkdir(parents=True, exist_ok=True)
    summary = summary_table(points)
    raw = boundaries(summary)
    bounds = {p: {c: raw[p][c] for c in spec.controllers if c in raw[p]} for p in spec.protocols if p in raw}  # the spec's order
    files = _figures(summary, bounds, linear, out)
    brows = []
    for proto, per in bounds.items():
        for ctrl, b in per.items():
            lin = linear.get(ctrl, {})
            brows.append({"protocol": proto, "controller": ctrl, "boundary": b["boundary"], "censored": b["censored"] or "",
                          "linear_design": lin.get("design"), "linear_twin": lin.get("twin", {}).get(proto),
                          "boundary_vs_design": (b["boundary"] / lin["design"] - 1.0) if b["boundary"] and lin.get("design") else None})
    bdf = pd.DataFrame(brows)
    for name, df in (("summary.csv", summary), ("boundary.csv", bdf)):
        path = out / name
        atomic_write_bytes(path, df.to_csv(index=False).encode())
        files.append(path)
    doc = {"sweep": spec.name, "spec": spec.to_dict(), "criterion": criterion_text, "boundaries": bounds, "linear": linear,
           "summary": json.loads(summary.to_json(orient="records"))}
    path = out / "report.json"
    atomic_write_bytes(path, json.dumps(doc, indent=1).encode())
    files.append(path)
    figs = [p for p in files if p.suffix == ".png"]
    md = [f"# Sweep `{spec.name}`", "",
          (f"{spec.n_points} runs: {', '.join(spec.controllers)} x {', '.join(spec.protocols)} x {len(spec.delay_factors)} delay "
           f"factors ({min(spec.delay_factors):g}..{max(spec.delay_factors):g}) x {spec.draws} draws (draw 0 nominal), seed {spec.seed}."),
          "", "Uncertainty of the twin's truth: " + (", ".join(f"{u.key} {u.dist} {u.spread:g}" for u in spec.uncertainty) or "none") + ".",
          "", "## Stability criterion", "", criterion_text, "",
          f"## Stability boundary (largest delay factor up to which >= {STABLE_SHARE:.0%} of the draws are stable at every grid point)",
          "", _md_table(bdf), "", "## Figures", ""]
    md += [f"![{p.stem}]({p.name})" for p in figs]
    md += ["", "## Per grid point", "", _md_table(summary), ""]
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(md).encode())
    files.append(path)
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>sweep {html.escape(spec.name)}</title>"
            "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;font-size:12px}"
            "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}</style></head><body>"
            f"<h1>Sweep {html.escape(spec.name)}</h1><p>{spec.n_points} runs.</p><h2>Stability criterion</h2>"
            f"<p>{html.escape(criterion_text)}</p><h2>Stability boundary</h2>{_html_table(bdf)}<h2>Figures</h2>"
            + "".join(f"<p><img alt='{html.escape(p.stem)}' src='{png_data_uri(p)}' style='max-width:100%'></p>" for p in figs)
            + f"<h2>Per grid point</h2>{_html_table(summary)}</body></html>")
    path = out / "report.html"
    atomic_write_bytes(path, page.encode())
    files.append(path)
    return {"boundaries": bounds, "summary": summary, "files": [str(p) for p in files]}
