"""The comparison table in every format: terminal (rich), Markdown, LaTeX, CSV, JSON and HTML.

Every function takes ``compare_paper`` (the paper's measured value beside each
cell) and ``compare`` (the label, usually the path, of a compare archive whose
values :func:`twomass.evaluate.table.attach_compare` put into the cells).  With
``compare`` each cell reads ``mean vs compare_mean (rel_diff)`` where
``rel_diff = (mean - compare_mean) / compare_mean``, shown in percent; without
it the output is exactly as before.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..evaluate.metrics import METRICS
from ..evaluate.table import CONTROLLER_ORDER, EXPERIMENTS, METRIC_LABELS, Cell
from ..names import DISPLAY, LATEX

__all__ = [
    "REL_DIFF_DEFINITION",
    "compare_caption",
    "delay_heading",
    "to_csv",
    "to_html_table",
    "to_json",
    "to_latex",
    "to_latex_document",
    "to_markdown",
    "to_rich",
]

EXP_LABELS = {"disturbance": ("Dist. atten.", "disturbance attenuation"), "tracking": ("Ref. track.", "reference tracking")}
CTRL_LABELS = {name: (LATEX[name], DISPLAY[name]) for name in DISPLAY}
"""(LaTeX, text) label of each controller (:mod:`twomass.names`)."""
LATEX_METRICS = {"e_rms_mm": "$e_\\mathrm{RMS}$", "e_max_mm": "$\\left|e_\\mathrm{max}\\right|$", "u_max_V": "$\\left|u_\\mathrm{max}\\right|$"}
MARK_COLORS = {"best": "green", "worst": "orange"}
HTML_COLORS = {"best": "#7fdc7f", "worst": "#ffb347"}
REL_DIFF_DEFINITION = "rel_diff = (mean - compare_mean) / compare_mean"


def _grid(cells: Iterable[Cell]) -> tuple[list[float], dict[tuple[str, str, str, float], Cell]]:
    cells = list(cells)
    delays = sorted({c.delay_factor for c in cells})
    return delays, {(c.experiment, c.controller, c.metric, c.delay_factor): c for c in cells}


def _rows(cells: Iterable[Cell]):
    delays, by = _grid(cells)
    for exp in EXPERIMENTS:
        for ctrl in CONTROLLER_ORDER:
            for metric in METRICS:
                row = [by.get((exp, ctrl, metric, f)) for f in delays]
                if any(c is not None for c in row):
                    yield exp, ctrl, metric, row


def delay_heading(f: float, latex: bool = False) -> str:
    if latex:
        return "$\\tau=\\tau_\\mathrm{n}$" if abs(f - 1) < 1e-12 else f"$\\tau={f:g}\\tau_\\mathrm{{n}}$"
    return "τ = τn" if abs(f - 1) < 1e-12 else f"τ = {f:g}τn"


def _num(v: float | None, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _rel(v: float | None) -> str:
    """A relative difference in percent, signed (``+2.50 %``); ``–`` if there is none."""
    return "–" if v is None else f"{100 * v:+.2f} %"


def _vs(c: Cell) -> str:
    """`` vs 1.234 (+2.50 %)``: the compare archive's mean and the relative difference (plain text)."""
    cv = c.compare
    if cv is None or cv.mean is None:
        return " vs –"
    return f" vs {cv.mean:.3f} ({_rel(cv.rel_diff)})"


def compare_caption(compare: str) -> str:
    """One sentence naming the compare archive and defining the relative difference (plain text)."""
    return (f"Each cell: this archive's mean vs the mean of the compare archive {compare} "
            f"(in parentheses the relative difference (this − compare) / compare, i.e. {REL_DIFF_DEFINITION}; "
            "– where either has no runs).")


def _tex_escape(text: str) -> str:
    rep = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "$": "\\$", "#": "\\#", "_": "\\_", "{": "\\{", "}": "\\}",
           "~": "\\textasciitilde{}", "^": "\\textasciicircum{}"}
    return "".join(rep.get(ch, ch) for ch in text)


def png_data_uri(path: Path) -> str:
    """A PNG file as a ``data:`` URI: an HTML page that embeds its figures is one file, readable anywhere."""
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()


PAPER_LEGEND = "(in parentheses: the paper's measured value, Table 2)"
"""What a value in parentheses is, on every table that shows the paper's values beside this archive's."""


def to_rich(cells: Sequence[Cell], compare_paper: bool = False, compare: str | None = None):
    """A rich Table with the marked cells on green and orange (and, with ``compare``, the compare archive's values)."""
    from rich.table import Table
    from rich.text import Text

    delays, _ = _grid(cells)
    captions = ([compare_caption(compare)] if compare is not None else []) + ([PAPER_LEGEND] if compare_paper else [])
    t = Table(title="Quantitative evaluation (mean over repetitions)", title_justify="left",
              caption="\n".join(captions) or None, caption_justify="left")
    for h in ("exp.", "contr.", "metric", "unit"):
        t.add_column(h)
    for f in delays:
        t.add_column(delay_heading(f), justify="right")
    last = None
    for exp, ctrl, metric, row in _rows(cells):
        label, unit = METRIC_LABELS[metric]
        cols = []
        for c in row:
            if c is None or c.mean is None:
                cell = Text("missing", style="dim")
                if compare is not None and c is not None:
                    cell.append(_vs(c))
                cols.append(cell)
                continue
            paper = "" if not compare_paper or c.paper is None else f" ({'' if compare is None else 'paper '}{c.paper:.3f})"
            txt = f"{c.mean:.3f}" + paper
            style = {"best": "black on green", "worst": "black on dark_orange"}.get(c.mark or "", "")
            cell = Text(txt, style=style)
            if compare is not None:
                cell.append(_vs(c), style="cyan")
            cols.append(cell)
        first = (exp, ctrl) != last
        t.add_row(EXP_LABELS[exp][0] if first and metric == METRICS[0] and ctrl == CONTROLLER_ORDER[0] else "",
                  CTRL_LABELS[ctrl][1] if first else "", label, unit, *cols,
                  end_section=(metric == METRICS[-1]))
        last = (exp, ctrl)
    return t


def to_markdown(cells: Sequence[Cell], compare_paper: bool = False, compare: str | None = None) -> str:
    """A pipe table; best cells carry 🟩 and worst 🟧 (Markdown has no cell colours).

    With ``compare`` every cell reads ``mean vs compare_mean (rel_diff %)``, and a caption line
    defines ``rel_diff = (mean - compare_mean) / compare_mean``."""
    delays, _ = _grid(cells)
    head = ["Exp.", "Contr.", "Metric", "Unit"] + [delay_heading(f) for f in delays]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 4 + ["---:"] * len(delays)) + "|"]
    for exp, ctrl, metric, row in _rows(cells):
        label, unit = METRIC_LABELS[metric]
        vals = []
        for c in row:
            if c is None or c.mean is None:
                vals.append("*missing*" + (_vs(c) if compare is not None and c is not None else ""))
                continue
            v = f"{c.mean:.3f}"
            if compare_paper and c.paper is not None:
                v += f" (paper {c.paper:.3f})"
            v = {"best": f"🟩 **{v}**", "worst": f"🟧 **{v}**"}.get(c.mark or "", v)
            vals.append(v + (_vs(c) if compare is not None else ""))
        lines.append("| " + " | ".join([EXP_LABELS[exp][1], CTRL_LABELS[ctrl][1], label.replace("|", "\\|"), unit, *vals]) + " |")
    lines.append("")
    lines.append("🟩 best and 🟧 worst of the six cells of each experiment and metric (smaller is better).")
    if compare is not None:
        lines.append("")
        lines.append(compare_caption(f"`{compare}`").replace(REL_DIFF_DEFINITION, f"`{REL_DIFF_DEFINITION}`"))
    return "\n".join(lines) + "\n"


def to_latex(cells: Sequence[Cell], compare_paper: bool = False, compare: str | None = None) -> str:
    """The table as the paper sets it: booktabs, ``\\multirow`` + ``\\rotatebox`` experiment labels,
    ``\\colorbox{green}`` / ``\\colorbox{orange}`` marks.  Needs booktabs, multirow, graphicx and xcolor
    (the paper loads xcolor through tikz/todonotes).  With ``compare`` each cell is followed by
    ``vs`` the compare archive's mean and ``(mean - compare_mean) / compare_mean`` in percent, in small type."""
    delays, _ = _grid(cells)
    ncol = 4 + len(delays)
    out = [
        "\\setbox0\\hbox{\\tabular{@{}c}Dist. atten.\\endtabular}",
        "\\setbox1\\hbox{\\tabular{@{}c}Ref. track.\\endtabular}",
        "\\begin{table}[ht]",
        "\t\\centering",
        "\t\\caption{Quantitative evaluation." + ("" if compare is None else
                                                 " After each value $m$, following ``vs'': the mean $m_\\mathrm{c}$ of the compare"
                                                 " archive \\texttt{" + _tex_escape(compare) + "} and, in parentheses, the relative"
                                                 " difference $(m - m_\\mathrm{c})/m_\\mathrm{c}$.") + "}",
        "\t\\label{tab:results-disturbance}",
        "\t\\setlength{\\tabcolsep}{4pt}",
        "\t\\begin{tabular}{llll" + "c" * len(delays) + "}",
        "\t\t\\toprule",
        "\t\t\\textbf{Exp.} & \\textbf{Contr.} & \\textbf{Metric} & \\textbf{Unit} & "
        + " & ".join(delay_heading(f, latex=True) for f in delays) + "\\\\",
        "\t\t\\midrule",
    ]
    rows = list(_rows(cells))
    for i, (exp, ctrl, metric, row) in enumerate(rows):
        _label, unit = METRIC_LABELS[metric]
        n_exp = sum(1 for r in rows if r[0] == exp)
        first_of_exp = i == 0 or rows[i - 1][0] != exp
        first_of_ctrl = first_of_exp or rows[i - 1][1] != ctrl
        box = "0" if exp == "disturbance" else "1"
        c0 = f"\\multirow{{{n_exp}}}{{*}}{{\\rotatebox{{90}}{{\\usebox{box}}}}}" if first_of_exp else ""
        c1 = CTRL_LABELS[ctrl][0] if first_of_ctrl else ""
        vals = []
        for c in row:
            if c is None or c.mean is None:
                vals.append("--" + (_tex_vs(c) if compare is not None and c is not None else ""))
                continue
            v = f"${c.mean:.3f}$"
            if c.mark:
                v = f"\\colorbox{{{MARK_COLORS[c.mark]}}}{{{v}}}"
            if compare_paper and c.paper is not None:
                v += f"~{{\\scriptsize({'' if compare is None else 'paper '}{c.paper:.3f})}}"
            if compare is not None:
                v += _tex_vs(c)
            vals.append(v)
        out.append("\t\t" + " & ".join([c0, c1, LATEX_METRICS[metric], unit, *vals]) + "\\\\")
        last_of_ctrl = i + 1 == len(rows) or rows[i + 1][:2] != (exp, ctrl)
        last_of_exp = i + 1 == len(rows) or rows[i + 1][0] != exp
        if last_of_exp and i + 1 < len(rows):
            out.append("\t\t\\midrule")
        elif last_of_ctrl and not last_of_exp:
            out.append(f"\t\t\\cmidrule{{2-{ncol}}}")
    out += ["\t\t\\bottomrule", "\t\\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


def _tex_vs(c: Cell) -> str:
    cv = c.compare
    if cv is None or cv.mean is None:
        return "~{\\scriptsize vs --}"
    rel = "--" if cv.rel_diff is None else f"${100 * cv.rel_diff:+.2f}\\,\\%$"
    return f"~{{\\scriptsize vs ${cv.mean:.3f}$ ({rel})}}"


def to_latex_document(cells: Sequence[Cell], compare_paper: bool = False, compare: str | None = None) -> str:
    """A compilable document around :func:`to_latex` (``pdflatex table_standalone.tex``)."""
    return ("\\documentclass{article}\n\\usepackage{booktabs}\n\\usepackage{multirow}\n\\usepackage{graphicx}\n"
            "\\usepackage{xcolor}\n\\begin{document}\n" + to_latex(cells, compare_paper, compare) + "\\end{document}\n")


def to_csv(cells: Sequence[Cell], compare: str | None = None) -> str:
    """One row per cell, full precision.  With ``compare`` five more columns: ``compare_mean``, ``compare_std``,
    ``compare_n``, ``compare_rel_diff`` (= (mean - compare_mean) / compare_mean) and ``compare_run_ids``."""
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["experiment", "controller", "metric", "unit", "delay_factor", "mean", "std", "n", "mark", "paper", "run_ids"]
    if compare is not None:
        head += ["compare_mean", "compare_std", "compare_n", "compare_rel_diff", "compare_run_ids"]
    w.writerow(head)
    for c in cells:
        row = [c.experiment, c.controller, c.metric, METRIC_LABELS[c.metric][1], c.delay_factor,
               "" if c.mean is None else repr(c.mean), "" if c.std is None else repr(c.std), c.n, c.mark or "",
               "" if c.paper is None else c.paper, ";".join(c.run_ids)]
        if compare is not None:
            cv = c.compare
            row += ["", "", 0, "", ""] if cv is None else [
                "" if cv.mean is None else repr(cv.mean), "" if cv.std is None else repr(cv.std), cv.n,
                "" if cv.rel_diff is None else repr(cv.rel_diff), ";".join(cv.run_ids)]
        w.writerow(row)
    return buf.getvalue()


def to_json(cells: Sequence[Cell]) -> str:
    """The cells as a JSON list; a cell with a compare archive attached carries
    ``"compare": {"mean", "n", "rel_diff", "std", "run_ids"}`` with ``rel_diff = (mean - compare.mean) / compare.mean``."""
    return json.dumps([c.to_dict() for c in cells], indent=1)


def to_html_table(cells: Sequence[Cell], compare_paper: bool = False, compare: str | None = None) -> str:
    """An HTML table; every cell's tooltip lists n, the spread and the run ids behind it (and, with
    ``compare``, those of the compare archive, whose mean and relative difference follow each value)."""
    delays, _ = _grid(cells)
    h = ['<table class="cmp"><thead><tr><th>Exp.</th><th>Contr.</th><th>Metric</th><th>Unit</th>']
    h += [f"<th>{html.escape(delay_heading(f))}</th>" for f in delays]
    h.append("</tr></thead><tbody>")
    for exp, ctrl, metric, row in _rows(cells):
        label, unit = METRIC_LABELS[metric]
        tds = []
        for c in row:
            vs, ctip = "", ""
            if compare is not None and c is not None:
                vs = f' <span class="cmpv">{html.escape(_vs(c).strip())}</span>'
                cv = c.compare
                if cv is not None and cv.n:
                    ctip = f"; compare archive: n = {cv.n}, std = {_num(cv.std, 4)}, runs: " + ", ".join(cv.run_ids)
                else:
                    ctip = "; compare archive: no runs"
            if c is None or c.mean is None:
                tip = f' title="{html.escape(ctip[2:])}"' if ctip else ""
                tds.append(f'<td class="missing"{tip}>missing{vs}</td>')
                continue
            tip = f"n = {c.n}, std = {_num(c.std, 4)}; runs: " + ", ".join(c.run_ids) + ctip
            style = f' style="background:{HTML_COLORS[c.mark]}"' if c.mark else ""
            paper = (f' <span class="paper">({"" if compare is None else "paper "}{c.paper:.3f})</span>'
                     if compare_paper and c.paper is not None else "")
            tds.append(f'<td{style} title="{html.escape(tip)}">{c.mean:.3f}{paper}{vs}</td>')
        h.append(f"<tr><td>{html.escape(EXP_LABELS[exp][1])}</td><td>{html.escape(CTRL_LABELS[ctrl][1])}</td>"
                 f"<td>{html.escape(label)}</td><td>{unit}</td>{''.join(tds)}</tr>")
    h.append("</tbody></table>")
    return "\n".join(h)
