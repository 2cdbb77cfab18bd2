"""Calibration: identification calibrates the model that design and the twin use, and the twin predicts the rig.

Truths are chosen here and compared with what the identification finds:
rig B of the issue (k = 170 N/m, eta = 140 kg/s, k_m = 1.45 against Table 1's
200, 200, 1.3), sensor noise on.  The slow test drives a real target-emulator
process over a socket with the default host configuration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re

import numpy as np
import pytest

from twomass import model
from twomass.cli.main import main
from twomass.config import dumps_toml, load_config
from twomass.design.fo import design_fo
from twomass.drivers.rig.emulator import serve_process
from twomass.identify import IdentificationError, model_twin, simulate
from twomass.identify.common import with_model
from twomass.identify.eigen import eigen_plan
from twomass.identify.greybox import fit_plant, plant_from_pole
from twomass.identify.ku import check_fit_support, fit_uss
from twomass.prediction import RIGS, TOLERANCES, compare_archives, truth_error

from .conftest import assert_one_line_error

RIG_B = RIGS["B"]
TRUE_B = {"k": 170.0, "eta": 140.0, "k_m": 1.45}


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


# --------------------------------------------------------------------------- the twin is the model


def test_the_twin_is_the_model_unless_sim_says_otherwise(tmp_path):
    cal = tmp_path / "identified.toml"
    cal.write_text(dumps_toml({"actuator": {"u_ss_coeffs": [4.4, -9.0, 90.0], "k_m": 1.41}, "plant": {"k": 180.0, "eta": 150.0}}))
    cfg = load_config([cal])
    assert cfg.sim.u_ss_coeffs == (4.4, -9.0, 90.0) and cfg.sim.k_m == 1.41
    assert cfg.sim_plant == cfg.plant and cfg.sim_plant.k == 180.0
    # an explicit truth wins, and only where it is given
    cfg = load_config([cal], overrides={"sim": {"k_m": 1.2, "plant": {"eta": 110.0}}})
    assert cfg.sim.k_m == 1.2 and cfg.sim.u_ss_coeffs == (4.4, -9.0, 90.0)
    assert cfg.sim_plant.eta == 110.0 and cfg.sim_plant.k == 180.0
    # the defaults' twin is Table 1's model, so the paper's Table 2 and digests stay as they were
    d = load_config()
    assert d.sim.u_ss_coeffs == d.actuator.u_ss_coeffs and d.sim.k_m == d.actuator.k_m
    with pytest.raises(Exception, match=r"sim\.k_m"):
        load_config(overrides={"sim": {"k_m": "fast"}})


def test_with_model_keeps_the_twins_truth():
    cfg = load_config(overrides={"sim": {"plant": {"eta": 110.0}}})
    cal = with_model(cfg, plant={"k": 210.0, "eta": 111.0}, k_m=1.35)
    assert (cal.plant.k, cal.plant.eta, cal.actuator.k_m) == (210.0, 111.0, 1.35)
    assert cal.sim_plant == cfg.sim_plant and cal.sim.k_m == cfg.sim.k_m  # the rig did not change


# --------------------------------------------------------------------------- fits, independent of any driver


def test_plant_from_pole_inverts_the_pole_formula():
    p0 = load_config().plant
    truth = dataclasses.replace(p0, k=243.0, eta=131.0)
    got = plant_from_pole(p0, model.low_damped_pole(truth))
    assert got.k == pytest.approx(243.0, rel=1e-7) and got.eta == pytest.approx(131.0, rel=1e-7)
    assert (got.m, got.M, got.zeta) == (p0.m, p0.M, p0.zeta)
    # SPEC §6: omega_d ~ sqrt(k), sigma ~ k / eta
    pole = model.low_damped_pole(p0)
    double_k = model.low_damped_pole(dataclasses.replace(p0, k=2 * p0.k))
    assert double_k.imag / pole.imag == pytest.approx(np.sqrt(2), rel=0.02)
    assert double_k.real / pole.real == pytest.approx(2.0, rel=0.05)


def test_fit_plant_recovers_a_plant_from_a_simulated_record():
    cfg = load_config()  # the model to be calibrated: Table 1
    plan = eigen_plan(cfg)
    truth = with_model(cfg, plant={"k": 240.0, "eta": 130.0})
    # the rig: another spring and damper, k_m = 1.4 and a holding voltage 20 mV off the model's
    c = cfg.actuator.u_ss_coeffs
    y, _, status = simulate(plan, model_twin(truth, k_m=1.4, u_ss_coeffs=(c[0] - 0.02, c[1], c[2])))
    assert status == "complete"
    y = y + np.random.default_rng(3).normal(0.0, 2e-6, y.size) + 1e-4  # sensor noise and offset
    start = plant_from_pole(cfg.plant, model.low_damped_pole(truth.plant) * (1 + 0.01j))  # a start 1 % off
    f = fit_plant(cfg, plan, y, start=start)
    assert f.plant.k == pytest.approx(240.0, rel=1e-3) and f.plant.eta == pytest.approx(130.0, rel=5e-3)
    assert f.k_m_open_loop == pytest.approx(1.4, rel=5e-3)
    assert f.u_hold_error_V == pytest.approx(0.02, rel=0.05)
    assert f.y_offset_m == pytest.approx(1e-4, rel=0.05)
    assert f.residual_rms_m == pytest.approx(2e-6, rel=0.1)  # down to the noise
    assert abs(f.plant.k - 240.0) < 6 * f.k_std_N_m + 1e-9 and abs(f.plant.eta - 130.0) < 6 * f.eta_std_kg_s


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_fit_plant_refuses_what_it_cannot_explain():
    cfg = load_config()
    plan = eigen_plan(cfg)
    y = 0.01 + np.random.default_rng(1).normal(0.0, 2e-6, plan.n_samples)  # no oscillation at all
    with pytest.raises(IdentificationError):
        fit_plant(cfg, plan, y)
    y[10] = np.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        fit_plant(cfg, plan, y)


def test_ku_fit_support_is_checked():
    cfg = load_config()
    x = np.linspace(0.002, 0.018, 6)
    check_fit_support(cfg, x)  # 6 points across the stroke: fine
    with pytest.raises(IdentificationError, match="only 5"):
        check_fit_support(cfg, x[:5])
    with pytest.raises(IdentificationError, match="span"):
        check_fit_support(cfg, np.linspace(0.008, 0.012, 8))  # 8 points, all mid-stroke
    fit = fit_uss([0.002, 0.002, 0.01, 0.01, 0.018, 0.018], [4.3, 4.3, 4.2, 4.2, 4.15, 4.15])
    assert all(np.isfinite(v) for ci in fit.ci95 for v in ci)
    bad = dataclasses.replace(fit, ci95=((np.nan, np.nan), *fit.ci95[1:]))
    with pytest.raises(IdentificationError, match="non-finite"):
        check_fit_support(cfg, x, bad)


# --------------------------------------------------------------------------- identify all on the twin


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """``twomass --config rigB.toml identify all --json`` on the sim driver (the twin of rig B, noise on)."""
    root = tmp_path_factory.mktemp("calib")
    truth = root / "rigB.toml"
    truth.write_text(dumps_toml(RIG_B))
    out = root / "identified.toml"
    code, stdout, err = _cli("--config", truth, "identify", "all", "--grid", "2:18:8", "--workers", "2",
                             "--archive", root / "arch", "--out", out, "--plots", root / "figs", "--json")
    assert code == 0, err
    return {"root": root, "truth": truth, "out": out, "doc": json.loads(stdout)}


def test_identify_all_recovers_the_rig(calibrated):
    d = calibrated["doc"]
    assert set(d) >= {"u_ss_coeffs", "k_m", "plant", "omega0_rad_s", "zeta", "validate", "out", "runs"}
    assert d["plant"]["k"] == pytest.approx(TRUE_B["k"], rel=0.02)
    assert d["plant"]["eta"] == pytest.approx(TRUE_B["eta"], rel=0.05)
    assert d["k_m"] == pytest.approx(TRUE_B["k_m"], rel=0.03)
    x = np.linspace(0, 0.02, 401)
    true_uss = model.u_ss(load_config().actuator.u_ss_coeffs, x)
    assert np.max(np.abs(model.u_ss(d["u_ss_coeffs"], x) / true_uss - 1)) < 0.02
    truth_pole = model.low_damped_pole(load_config([calibrated["truth"]]).sim_plant)
    assert d["omega0_rad_s"] == pytest.approx(truth_pole.imag, rel=1e-3)
    assert d["zeta"] == pytest.approx(-truth_pole.real / abs(truth_pole), rel=0.02)
    assert d["validate"]["nrmse_y_pct"] < 1.0 and d["validate"]["nrmse_u_pct"] < 1.0
    # every experiment archived: 3 grid points x 2 sides, eigen, gain, validate
    assert len(d["runs"]) == 9 and len(set(d["runs"])) == 9
    protocols = [r.split("-", 1)[1].rsplit("-fo-", 1)[0].rsplit("-none-", 1)[0] for r in d["runs"]]
    assert protocols == ["identify-ku"] * 6 + ["identify-eigen", "identify-gain", "identify-validate"]


def test_identified_file_says_what_was_fitted_and_held(calibrated):
    text = calibrated["out"].read_text()
    assert "fitted [plant] k" in text and "fitted [actuator] k_m" in text and "fitted [actuator] u_ss_coeffs" in text
    assert re.search(r"held \[plant\].*m = 0\.6, M = 0\.75, zeta = 0\.02, Psi = 17\.16, R = 5\.23", text)
    cfg = load_config([calibrated["out"]])
    d = calibrated["doc"]
    assert (cfg.plant.k, cfg.plant.eta, cfg.actuator.k_m) == (d["plant"]["k"], d["plant"]["eta"], d["k_m"])
    assert cfg.plant.m == 0.6 and cfg.plant.M == 0.75  # held


def test_design_follows_the_calibrated_plant(calibrated):
    cfg = load_config([calibrated["out"]])
    fo = design_fo(cfg)
    zeros = np.sort_complex(np.asarray(fo.F_pp.zeros()))
    pole = model.low_damped_pole(cfg.plant)
    assert np.allclose(zeros, np.sort_complex([pole, np.conj(pole)]), rtol=1e-9)
    assert abs(pole.imag - 16.346) > 1.0  # not Table 1's notch
    assert fo.tau_n_s == pytest.approx(2 * np.pi / calibrated["doc"]["omega0_rad_s"], rel=1e-9)
    code, out, err = _cli("--config", calibrated["out"], "design", "--json")
    assert code == 0, err
    plant = json.loads(out)["plant"]
    assert plant["tau_n_s"] == pytest.approx(fo.tau_n_s, rel=1e-12)


def test_identify_all_human_output(calibrated):
    code, out, err = _cli("--config", calibrated["truth"], "--config", calibrated["out"], "identify", "validate",
                          calibrated["doc"]["validate"]["run_id"], "--archive", calibrated["root"] / "arch", "--json")
    assert code == 0, err
    assert json.loads(out)["nrmse_y_pct"] == pytest.approx(calibrated["doc"]["validate"]["nrmse_y_pct"], rel=1e-9)
    assert (calibrated["root"] / "figs" / "eigen_fit.png").stat().st_size > 10_000


# --------------------------------------------------------------------------- refused: nothing written


@pytest.mark.parametrize("args", [
    ("identify", "all", "--grid", "4:8:4"),  # 2 grid points: a 3-coefficient fit is refused before any run
    ("identify", "ku", "--grid", "4:8:4"),
])
def test_a_two_point_grid_is_refused_before_anything_runs(tmp_path, args):
    out = tmp_path / "identified.toml"
    out.write_text("# a previous calibration\n[actuator]\nk_m = 1.25\n")
    before = out.read_bytes()
    code, _stdout, err = _cli(*args, "--archive", tmp_path / "arch", "--out", out)
    assert code == 2
    assert_one_line_error(err)
    assert "needs at least 3" in err
    assert out.read_bytes() == before
    assert not (tmp_path / "arch" / "runs").exists() or not any((tmp_path / "arch" / "runs").iterdir())


@pytest.mark.parametrize("cmd", ["ku", "all"])
def test_nothing_settled_is_refused_and_writes_nothing(tmp_path, cmd):
    # settle_max_s = settle_window_s: one window right after the move, before the loop has settled
    short = tmp_path / "short.toml"
    short.write_text("[identify]\nsettle_max_s = 1.1\nsettle_window_s = 1.0\nku_transition_s = 0.5\n")
    out = tmp_path / "identified.toml"
    out.write_text("# a previous calibration\n[actuator]\nk_m = 1.25\n")
    before = out.read_bytes()
    code, _stdout, err = _cli("--config", short, "identify", cmd, "--grid", "4:16:6", "--archive", tmp_path / "arch",
                             "--out", out)
    assert code == 2
    assert_one_line_error(err)
    assert "settle" in err
    assert out.read_bytes() == before


# --------------------------------------------------------------------------- the twin predicts the rig


@pytest.mark.slow
def test_the_calibrated_twin_predicts_the_rig(tmp_path):
    truth = tmp_path / "rigB.toml"
    truth.write_text(dumps_toml(RIG_B))  # sensor noise on: the default [sim] sensor_noise_std_m
    ident = tmp_path / "identified.toml"
    measured, predicted = tmp_path / "measured", tmp_path / "predicted"
    with serve_process([truth]) as target:
        # the default host configuration: Table 1's model
        code, _out, err = _cli("identify", "all", "--driver", "rig", "--target", target, "--grid", "2:18:4",
                              "--archive", measured, "--out", ident, "--json")
        assert code == 0, err
        code, _out, err = _cli("--config", ident, "campaign", "--driver", "rig", "--target", target,
                              "--archive", measured, "--json")
        assert code == 0, err
    err_truth = truth_error(load_config([ident]), load_config([truth]))
    assert abs(err_truth["k"]) < 0.02 and abs(err_truth["eta"]) < 0.05
    assert abs(err_truth["k_m"]) < 0.03 and err_truth["u_ss_max"] < 0.02
    code, _out, err = _cli("--config", ident, "campaign", "--archive", predicted, "--json")  # the twin: the model
    assert code == 0, err
    from twomass.archive import open_archive

    cells = compare_archives(open_archive(measured), open_archive(predicted), load_config([ident]))
    assert len(cells) == 36  # 2 protocols x 2 controllers x 3 delays x 3 metrics
    for c in cells:
        assert c["n_measured"] == 3 and c["n_predicted"] == 3
        assert abs(c["rel_diff"]) <= TOLERANCES[c["metric"]], c
    # the measured archive holds rig runs only, the prediction sim runs only
    assert set(open_archive(measured).runs()["driver"]) == {"rig"}
    assert set(open_archive(predicted).runs()["driver"]) == {"sim"}
