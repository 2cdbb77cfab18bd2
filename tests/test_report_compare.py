"""``twomass report --compare-archive``: a second archive's cells beside every cell, in every format and figure."""

from __future__ import annotations

import hashlib
import html
import json
import shutil

import numpy as np
import pandas as pd
import pytest

from twomass.archive import open_archive
from twomass.campaign import run_campaign
from twomass.cli.common import jsonable
from twomass.config import dumps_toml, load_config
from twomass.engine import RunSummary
from twomass.errors import ArchiveError, InputError
from twomass.report.build import build_report
from twomass.report.render import REL_DIFF_DEFINITION

from .conftest import assert_one_line_error, make_context, run_twomass, short_protocol

# one delay, one repetition, short horizons: 4 runs per archive
PROTO = short_protocol(4.0, disturbance_start_s=1.0, repetitions=1, delay_factors=[1.0])["protocol"]
SMALL_TOML = dumps_toml({"protocol": PROTO})
FIGURES = ("disturbance_response", "setpoint_response", "setpoint_control")


@pytest.fixture(scope="module")
def small_cfg():
    return load_config(overrides={"protocol": PROTO})


@pytest.fixture(scope="module")
def archives(tmp_path_factory, small_cfg):
    """Two archives of the same configuration (digest); the second with another base seed, so its cells differ."""
    other_cfg = load_config(overrides={"protocol": {**PROTO, "seed": 7}})
    assert other_cfg.digest() == small_cfg.digest()  # the seed is in the plan key, not in the digest
    base = tmp_path_factory.mktemp("cmp")
    a, b = base / "measured", base / "predicted"
    for root, cfg in ((a, small_cfg), (b, other_cfg)):
        res = run_campaign(cfg, make_context(root, workers=2))
        assert len(res) == 4 and all(isinstance(r, RunSummary) for r in res)
    return a, b


def _digests(root, sub):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((root / sub).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def report(archives, small_cfg, tmp_path_factory):
    """The report of 'measured' beside 'predicted' (with the paper's values as well), and what 'predicted' held before."""
    a, b = archives
    before = {sub: _digests(b, sub) for sub in ("runs", "samples")}
    before["index"] = hashlib.sha256((b / "index" / "runs.parquet").read_bytes()).hexdigest()
    out = tmp_path_factory.mktemp("rep") / "rep"
    rep = build_report(small_cfg, open_archive(a), out, compare_paper=True, compare_archive=b)
    doc = json.loads(json.dumps(jsonable(rep.to_dict()), allow_nan=False))
    return rep, doc, out, before


def _expected(root, cfg, cell):
    """The cell's mean and n recomputed from an archive's metrics parquet."""
    m = pd.read_parquet(root / "index" / "metrics.parquet")
    m = m[(m.protocol == cell["experiment"]) & (m.controller == cell["controller"]) & np.isclose(m.delay_factor, cell["delay_factor"])
          & (m.driver == "sim") & (m.config_digest == cfg.digest())]
    return float(m[cell["metric"]].mean()), len(m), sorted(m.run_id)


# ------------------------------------------------------------------ the numbers
def test_every_json_cell_has_the_compare_archive_beside_it(report, archives, small_cfg):
    _, doc, out, _ = report
    a, b = archives
    assert doc["compare_archive"] == str(b) and doc["archive"] == str(a)
    assert doc["comparison"]["source"] == "sim" and doc["comparison"]["rel_diff"] == REL_DIFF_DEFINITION
    assert doc["comparison"]["missing"] == [] and doc["comparison"]["problems"] == []
    assert len(doc["comparison"]["evaluated"]) == 4  # what was missing in the compare archive was evaluated
    assert len(doc["cells"]) == 12
    on_disk = json.loads((out / "table.json").read_text())
    assert [c["compare"] for c in on_disk] == [c["compare"] for c in doc["cells"]]
    differ = 0
    for c in doc["cells"]:
        mean_a, n_a, _ = _expected(a, small_cfg, c)
        mean_b, n_b, ids_b = _expected(b, small_cfg, c)
        assert c["mean"] == pytest.approx(mean_a, rel=1e-12) and c["n"] == n_a == 1
        cmp = c["compare"]
        assert cmp["n"] == n_b == 1 and cmp["run_ids"] == ids_b
        assert cmp["mean"] == pytest.approx(mean_b, rel=1e-12, abs=0)
        assert abs(cmp["rel_diff"] - (mean_a - mean_b) / mean_b) <= 1e-12
        assert set(cmp["run_ids"]).isdisjoint(c["run_ids"])
        differ += abs(cmp["rel_diff"]) > 1e-6
    assert differ >= 6  # another seed: other disturbances and sensor noise


def test_every_format_shows_the_compare_values(report, archives):
    _, doc, out, _ = report
    _, b = archives
    md = (out / "table.md").read_text()
    tex = (out / "table.tex").read_text()
    standalone = (out / "table_standalone.tex").read_text()
    page = (out / "index.html").read_text()
    index_md = (out / "index.md").read_text()
    for c in doc["cells"]:
        cm, rel = c["compare"]["mean"], c["compare"]["rel_diff"]
        assert f"vs {cm:.3f} ({100 * rel:+.2f} %)" in md
        assert f"vs {cm:.3f} ({100 * rel:+.2f} %)" in page
        assert f"vs ${cm:.3f}$ (${100 * rel:+.2f}\\,\\%$)" in tex
        assert c["compare"]["run_ids"][0] in page  # traceable: tooltip and provenance table
        if c["paper"] is not None:  # --compare-paper and --compare-archive together: both shown
            assert f"{c['mean']:.3f} (paper {c['paper']:.3f})" in md
    assert tex in standalone
    # captions name the compare archive and define the relative difference
    assert f"`{b}`" in md and REL_DIFF_DEFINITION in md
    assert f"`{b}`" in index_md and REL_DIFF_DEFINITION in index_md
    assert html.escape(str(b)) in page and html.escape(REL_DIFF_DEFINITION) in page
    assert "(m - m_\\mathrm{c})/m_\\mathrm{c}" in tex and "\\texttt{" in tex
    body = tex[tex.index("\\midrule"):tex.index("\\bottomrule")]
    rows = [ln for ln in body.splitlines() if ln.strip().endswith("\\\\")]
    assert len(rows) == 12 and all(ln.count("&") == 4 for ln in rows)
    assert tex.count("{") - tex.count("\\{") == tex.count("}") - tex.count("\\}")
    # CSV: full precision, the same numbers as the JSON
    tab = pd.read_csv(out / "table.csv")
    assert len(tab) == 12
    assert {"compare_mean", "compare_std", "compare_n", "compare_rel_diff", "compare_run_ids"} <= set(tab.columns)
    for c, row in zip(doc["cells"], tab.itertuples(index=False), strict=False):
        assert (row.experiment, row.controller, row.metric) == (c["experiment"], c["controller"], c["metric"])
        assert row.compare_mean == c["compare"]["mean"] and row.compare_rel_diff == c["compare"]["rel_diff"]
        assert row.compare_n == 1 and row.compare_run_ids == c["compare"]["run_ids"][0]


def test_figures_overlay_the_compare_runs(report, archives):
    import matplotlib.image as mpimg

    _, doc, out, _ = report
    _, b = archives
    names = {p.rsplit("/", 1)[-1] for p in doc["files"]}
    for stem in FIGURES:
        assert f"{stem}.png" in names and f"{stem}.pdf" in names
        assert mpimg.imread(out / f"{stem}.png").std() > 0.02
        assert (out / f"{stem}.pdf").read_bytes()[:4] == b"%PDF"
    index_md = (out / "index.md").read_text()
    shown_line = next(ln for ln in index_md.splitlines() if ln.startswith("Runs of the compare archive shown"))
    for rid in open_archive(b).index()["run_id"]:
        assert rid in shown_line  # all four runs of 'predicted' are drawn
    assert "`P.` (dash-dotted)" in index_md
    assert (out / "index.html").read_text().count("data:image/png;base64,") == 6


def test_the_compare_archive_is_not_written_to(report, archives):
    _, doc, _, before = report
    _, b = archives
    assert not (b / "report").exists()
    assert {sub: _digests(b, sub) for sub in ("runs", "samples")} == {k: before[k] for k in ("runs", "samples")}
    assert hashlib.sha256((b / "index" / "runs.parquet").read_bytes()).hexdigest() == before["index"]
    assert all(not p.startswith(str(b)) for p in doc["files"])


# ------------------------------------------------------------------ missing cells, copies, no compare
def test_a_missing_compare_cell_is_null(archives, small_cfg, tmp_path):
    a, b = archives
    c = tmp_path / "partial"
    shutil.copytree(b, c)
    arch = open_archive(c)
    idx = arch.index()
    keep = idx[~((idx.protocol == "tracking") & (idx.controller == "fo"))]
    keep.to_parquet(arch.index_path, index=False)
    rep = build_report(small_cfg, open_archive(a), tmp_path / "rep", figures=False, compare_archive=c)
    doc = json.loads(json.dumps(jsonable(rep.to_dict()), allow_nan=False))
    gone = [x for x in doc["cells"] if (x["experiment"], x["controller"]) == ("tracking", "fo")]
    assert len(gone) == 3
    assert all(x["compare"] == {"mean": None, "n": 0, "rel_diff": None, "std": None, "run_ids": []} for x in gone)
    assert all(x["compare"]["n"] == 1 for x in doc["cells"] if x not in gone)
    assert doc["missing"] == [] and doc["comparison"]["missing"] == [{"experiment": "tracking", "controller": "fo", "delay_factor": 1.0}]
    assert any("compare archive" in n and "tracking fo 1τn" in n for n in doc["notes"])
    assert (tmp_path / "rep" / "table.md").read_text().count(" vs –") == 3
    tab = pd.read_csv(tmp_path / "rep" / "table.csv")
    assert tab["compare_rel_diff"].isna().sum() == 3 and (tab["compare_n"] == 0).sum() == 3


def test_a_copy_of_the_archive_differs_by_zero_and_no_compare_keeps_the_json(archives, small_cfg, tmp_path):
    a, _ = archives
    twin = tmp_path / "copy"
    shutil.copytree(a, twin)
    rep = build_report(small_cfg, open_archive(a), tmp_path / "rep", figures=False, compare_archive=str(twin))
    for c in rep.cells:
        assert c.compare.rel_diff == 0.0 and c.compare.mean == c.mean and c.compare.run_ids == c.run_ids
    plain = build_report(small_cfg, open_archive(a), tmp_path / "plain", figures=False).to_dict()
    assert plain["compare_archive"] is None and plain["comparison"] is None
    assert all("compare" not in c for c in plain["cells"])
    assert "compare_mean" not in pd.read_csv(tmp_path / "plain" / "table.csv").columns
    assert " vs " not in (tmp_path / "plain" / "table.md").read_text()


def test_the_compare_archive_follows_the_configuration_and_any_config(archives, small_cfg, tmp_path):
    a, b = archives
    other = load_config(overrides={"protocol": {**PROTO, "tracking": {"horizon_s": 3.5}}})
    assert other.digest() != small_cfg.digest()
    rep = build_report(other, open_archive(a), tmp_path / "rep", figures=False, compare_archive=b)
    assert all(c.n == 0 and c.compare.n == 0 and c.compare.rel_diff is None for c in rep.cells)
    assert any("compare archive has evaluated runs but none with this configuration" in n for n in rep.notes)
    listed = [n for n in rep.notes if n.startswith("this archive's runs of Table 2 were made with other configurations")]
    assert len(listed) == 1 and f"{small_cfg.digest()} (" in listed[0] and "4 runs" in listed[0] and "--any-config" in listed[0]
    rep = build_report(other, open_archive(a), tmp_path / "rep2", figures=False, compare_archive=b, any_config=True)
    assert all(c.n == 1 and c.compare.n == 1 and c.compare.rel_diff is not None for c in rep.cells)


def test_the_library_refuses_bad_compare_archives(archives, small_cfg, tmp_path):
    a, b = archives
    main = open_archive(a)
    with pytest.raises(ArchiveError, match="compare archive: no archive at"):
        build_report(small_cfg, main, tmp_path / "r", figures=False, compare_archive=tmp_path / "nope")
    with pytest.raises(InputError, match="same archive"):
        build_report(small_cfg, main, tmp_path / "r", figures=False, compare_archive=a)
    with pytest.raises(InputError, match="inside the compare archive"):
        build_report(small_cfg, main, b / "report", figures=False, compare_archive=b)
    assert not (tmp_path / "r").exists() and not (b / "report").exists()


# ------------------------------------------------------------------ the command line
def test_cli_missing_compare_archive_is_one_line_and_exit_2(archives, tmp_path):
    a, _ = archives
    before = _digests(a, "index")
    res = run_twomass("report", "--archive", a, "--out", tmp_path / "r", "--compare-archive", tmp_path / "nope", "--json")
    assert res.returncode == 2, res.stderr
    assert_one_line_error(res.stderr)
    assert "compare archive" in res.stderr and str(tmp_path / "nope") in res.stderr
    assert res.stdout == ""
    assert not (tmp_path / "nope").exists() and not (tmp_path / "r").exists()
    assert _digests(a, "index") == before  # nothing archived was touched


def test_cli_refuses_a_non_archive_the_same_archive_and_an_output_inside_it(archives, tmp_path, cli):
    a, b = archives
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("not an archive")
    link = tmp_path / "same"
    link.symlink_to(a)
    cases = [
        (["--compare-archive", plain], "is not a twomass archive"),
        (["--compare-archive", a], "same archive"),
        (["--compare-archive", link], "same archive"),
        (["--compare-archive", b, "--out", b / "rep"], "inside the compare archive"),
    ]
    for extra, words in cases:
        out = ["--out", tmp_path / "r"] if "--out" not in extra else []
        code, stdout, err = cli("report", "--archive", a, *out, *extra)
        assert code == 2, (extra, err)
        assert_one_line_error(err)
        assert words in err, err
        assert stdout == ""
    assert not (tmp_path / "r").exists() and not (b / "rep").exists()
    assert sorted(p.name for p in plain.iterdir()) == ["notes.txt"]


def test_cli_report_compare_archive_json(archives, tmp_path, cli):
    a, b = archives
    f = tmp_path / "small.toml"
    f.write_text(SMALL_TOML)
    code, out, err = cli("--config", f, "report", "--archive", a, "--out", tmp_path / "r", "--compare-archive", b, "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["compare_archive"] == str(b) and len(doc["cells"]) == 12
    assert all(set(c["compare"]) >= {"mean", "n", "rel_diff"} and c["compare"]["n"] == 1 for c in doc["cells"])
    code, out, err = cli("--config", f, "report", "--archive", a, "--out", tmp_path / "r2", "--compare-archive", b, "--compare-paper")
    assert code == 0, err
    flat = " ".join(out.split())  # rich may wrap long lines
    assert f"compared with {b}" in flat and "(paper " in flat and " vs " in flat
