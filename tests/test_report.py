"""Evaluate and report: metrics, cells, marks, the LaTeX table, figures, missing and damaged runs."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from twomass.archive import open_archive
from twomass.campaign import run_campaign
from twomass.config import load_config
from twomass.engine import RunSummary
from twomass.evaluate.evaluation import evaluate_archive, metrics_table
from twomass.evaluate.metrics import run_metrics
from twomass.evaluate.table import comparison_table, fill_commands, missing_cells
from twomass.report.build import build_report
from twomass.report.render import to_latex, to_latex_document, to_markdown

from .conftest import make_context, short_protocol

SMALL = short_protocol(4.0, disturbance_start_s=1.0, repetitions=1)


@pytest.fixture(scope="module")
def small_cfg():
    return load_config(overrides=SMALL)


@pytest.fixture(scope="module")
def campaign_archive(tmp_path_factory, small_cfg):
    root = tmp_path_factory.mktemp("camp") / "archive"
    res = run_campaign(small_cfg, make_context(root, workers=2))
    assert len(res) == 12 and all(isinstance(r, RunSummary) for r in res)
    return root


def _copy(root, tmp_path):
    dst = tmp_path / "archive"
    shutil.copytree(root, dst)
    return open_archive(dst)


# ------------------------------------------------------------------ metrics
def test_metrics_against_hand_computed_arrays():
    t = np.arange(6) * 0.5
    r = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 1.0]) * 1e-3
    y = np.array([5.0, 0.0, 2.0, 1.0, 0.0, 9.0]) * 1e-3
    u = np.array([9.0, 1.0, -3.0, 2.0, 0.5, 7.0])
    m = run_metrics(t, r, y, u, 0.5, 2.5)  # samples 1..4: e = 0, -1, 0, 1 mm
    assert m.n == 4
    assert m.e_rms_mm == pytest.approx(np.sqrt(2 / 4))
    assert m.e_max_mm == pytest.approx(1.0)
    assert m.u_max_V == pytest.approx(3.0)  # |u_max| uses the absolute value


def test_evaluate_is_idempotent_and_incremental(campaign_archive, tmp_path, small_cfg):
    a = _copy(campaign_archive, tmp_path)
    first = evaluate_archive(a)
    assert len(first.evaluated) == 12 and first.skipped == []
    again = evaluate_archive(a)
    assert again.evaluated == [] and len(again.up_to_date) == 12
    table = metrics_table(a)
    # the stored values equal a recomputation from the samples
    row = table.iloc[0]
    s = a.samples(row["run_id"])
    idx = a.row(row["run_id"])
    m = run_metrics(s["t_s"], s["r_m"], s["y_m"], s["u_V"], idx["eval_start_s"], idx["eval_stop_s"])
    assert row["e_rms_mm"] == pytest.approx(m.e_rms_mm, rel=1e-12)
    # a new run is the only one evaluated next time
    from twomass.design import build_controller
    from twomass.drivers.sim import SimDriver
    from twomass.engine import execute
    from twomass.experiments import tracking_plan

    s = execute(tracking_plan(small_cfg, build_controller(small_cfg, "fo"), 1.0, 2, 2), SimDriver(small_cfg), a, small_cfg)
    third = evaluate_archive(a)
    assert third.evaluated == [s.run_id]


# ------------------------------------------------------------------ the table
def _synthetic_metrics() -> pd.DataFrame:
    rows = []
    rng = np.random.default_rng(0)
    for proto in ("disturbance", "tracking"):
        for ctrl in ("fo", "hinf"):
            for f in (0.9, 1.0, 1.1):
                for rep in (1, 2, 3):
                    rows.append({"run_id": f"{proto}-{ctrl}-{f}-{rep}", "protocol": proto, "controller": ctrl, "delay_factor": f,
                                 "repetition": rep, "e_rms_mm": rng.random(), "e_max_mm": rng.random(), "u_max_V": rng.random()})
    rows.append({"run_id": "identify", "protocol": "identify-ku", "controller": "fo", "delay_factor": 1.0, "repetition": 1,
                 "e_rms_mm": 99.0, "e_max_mm": 99.0, "u_max_V": 99.0})
    return pd.DataFrame(rows)


def test_each_cell_is_the_mean_of_exactly_its_runs():
    m = _synthetic_metrics()
    cells = comparison_table(m, (0.9, 1.0, 1.1))
    assert len(cells) == 2 * 2 * 3 * 3
    for c in cells:
        sel = m[(m.protocol == c.experiment) & (m.controller == c.controller) & (m.delay_factor == c.delay_factor)]
        assert c.n == 3
        assert c.mean == pytest.approx(sel[c.metric].mean())
        assert c.std == pytest.approx(sel[c.metric].std(ddof=1))
        assert c.run_ids == sorted(sel.run_id)
        assert all("identify" not in r for r in c.run_ids)


def test_best_and_worst_marks_per_experiment_and_metric():
    m = _synthetic_metrics()
    cells = comparison_table(m, (0.9, 1.0, 1.1))
    for exp in ("disturbance", "tracking"):
        for metric in ("e_rms_mm", "e_max_mm", "u_max_V"):
            group = [c for c in cells if c.experiment == exp and c.metric == metric]
            assert len(group) == 6
            means = [c.mean for c in group]
            best = [c for c in group if c.mark == "best"]
            worst = [c for c in group if c.mark == "worst"]
            assert len(best) == 1 and best[0].mean == min(means)
            assert len(worst) == 1 and worst[0].mean == max(means)
            assert sum(c.mark is None for c in group) == 4


def test_paper_values_are_attached():
    cells = comparison_table(_synthetic_metrics(), (0.9, 1.0, 1.1))
    c = next(c for c in cells if (c.experiment, c.controller, c.metric, c.delay_factor) == ("tracking", "fo", "e_rms_mm", 1.1))
    assert c.paper == 0.221
    c = next(c for c in cells if (c.experiment, c.controller, c.metric, c.delay_factor) == ("disturbance", "hinf", "u_max_V", 0.9))
    assert c.paper == 4.942


def test_the_terminal_table_says_what_the_value_in_parentheses_is():
    """``report --compare-paper`` printed ``1.684 (1.624)`` with no word on what the second number is."""
    from rich.console import Console

    from twomass.report.render import PAPER_LEGEND, to_rich

    cells = comparison_table(_synthetic_metrics(), (0.9, 1.0, 1.1))
    for compare_paper in (True, False):
        con = Console(record=True, width=200)
        con.print(to_rich(cells, compare_paper=compare_paper))
        text = con.export_text()
        assert (PAPER_LEGEND in text) == compare_paper and ("(0.221)" in text) == compare_paper


def test_latex_table_structure():
    tex = to_latex(comparison_table(_synthetic_metrics(), (0.9, 1.0, 1.1)), compare_paper=True)
    body = tex[tex.index("\\midrule"):tex.index("\\bottomrule")]
    rows = [ln for ln in body.splitlines() if ln.strip().endswith("\\\\")]
    assert len(rows) == 12
    assert all(ln.count("&") == 6 for ln in rows)
    assert tex.count("\\multirow{6}{*}{\\rotatebox{90}") == 2
    assert tex.count("\\colorbox{green}") == 6 and tex.count("\\colorbox{orange}") == 6
    assert tex.count("\\cmidrule{2-7}") == 2
    for env in ("table", "tabular"):
        assert tex.count(f"\\begin{{{env}}}") == tex.count(f"\\end{{{env}}}") == 1
    assert tex.count("{") == tex.count("}")
    assert "\\toprule" in tex and "\\bottomrule" in tex
    assert "$\\tau=\\tau_\\mathrm{n}$" in tex and "$\\tau=0.9\\tau_\\mathrm{n}$" in tex


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="pdflatex not installed")
def test_latex_table_compiles(tmp_path):
    f = tmp_path / "t.tex"
    f.write_text(to_latex_document(comparison_table(_synthetic_metrics(), (0.9, 1.0, 1.1))))
    res = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", f.name], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-2000:]


def test_markdown_marks_and_missing():
    m = _synthetic_metrics()
    m = m[~((m.protocol == "tracking") & (m.controller == "fo") & (m.delay_factor == 1.1))]
    cells = comparison_table(m, (0.9, 1.0, 1.1))
    md = to_markdown(cells)
    assert md.count("🟩") == 6 + 1 and md.count("🟧") == 6 + 1  # six marks + the legend
    assert md.count("*missing*") == 3
    miss = missing_cells(cells)
    assert miss == [("tracking", "fo", 1.1)]
    assert fill_commands(miss, 3) == ["twomass run tracking --controller fo --delay 1.1 --reps 3"]


# ------------------------------------------------------------------ the report
def _not_blank(png) -> bool:
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    return img.std() > 0.02


def test_report_writes_every_file(campaign_archive, tmp_path, small_cfg, cli):
    a = _copy(campaign_archive, tmp_path)
    rep = build_report(small_cfg, a, tmp_path / "rep", compare_paper=True)
    names = {p.rsplit("/", 1)[-1] for p in rep.files}
    for stem in ("bode_open_loop", "feedforward_magnitude", "disturbance_sensitivity", "disturbance_response",
                 "setpoint_response", "setpoint_control"):
        assert f"{stem}.png" in names and f"{stem}.pdf" in names
        assert _not_blank(tmp_path / "rep" / f"{stem}.png"), stem
        assert (tmp_path / "rep" / f"{stem}.pdf").read_bytes()[:4] == b"%PDF"
    for f in ("table.md", "table.tex", "table_standalone.tex", "table.csv", "table.json", "index.md", "index.html"):
        assert f in names
    assert rep.missing == [] and rep.problems == []
    html = (tmp_path / "rep" / "index.html").read_text()
    assert html.count("data:image/png;base64,") == 6  # self-contained
    for c in rep.cells:
        assert c.n == 1 and len(c.run_ids) == 1
        assert c.run_ids[0] in html  # every number traceable from the page
    tab = pd.read_csv(tmp_path / "rep" / "table.csv")
    assert len(tab) == 36 and set(tab["mark"].dropna()) == {"best", "worst"}


def test_report_json_shape(campaign_archive, tmp_path, cli):
    a = _copy(campaign_archive, tmp_path)
    f = tmp_path / "small.toml"
    f.write_text("[protocol]\nrepetitions = 1\n[protocol.tracking]\nhorizon_s = 4.0\n[protocol.disturbance]\nstart_s = 1.0\nhorizon_s = 4.0\n")
    code, out, err = cli("--config", f, "report", "--archive", a.root, "--out", tmp_path / "r", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert len(doc["cells"]) == 36 and doc["files"]
    c = doc["cells"][0]
    assert set(c) >= {"experiment", "controller", "metric", "delay_factor", "mean", "n", "run_ids", "mark"}
    assert c["experiment"] in ("disturbance", "tracking") and c["controller"] in ("fo", "hinf")
    assert c["metric"] in ("e_rms_mm", "e_max_mm", "u_max_V") and c["mark"] in ("best", "worst", None)


def test_report_with_missing_cells_says_which(campaign_archive, tmp_path, small_cfg, cli):
    a = _copy(campaign_archive, tmp_path)
    # drop the FO tracking runs at 1.1 tau_n from the index: the report must name what is missing
    idx = a.index()
    keep = idx[~((idx.protocol == "tracking") & (idx.controller == "fo") & np.isclose(idx.delay_factor, 1.1))]
    keep.to_parquet(a.index_path, index=False)
    rep = build_report(small_cfg, a, tmp_path / "rep", figures=False)
    assert rep.missing == [("tracking", "fo", 1.1)]
    assert any("twomass run tracking --controller fo --delay 1.1" in c for c in rep.commands)
    md = (tmp_path / "rep" / "index.md").read_text()
    assert "Missing cells" in md and "--delay 1.1" in md
    assert [c.mean for c in rep.cells if c.n == 0 and c.experiment == "tracking"] == [None, None, None]


def test_report_skips_a_corrupt_run(campaign_archive, tmp_path, small_cfg):
    a = _copy(campaign_archive, tmp_path)
    victim = a.runs(protocol="disturbance", controller="hinf", delay_factor=1.0).iloc[0]["run_id"]
    p = a.mcap_path(victim)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    rep = build_report(small_cfg, a, tmp_path / "rep", figures=False)
    assert [q["run_id"] for q in rep.problems] == [victim]
    cell = next(c for c in rep.cells if (c.experiment, c.controller, c.delay_factor, c.metric) == ("disturbance", "hinf", 1.0, "e_rms_mm"))
    assert cell.n == 0 and victim not in cell.run_ids
    assert ("disturbance", "hinf", 1.0) in rep.missing
    assert len([c for c in rep.cells if c.n == 1]) == 33


def test_evaluate_cli(campaign_archive, tmp_path, cli):
    a = _copy(campaign_archive, tmp_path)
    code, out, _ = cli("evaluate", "--all", "--archive", a.root, "--json")
    assert code == 0 and len(json.loads(out)["evaluated"]) == 12
    code, out, _ = cli("evaluate", "--all", "--archive", a.root, "--json")
    assert json.loads(out)["evaluated"] == []
    rid = a.index().iloc[0]["run_id"]
    code, out, _ = cli("evaluate", rid, "--force", "--archive", a.root, "--json")
    assert json.loads(out)["evaluated"] == [rid]
    code, _, err = cli("evaluate", "20261213T000000000000Z-tracking-fo-d1.000-r1-abcdef", "--archive", a.root)
    assert code == 2 and err.startswith("error: no run")


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_report_draws_the_uss_fit_once_identified(tmp_path, small_cfg):
    from twomass.identify import identify_ku

    a = open_archive(tmp_path / "a", create=True)
    res = identify_ku(small_cfg, make_context(a), grid_mm=(4.0, 16.0, 6.0))
    stored = a.read_table("identify-ku")
    assert len(stored) == 1 and json.loads(stored.iloc[0]["u_ss_coeffs"]) == pytest.approx(list(res.fit.coeffs))
    rep = build_report(small_cfg, a, tmp_path / "rep")
    png = tmp_path / "rep" / "u_ss_fit.png"
    assert str(png) in rep.files and _not_blank(png)


def test_run_missing_fills_exactly_the_missing_cells(campaign_archive, tmp_path, cli):
    a = _copy(campaign_archive, tmp_path)
    idx = a.index()
    gone = idx[(idx.protocol == "disturbance") & (idx.controller == "fo") & np.isclose(idx.delay_factor, 0.9)]
    idx.drop(gone.index).to_parquet(a.index_path, index=False)
    f = tmp_path / "small.toml"
    f.write_text("[protocol]\nrepetitions = 1\n[protocol.tracking]\nhorizon_s = 4.0\n[protocol.disturbance]\nstart_s = 1.0\nhorizon_s = 4.0\n")
    code, out, err = cli("--config", f, "report", "--archive", a.root, "--out", tmp_path / "r", "--run-missing", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["missing"] == []
    after = open_archive(a.root).index()
    assert len(after) == len(idx)  # one run made, for the one missing cell
    new = set(after.run_id) - set(idx.run_id)
    assert len(new) == 1 and after[after.run_id.isin(new)].iloc[0]["protocol"] == "disturbance"


def test_measured_and_simulated_runs_are_overlaid(campaign_archive, tmp_path, small_cfg):
    """An imported measurement of an experiment is drawn as 'M.' beside the simulated 'S.' run."""
    from twomass.archive.exchange import export_run, import_measurement
    from twomass.report.build import _run_figures

    a = _copy(campaign_archive, tmp_path)
    sim = a.runs(protocol="tracking", controller="hinf", delay_factor=1.0).iloc[0]["run_id"]
    csv = export_run(a, sim, "csv", tmp_path / "measured.csv")
    row = import_measurement(a, csv, "tracking", "hinf", 1.0, eval_window_s=(1.0, 5.0))
    evaluate_archive(a)
    _files, shown = _run_figures(small_cfg, a, metrics_table(a), None, tmp_path / "figs")
    assert row["run_id"] in shown and sim in shown
    rep = build_report(small_cfg, a, tmp_path / "rep", figures=False)
    assert rep.source == "measured"  # the table prefers measured runs when there are any
    cell = next(c for c in rep.cells if (c.experiment, c.controller, c.delay_factor, c.metric) == ("tracking", "hinf", 1.0, "e_rms_mm"))
    assert cell.run_ids == [row["run_id"]]
