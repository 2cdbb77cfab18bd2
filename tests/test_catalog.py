"""The analyst's API (issue 23): ``twomass.open(path)`` -- runs, samples, typed metadata, Table 2 and the metrics as
pandas, the same numbers the command line prints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import twomass
from twomass.archive import open_archive
from twomass.campaign import run_campaign
from twomass.config import load_config
from twomass.evaluate.evaluation import evaluate_archive
from twomass.report.build import build_report

from .conftest import make_cfg, make_context, merge, short_protocol, write_config

SHORT = merge(short_protocol(1.5, disturbance_start_s=0.5, disturbance_horizon_s=1.0, repetitions=2),
              {"protocol": {"delay_factors": [0.9, 1.1]}})
"""16 short runs: both protocols and controllers, two delays, two repetitions."""


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """An archive of a short campaign made with a configuration file of its own (not the defaults)."""
    base = tmp_path_factory.mktemp("catalog")
    cfg_file = write_config(base / "short.toml", SHORT)
    cfg = dataclasses.replace(make_cfg(SHORT), sources=(str(cfg_file),))  # as `--config short.toml` makes it
    res = run_campaign(cfg, make_context(base / "A", workers=2))
    assert len(res) == 16
    return base, cfg, cfg_file


def test_runs_samples_and_metadata_come_typed(made):
    base, cfg, _ = made
    cat = twomass.open(base / "A")
    runs = cat.runs()
    assert len(runs) == 16 and len(cat.runs(protocol="tracking", controller="fo", delay_factor=0.9)) == 2
    assert runs["delay_factor"].dtype == np.float64 and runs["repetition"].dtype == np.int64
    assert isinstance(runs["started_utc"].dtype, pd.DatetimeTZDtype) and runs["samples"].dtype == np.int64
    assert len(cat.runs(config_digest=cfg.digest())) == 16 and cat.runs(config_digest="nope").empty
    ids = list(cat.runs(protocol="disturbance").run_id[:2])
    s = cat.samples(ids, columns=["t_s", "y_m"])
    assert list(s.columns) == ["run_id", "t_s", "y_m"] and set(s["run_id"]) == set(ids)
    assert len(s) == int(cat.runs(protocol="disturbance").set_index("run_id").loc[ids, "samples"].sum())
    assert np.array_equal(s[s.run_id == ids[0]]["y_m"].to_numpy(), cat.archive.samples(ids[0])["y_m"].to_numpy())
    m = cat.metadata(ids[0])
    assert isinstance(m["delay_factor"], float) and isinstance(m["repetition"], int) and isinstance(m["samples"], int)
    assert isinstance(m["started_utc"], pd.Timestamp) and m["started_utc"].tzinfo is not None
    assert isinstance(m["parameters"], dict) and m["parameters"]["plant"]["k"] == 200.0 and isinstance(m["plan"], dict)
    assert m["config_sources"] == [str(made[2])]


def test_evaluate_is_the_stored_metrics(made):
    base, _, _ = made
    cat = twomass.open(base / "A")
    stored = evaluate_archive(open_archive(base / "A")).rows.set_index("run_id")
    for rid in cat.runs().run_id:
        got = cat.evaluate(rid)
        for metric, value in got.items():
            assert value == pytest.approx(float(stored.loc[rid, metric]), rel=1e-12, abs=1e-15), (rid, metric)


def test_the_table_is_what_the_report_prints(made):
    """Same cells, same numbers, same run ids as ``twomass report --json`` (its library function, without drawing the
    figures), and the configuration found from the archive itself (its runs were made with a file of their own)."""
    base, cfg, _ = made
    cat = twomass.open(base / "A")
    assert cat.config.digest() == cfg.digest()  # not the defaults': the one the runs were made with
    t = cat.table(compare_paper=True)
    cells = build_report(cfg, open_archive(base / "A"), base / "rep", figures=False).to_dict()["cells"]
    assert len(t) == len(cells) == 2 * 2 * 3 * 2
    by = {(c["experiment"], c["controller"], c["metric"], c["delay_factor"]): c for c in cells}
    for row in t.itertuples():
        c = by[(row.experiment, row.controller, row.metric, row.delay_factor)]
        assert row.n == c["n"] == 2 and row.mean == c["mean"] and row.std == c["std"] and row.run_ids == c["run_ids"]
        assert (row.mark if isinstance(row.mark, str) else None) == c["mark"]
        assert (np.isnan(row.paper) and c["paper"] is None) or row.paper == c["paper"]
    assert list(t.columns) == ["experiment", "controller", "metric", "delay_factor", "mean", "std", "n", "run_ids", "mark", "paper"]
    assert "paper" not in cat.table().columns
    e_rms = t.query("experiment == 'tracking' and controller == 'fo' and metric == 'e_rms_mm'")
    assert list(e_rms.delay_factor) == [0.9, 1.1] and e_rms["mean"].gt(0).all()


def test_a_compare_archive_gives_each_cell_its_relative_difference(made, tmp_path):
    base, cfg, _ = made
    other = make_context(tmp_path / "B", workers=2)
    run_campaign(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensor_noise_std_m=0.0)), other)
    t = twomass.open(base / "A", config=cfg).table(compare_archive=tmp_path / "B", any_config=True)
    assert {"compare_mean", "compare_n", "compare_rel_diff"} <= set(t.columns)
    assert (t["compare_n"] == 2).all()
    rel = (t["mean"] - t["compare_mean"]) / t["compare_mean"]
    assert np.allclose(t["compare_rel_diff"], rel, rtol=1e-12, atol=0)
    assert t["compare_rel_diff"].abs().max() < 0.05  # the same rig but for 2 um of sensor noise


def test_a_report_without_the_runs_configuration_names_the_ones_it_has(made):
    """``twomass report`` with the defaults on an archive made with another file: it says which configurations the
    runs were made with (digest, file, runs) and how to select one, instead of 24 silent empty cells."""
    base, cfg, cfg_file = made
    doc = build_report(load_config(), open_archive(base / "A"), base / "rep-defaults", figures=False).to_dict()
    assert all(c["n"] == 0 for c in doc["cells"])
    note = next(n for n in doc["notes"] if "other configurations" in n)
    assert cfg.digest() in note and str(cfg_file) in note and "16 runs" in note and "--any-config" in note
