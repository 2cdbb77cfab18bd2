"""The design store (issue 22): designs, verdicts, loop predictions and the feedforward made once and kept across
processes; a campaign or report whose designs are stored never imports python-control or slycot."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from twomass import cachestore
from twomass.config import load_config
from twomass.design import build_controller, design_verdict, loop_prediction, stage, store
from twomass.errors import TwomassWarning
from twomass.experiments import campaign_plans

from .conftest import SMALL_TOML, run_twomass


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """An empty cache root for this test, and this process's design caches emptied (as in a new process)."""
    monkeypatch.setenv(cachestore.CACHE_ENV, str(tmp_path / "cache"))
    saved = [dict(c) for c in (stage._DESIGNS, stage._VERDICTS, stage._LOOPS, stage._STABILITY)]
    _forget()
    yield tmp_path / "cache" / "designs"
    _forget()
    for c, old in zip((stage._DESIGNS, stage._VERDICTS, stage._LOOPS, stage._STABILITY), saved, strict=True):
        c.update(old)


def _forget() -> None:
    for c in (stage._DESIGNS, stage._VERDICTS, stage._LOOPS, stage._STABILITY):
        c.clear()
    from twomass.experiments import protocols

    protocols._SIGNALS.clear()
    cachestore._DISTRUSTED.clear()


@pytest.mark.slow  # 4 s: both designs from nothing on 2 cores: CI runs it
def test_a_stored_design_is_the_design_to_the_bit(fresh):
    cfg = load_config()
    made = {n: build_controller(cfg, n) for n in ("fo", "hinf")}
    verdicts = {n: design_verdict(cfg, c).to_record() for n, c in made.items()}
    loops = {n: loop_prediction(cfg, c, 0.4) for n, c in made.items()}
    plans = campaign_plans(cfg, made, repetitions=1)
    before = [p.to_json() for p in plans]
    kinds = sorted(json.loads((d / "entry.json").read_text())["files"][0][0] for d in fresh.iterdir() if d.is_dir())
    assert kinds.count("value.json") >= 2 + 2 + 2 and "value.npy" in kinds  # controllers, verdicts, loops; the feedforward
    _forget()  # a new process: everything from the store
    got = {n: build_controller(cfg, n) for n in ("fo", "hinf")}
    for n in made:
        assert stage.fingerprint(got[n]) == stage.fingerprint(made[n])
        for M in "ABCD":
            assert np.array_equal(getattr(got[n], M), getattr(made[n], M))
        assert np.array_equal(got[n].C_y.numerator, made[n].C_y.numerator) and got[n].tuning == made[n].tuning
        assert design_verdict(cfg, got[n]).to_record() == verdicts[n]
        assert loop_prediction(cfg, got[n], 0.4) == loops[n]
    assert [p.to_json() for p in campaign_plans(cfg, got, repetitions=1)] == before  # every plan, every sample, every key


def test_the_key_is_what_shapes_each_entry(fresh, monkeypatch):
    base = load_config()
    inputs = {**stage.design_inputs(base), "controller": "fo"}
    other_protocol = load_config(overrides={"protocol": {"tracking": {"horizon_s": 5.0}}})
    assert stage.design_inputs(other_protocol) == stage.design_inputs(base)  # a protocol does not shape a design
    for over in ({"plant": {"k": 190.0}}, {"design": {"fo": {"nu": 1.8}}}, {"design": {"hinf": {"w1_gain": 0.02}}}):
        assert stage.design_inputs(load_config(overrides=over)) != stage.design_inputs(base), over
    assert stage.model_inputs(load_config(overrides={"actuator": {"k_m": 1.2}})) != stage.model_inputs(base)
    key = store.store_key("controller", inputs)
    monkeypatch.setattr(store, "dist_version", lambda name: "0.0-other" if name == "slycot" else cachestore.dist_version(name))
    assert store.store_key("controller", inputs) != key  # another slycot: another design


def test_a_damaged_or_untrusted_store_costs_time_only(fresh):
    cfg = load_config()
    a = build_controller(cfg, "fo")
    entries = [d for d in fresh.iterdir() if d.is_dir()]
    for d in entries:  # every stored value spoilt: checksums no longer match
        for f in d.iterdir():
            if f.name != "entry.json":
                f.write_bytes(f.read_bytes()[:-3] + b"xyz")
    _forget()
    b = build_controller(cfg, "fo")  # designed again, not read from the damaged entry
    assert stage.fingerprint(a) == stage.fingerprint(b)
    _forget()
    fresh.chmod(0o777)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        c = build_controller(cfg, "fo")
        design_verdict(cfg, c)
    said = [str(w.message) for w in seen if issubclass(w.category, TwomassWarning) and "design store" in str(w.message)]
    assert len(said) == 1 and "writable by others" in said[0] and "designs are computed anew" in said[0]
    assert stage.fingerprint(c) == stage.fingerprint(a)


def _poison(root: Path) -> dict[str, str]:
    """``control`` and ``slycot`` that refuse to be imported: on PYTHONPATH, any process that imports them fails."""
    for name in ("control", "slycot"):
        (root / name).mkdir(parents=True)
        (root / name / "__init__.py").write_text(f"raise ImportError('{name} must not be imported here')\n")
    return {"PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}


@pytest.mark.slow
def test_a_campaign_and_a_report_of_stored_designs_never_import_the_control_toolbox(tmp_path):
    """The designs stored (by `twomass design`), the figure store empty: a cold campaign and a first report run,
    in every process they start (figure and run workers too), with python-control and slycot unimportable."""
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_TOML)
    cache = tmp_path / "cache"
    env = {cachestore.CACHE_ENV: str(cache)}
    assert run_twomass("--config", cfg, "design", "--out", tmp_path / "designs", env=env).returncode == 0
    shutil.rmtree(cache / "figures", ignore_errors=True)
    poisoned = {**env, **_poison(tmp_path / "poison")}
    res = run_twomass("--config", cfg, "campaign", "--archive", tmp_path / "a", "--json", env=poisoned)
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert len(doc["runs"]) == 12 and all(r["status"] == "complete" for r in doc["runs"])
    assert sorted(Path(f).name for f in doc["report"]["files"] if f.endswith(".png"))  # figures drawn, design ones too
    shutil.rmtree(cache / "figures")
    res = run_twomass("--config", cfg, "report", "--archive", tmp_path / "a", "--out", tmp_path / "r2", "--json", env=poisoned)
    assert res.returncode == 0, res.stderr
    pngs = {Path(f).name for f in json.loads(res.stdout)["files"] if f.endswith(".png")}
    assert {"bode_open_loop.png", "feedforward_magnitude.png", "disturbance_sensitivity.png"} <= pngs
    # and without the stored designs, the same command needs the toolbox: the poison is real
    shutil.rmtree(cache)
    res = run_twomass("--config", cfg, "report", "--archive", tmp_path / "a", "--out", tmp_path / "r3", env=poisoned)
    assert res.returncode != 0 and "must not be imported" in res.stderr
