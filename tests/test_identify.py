"""Identification on the simulated rig against chosen truths: u_ss / k_u, omega0 and damping, k_m, validation.

The twin's truth differs from the model: a stiffer spring (k = 230 N/m instead
of 200), less spring damping (zeta = 0.005 kg/s instead of 0.02), another
steady-state voltage polynomial and k_m = 1.2 instead of 1.3.
"""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from twomass import model
from twomass.archive import open_archive
from twomass.cli.main import main
from twomass.config import dumps_toml, load_config
from twomass.errors import InputError
from twomass.identify import (
    SettleCriterion,
    equivalent_k_m,
    find_steady_state,
    fit_free_oscillation,
    fit_uss,
    grid_points,
    identify_eigen,
    identify_gain,
    identify_ku,
    model_twin,
    parse_grid,
    plan_from_run,
    simulate,
    validate_run,
)
from twomass.identify.common import IdentificationError

from .conftest import assert_one_line_error, make_context

TRUE_USS = [4.6, -14.0, 180.0]
TRUE_KM = 1.2
TRUE_PLANT = {"k": 230.0, "zeta": 0.005, "eta": 200.0}  # every key the calibration touches: the truth stays put
GRID = "4:16:6"  # coarse: 3 points x 2 sides


def _truth(noise: float, **plant) -> dict:
    return {"sim": {"u_ss_coeffs": TRUE_USS, "k_m": TRUE_KM, "sensor_noise_std_m": noise,
                    "plant": {**TRUE_PLANT, **plant}}}


def _max_rel_error(coeffs, truth, lo=0.0, hi=0.02) -> float:
    x = np.linspace(lo, hi, 401)
    return float(np.max(np.abs(model.u_ss(coeffs, x) / model.u_ss(truth, x) - 1)))


def _cli(*args):
    """The CLI in-process (usable from module-scoped fixtures): (code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


# --------------------------------------------------------------------------- the settling criterion


def _crit(**kw):
    base = {"window_s": 1.0, "tolerance_m": 2e-5, "tolerance_V": 5e-3, "jitter_freq_rad_s": 450.0, "Ts_s": 2e-4}
    return SettleCriterion(**{**base, **kw})


def test_window_is_an_integer_number_of_jitter_periods():
    c = _crit()
    Tj = 2 * np.pi / 450.0
    assert c.window_periods == round(1.0 / Tj) == 72
    assert abs(c.window_samples * c.Ts_s - c.window_periods * Tj) <= c.Ts_s / 2
    assert c.block_samples == round(Tj / c.Ts_s)


def test_steady_state_found_where_the_decay_enters_the_band_and_jitter_averages_out():
    from twomass.experiments import square_wave

    Ts = 2e-4
    t = np.arange(int(12 / Ts)) * Ts
    r = np.full_like(t, 0.01)
    rng = np.random.default_rng(1)
    # y decays onto r: |r - y| = 1 mm exp(-t / 1 s) enters the 2e-5 m band at t = ln(50) = 3.91 s
    y = r - 1e-3 * np.exp(-t) + rng.normal(0, 5e-6, t.size)
    u_true = 4.4321
    u = u_true + 2e-3 * np.exp(-t) + square_wave(t, 0.4, 450.0) + rng.normal(0, 1e-3, t.size)
    ss = find_steady_state(t, r, y, u, _crit())
    assert ss.settled
    # the spread criterion (the decay within the window) is met a bit later than |r - y|
    assert 3.9 < ss.t_settle_s < 5.0
    assert ss.u_ss_V == pytest.approx(u_true, abs=2e-4)  # the +-0.4 V square wave is gone
    w = (t >= ss.t_settle_s) & (t < ss.t_stop_s - 1e-9)
    assert ss.y_ss_m == pytest.approx(0.01 - 1e-3 * np.mean(np.exp(-t[w])), abs=1e-6)
    assert ss.error_max_m < 2e-5 and ss.y_spread_m < 2e-5 and ss.u_drift_V < 5e-3


def test_a_record_that_keeps_moving_never_settles():
    Ts = 2e-4
    t = np.arange(int(6 / Ts)) * Ts
    r = np.full_like(t, 0.01)
    y = r + 1e-4 * np.sin(1.5 * t)  # a slow oscillation of 0.1 mm never enters the band
    ss = find_steady_state(t, r, y, np.full_like(t, 4.0), _crit())
    assert not ss.settled


def test_a_drifting_command_is_not_steady_even_if_the_load_is_still():
    # e.g. the integrator winds up while static friction holds the load
    Ts = 2e-4
    t = np.arange(int(6 / Ts)) * Ts
    r = np.full_like(t, 0.01)
    u = 4.0 + 0.02 * t  # 20 mV/s: 10 mV between the halves of a 1 s window
    assert not find_steady_state(t, r, r.copy(), u, _crit()).settled
    assert find_steady_state(t, r, r.copy(), u, _crit(tolerance_V=0.05)).settled


# --------------------------------------------------------------------------- the u_ss fit


def test_uss_fit_exact_and_confidence_intervals_cover_the_truth():
    x = np.repeat(np.linspace(0.002, 0.018, 9), 2)
    fit = fit_uss(x, model.u_ss(TRUE_USS, x))
    assert np.allclose(fit.coeffs, TRUE_USS, rtol=1e-9)
    assert fit.residual_rms_V < 1e-12 and fit.dof == x.size - 3
    rng = np.random.default_rng(3)
    covered = 0
    for _ in range(200):
        fit = fit_uss(x, model.u_ss(TRUE_USS, x) + rng.normal(0, 5e-3, x.size))
        covered += all(lo <= c <= hi for c, (lo, hi) in zip(TRUE_USS, fit.ci95, strict=False))
        assert fit.residual_rms_V == pytest.approx(np.sqrt(np.mean(fit.residuals_V**2)))
    assert 0.80 < covered / 200 <= 1.0  # three 95 % intervals jointly: ~86 %


def test_uss_fit_needs_three_positions():
    with pytest.raises(IdentificationError):
        fit_uss([0.01, 0.01, 0.02, 0.02], [4.0, 4.0, 3.9, 3.9])


def test_grid_parsing_and_refusals(cfg):
    assert parse_grid("2:18:2") == (2.0, 18.0, 2.0)
    assert np.allclose(grid_points(cfg, (2, 18, 2)), np.arange(2, 19, 2) * 1e-3)
    assert np.allclose(grid_points(cfg), np.arange(2, 19, 2) * 1e-3)  # [identify] ku_grid_mm
    for bad in ((2, 22, 4), (0, 18, 2), (-2, 10, 4), (2, 18, 0), (2, 18, -2), (10, 2, 2), (4, 6, 2), (2, 18, math.nan)):
        with pytest.raises(InputError):
            grid_points(cfg, bad)
    for bad in ("2:18", "a:b:c", "2,18,2"):
        with pytest.raises(InputError):
            parse_grid(bad)


# --------------------------------------------------------------------------- the oscillation fit


def test_free_oscillation_fit_on_a_known_signal():
    Ts = 2e-4
    t = np.arange(int(4 / Ts)) * Ts
    sigma, wd = 0.45, 17.3
    rng = np.random.default_rng(5)
    y = 0.01 + 2e-4 * t - 3e-5 * t**2 + 1e-3 * np.exp(-sigma * t) * np.cos(wd * t + 0.7) + rng.normal(0, 5e-6, t.size)
    f = fit_free_oscillation(t, y)
    assert f.omega_d_rad_s == pytest.approx(wd, rel=1e-4)
    assert f.sigma_1_s == pytest.approx(sigma, rel=2e-3)
    assert f.zeta == pytest.approx(sigma / np.hypot(sigma, wd), rel=2e-3)
    assert abs(f.omega_d_rad_s - wd) < 5 * f.omega_d_std and abs(f.sigma_1_s - sigma) < 5 * f.sigma_std
    assert f.amplitude_m == pytest.approx(1e-3, rel=1e-2)
    with pytest.raises(IdentificationError):
        fit_free_oscillation(t, 0.01 + rng.normal(0, 5e-6, t.size))


# --------------------------------------------------------------------------- the whole chain on the twin


@pytest.fixture(scope="module", params=[0.0, 5e-6], ids=["no-noise", "noise-5um"])
def chain(request, tmp_path_factory):
    """ku (library, 2 workers) -> eigen and gain with the identified u_ss, on the mismatched twin."""
    noise = request.param
    root = tmp_path_factory.mktemp(f"chain{noise:g}")
    cfg = load_config(overrides=_truth(noise))
    ku = identify_ku(cfg, make_context(root / "arch", workers=2), grid_mm=parse_grid(GRID), out=root / "id.toml", plots=root / "figs")
    cfg_id = load_config([root / "id.toml"], overrides=_truth(noise))
    eig = identify_eigen(cfg_id, make_context(root / "arch"), plots=root / "figs", out=root / "id.toml")
    cfg_cal = load_config([root / "id.toml"], overrides=_truth(noise))  # u_ss and the calibrated plant
    gain = identify_gain(cfg_cal, make_context(root / "arch"), out=root / "id.toml", plots=root / "figs")
    return {"noise": noise, "root": root, "cfg": cfg, "cfg_id": cfg_id, "cfg_cal": cfg_cal, "ku": ku, "eigen": eig,
            "gain": gain}


def test_uss_recovered_within_2_percent_over_the_stroke(chain):
    ku = chain["ku"]
    assert _max_rel_error(ku.fit.coeffs, TRUE_USS) < 0.02
    assert ku.twin_max_rel_error == pytest.approx(_max_rel_error(ku.fit.coeffs, TRUE_USS), rel=1e-6)
    assert len(ku.points) == 6 and not ku.unsettled
    assert {p["from"] for p in ku.points} == {"low", "high"}
    for p in ku.points:
        # steady state: x1,ss = x3,ss = y_ss at the reference; settled after the move, not at the end of the record
        assert abs(p["x1_m"] - p["r_m"]) < 2e-5
        assert abs(p["x1_true_m"] - p["x1_m"]) < 1e-6
        assert p["t_settle_s"] < model.nominal_delay(chain["cfg"].plant) + 2.0 + 20.0 - 1.0
    # the model-side quantities follow from the fit
    mu = model.mean_inverse_gain(chain["cfg"].plant, ku.fit.coeffs, 0.0, 0.02)
    assert ku.ku_inv_mean == pytest.approx(mu)
    true_mu = model.mean_inverse_gain(chain["cfg"].plant, TRUE_USS, 0.0, 0.02)
    assert ku.ku_inv_mean == pytest.approx(true_mu, rel=2e-3)
    for (lo, hi), c in zip(ku.fit.ci95, ku.fit.coeffs, strict=False):
        assert lo < c < hi


def test_ku_runs_are_archived_one_per_point_and_side(chain):
    arch = open_archive(chain["root"] / "arch")
    runs = arch.runs(protocol="identify-ku")
    assert len(runs) == 6 and set(runs["status"]) == {"complete"}
    sides = sorted(arch.metadata(r)["plan"]["info"]["side"] for r in runs["run_id"])
    assert sides == ["high"] * 3 + ["low"] * 3
    assert {p["run_id"] for p in chain["ku"].points} == set(runs["run_id"])
    x0 = {arch.metadata(r)["plan"]["info"]["side"]: arch.metadata(r)["plan"]["x0"] for r in runs["run_id"]}
    assert x0 == {"low": [0.0, 0.0, 0.0, 0.0], "high": [0.02, 0.0, 0.02, 0.0]}


def test_eigen_recovers_omega0_and_damping(chain):
    e = chain["eigen"].to_dict()
    true_pole = model.low_damped_pole(chain["cfg"].sim_plant)
    assert e["omega0_rad_s"] == pytest.approx(true_pole.imag, rel=0.005)
    assert e["zeta"] == pytest.approx(-true_pole.real / abs(true_pole), rel=0.10)
    # reported beside the model's values, like with like (imaginary part of the pole)
    assert e["model_omega0_rad_s"] == pytest.approx(model.omega0(chain["cfg"].plant))
    assert e["model_omega0_rad_s"] == pytest.approx(16.346, abs=1e-3)
    assert e["omega_n_rad_s"] == pytest.approx(math.hypot(e["omega0_rad_s"], e["sigma_1_s"]))
    assert e["nrmse_pct"] < 3.0 and e["omega0_std_rad_s"] < 0.01


def test_eigen_calibrates_k_and_eta_with_the_others_held(chain):
    pf = chain["eigen"].plant_fit
    assert pf.plant.k == pytest.approx(230.0, rel=0.02)  # the twin's spring, not Table 1's 200
    assert pf.plant.eta == pytest.approx(200.0, rel=0.05)
    # held: masses, Psi, R, g and the spring's own damping (the twin's is 0.005, barely visible)
    for key in ("m", "M", "Psi", "R", "g", "zeta"):
        assert getattr(pf.plant, key) == getattr(chain["cfg"].plant, key)
    assert pf.nrmse_pct < 3.0
    d = chain["eigen"].to_dict()
    assert d["plant"]["fitted"] == ["k", "eta"] and d["twin_plant"] == {"k": 230.0, "eta": 200.0}
    # the calibrated model's pole is the twin's (what the free-oscillation fit measured)
    assert model.omega0(pf.plant) == pytest.approx(model.omega0(chain["cfg"].sim_plant), rel=1e-3)
    # the open-loop amplitude sees the actuator's incremental gain: a cross-check of k_m
    assert pf.k_m_open_loop == pytest.approx(TRUE_KM, rel=0.03)


def test_gain_recovers_k_m(chain):
    g = chain["gain"]
    assert g.fit.k_m == pytest.approx(TRUE_KM, rel=0.03)
    assert g.fit.nrmse_y_pct < 3.0
    assert g.twin_k_m_equivalent == pytest.approx(TRUE_KM, rel=0.02)  # with the plant calibrated: k_m itself


def test_identified_toml_holds_both_results_and_loads(chain):
    path = chain["root"] / "id.toml"
    text = path.read_text()
    assert text.startswith("# twomass identified parameters")
    assert "# identify ku:" in text and "grid 4:16:6 mm" in text and "residual RMS" in text and "driver sim" in text
    assert "# identify gain:" in text and "# identify eigen:" in text and "held" in text
    cfg = load_config([path])
    assert cfg.actuator.u_ss_coeffs == pytest.approx(chain["ku"].fit.coeffs)
    assert cfg.actuator.k_m == pytest.approx(chain["gain"].fit.k_m)
    assert (cfg.plant.k, cfg.plant.eta) == (chain["eigen"].plant_fit.plant.k, chain["eigen"].plant_fit.plant.eta)


def test_figures_written(chain):
    figs = chain["root"] / "figs"
    for stem in ("u_ss_fit", "eigen_fit", "gain_fit"):
        assert (figs / f"{stem}.png").stat().st_size > 10_000
        assert (figs / f"{stem}.pdf").exists()


def test_validation_improves_with_the_identified_parameters(chain):
    arch = chain["root"] / "arch"
    run_id = chain["gain"].run_id
    truth = _truth(chain["noise"])
    before = validate_run(load_config(overrides=truth), run_id, arch)  # the model of defaults.toml
    after = validate_run(load_config([chain["root"] / "id.toml"], overrides=truth), run_id, arch,  # u_ss and k_m identified
                         plots=chain["root"] / "figs")
    assert after.nrmse_y_pct < 3.0
    assert before.nrmse_y_pct > 3 * after.nrmse_y_pct
    assert (chain["root"] / "figs" / f"validate_{run_id}.png").exists()


# --------------------------------------------------------------------------- more truths


def test_eigen_on_a_less_damped_twin():
    # a larger eta of the active mass lowers the mode's damping ratio (0.031 -> 0.023)
    cfg = load_config(overrides={"actuator": {"u_ss_coeffs": TRUE_USS}, **_truth(5e-6, eta=300.0)})
    true_pole = model.low_damped_pole(cfg.sim_plant)
    assert -true_pole.real / abs(true_pole) < 0.8 * model.zeta0(cfg.plant)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        e = identify_eigen(cfg, make_context(d))
    assert e.fit.omega_d_rad_s == pytest.approx(true_pole.imag, rel=0.005)
    assert e.fit.zeta == pytest.approx(-true_pole.real / abs(true_pole), rel=0.10)


def test_gain_identifies_the_low_frequency_gain_k_m_over_eta(tmp_path):
    # the closed loop sees k_m Psi / (R eta) at low frequency: a twin with eta = 300 needs k_m * 200/300 on the model
    cfg = load_config(overrides={"actuator": {"u_ss_coeffs": TRUE_USS}, **_truth(5e-6, eta=300.0)})
    g = identify_gain(cfg, make_context(tmp_path))
    assert equivalent_k_m(cfg) == pytest.approx(TRUE_KM * 200.0 / 300.0)
    assert g.fit.k_m == pytest.approx(equivalent_k_m(cfg), rel=0.03)


def test_eigen_with_a_wrong_holding_voltage_is_refused(tmp_path):
    # the model's u_ss (4.3 V at 0) does not hold the twin (4.6 V): the free integrator drifts to an end stop
    cfg = load_config(overrides=_truth(0.0))
    with pytest.raises(IdentificationError, match="end stop"):
        identify_eigen(cfg, make_context(tmp_path))


def test_validate_reproduces_a_run_exactly_when_the_model_is_the_twin(tmp_path):
    cfg = load_config(overrides={"sim": {"sensor_noise_std_m": 0.0}})  # the default twin is the model
    g = identify_gain(cfg, make_context(tmp_path))
    v = validate_run(cfg, g.run_id, tmp_path)
    assert v.nrmse_y_pct < 1e-8 and v.nrmse_u_pct < 1e-8
    plan, meas = plan_from_run(open_archive(tmp_path), g.run_id)
    y, u, status = simulate(plan, model_twin(cfg))
    assert status == "complete" and np.array_equal(y, meas["y_m"]) and np.array_equal(u, meas["u_V"])


# --------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def ku_cli(tmp_path_factory):
    """``twomass -c truth.toml identify ku --grid 4:16:6 --json ...`` with sensor noise on."""
    root = tmp_path_factory.mktemp("kucli")
    truth = root / "truth.toml"
    truth.write_text(dumps_toml(_truth(5e-6)))
    code, out, err = _cli("--config", truth, "identify", "ku", "--grid", GRID, "--archive", root / "arch",
                          "--out", root / "id.toml", "--plots", root / "figs", "--workers", "2", "--json")
    assert code == 0, err
    return {"root": root, "truth": truth, "doc": json.loads(out)}


def test_cli_ku_json(ku_cli):
    d = ku_cli["doc"]
    assert set(d) >= {"u_ss_coeffs", "ku_inv_mean", "points", "residual_rms_V", "u_ss_ci95", "run_ids", "out"}
    assert len(d["u_ss_coeffs"]) == 3 and _max_rel_error(d["u_ss_coeffs"], TRUE_USS) < 0.02
    assert len(d["points"]) == 6
    for p in d["points"]:
        assert set(p) >= {"x1_m", "u_ss_V", "from"} and p["from"] in ("low", "high")
    assert d["settling_criterion"]["window_jitter_periods"] == 72
    assert (ku_cli["root"] / "figs" / "u_ss_fit.png").exists()


def test_identified_parameters_change_the_precompensation_of_run(ku_cli, cli, tmp_path):
    ident = ku_cli["root"] / "id.toml"
    code, out, err = cli("--config", ku_cli["truth"], "--config", ident, "run", "tracking", "--controller", "fo",
                         "--delay", "1", "--reps", "1", "--archive", tmp_path, "--json")
    assert code == 0, err
    run_id = json.loads(out)["runs"][0]["run_id"]
    plan = open_archive(tmp_path).metadata(run_id)["plan"]
    coeffs = load_config([ident]).actuator.u_ss_coeffs
    cfg0 = load_config()
    mean_uss = float(np.mean(model.u_ss(coeffs, np.linspace(0, 0.02, 20001))))
    assert plan["u_bias_V"] == pytest.approx(mean_uss, rel=1e-6)  # mean(k_u^-1) u_d = mean of u_ss over the stroke
    assert plan["u_bias_V"] == pytest.approx(model.mean_inverse_gain(cfg0.plant, TRUE_USS, 0, 0.02)
                                             * model.gravity_feedforward(cfg0.plant), rel=2e-3)
    default = model.precompensation(cfg0)
    assert abs(plan["u_bias_V"] - default.bias_V) > 0.2 and abs(plan["u_gain"] / default.gain - 1) > 0.04
    # and the identified model reproduces that run much better than the default one
    code, out, err = cli("--config", ku_cli["truth"], "--config", ident, "identify", "validate", run_id,
                         "--archive", tmp_path, "--json")
    assert code == 0, err
    v_id = json.loads(out)
    code, out, err = cli("--config", ku_cli["truth"], "identify", "validate", run_id, "--archive", tmp_path, "--json")
    v_default = json.loads(out)
    assert set(v_id) >= {"nrmse_y_pct", "nrmse_u_pct"}
    assert v_id["nrmse_y_pct"] < v_default["nrmse_y_pct"]


def test_cli_eigen_and_gain_json(ku_cli, cli, tmp_path):
    args = ("--config", ku_cli["truth"], "--config", ku_cli["root"] / "id.toml")
    code, out, err = cli(*args, "identify", "eigen", "--archive", tmp_path, "--out", tmp_path / "eig.toml", "--json")
    assert code == 0, err
    e = json.loads(out)
    assert set(e) >= {"omega0_rad_s", "zeta", "model_omega0_rad_s", "model_zeta", "nrmse_pct"}
    true_pole = model.low_damped_pole(load_config(overrides=_truth(0.0)).sim_plant)
    assert e["omega0_rad_s"] == pytest.approx(true_pole.imag, rel=0.005)
    out_toml = tmp_path / "gain.toml"
    code, out, err = cli(*args, "identify", "gain", "--archive", tmp_path, "--out", out_toml, "--json")
    assert code == 0, err
    g = json.loads(out)
    assert g["k_m"] == pytest.approx(TRUE_KM, rel=0.03)
    assert load_config([out_toml]).actuator.k_m == pytest.approx(g["k_m"])
    # human-readable output works too
    code, out, err = cli(*args, "identify", "eigen", "--archive", tmp_path, "--out", tmp_path / "eig.toml")
    assert code == 0 and "ω0" in out and "model" in out


@pytest.mark.parametrize("args", [
    ("identify", "ku", "--grid", "2:22:4"),
    ("identify", "ku", "--grid", "0:18:2"),
    ("identify", "ku", "--grid", "2:18:0"),
    ("identify", "ku", "--grid", "2-18-2"),
    ("identify", "ku", "--driver", "rig"),
    ("identify", "eigen", "--driver", "nope"),
    ("identify", "validate", "not/a/run"),
    ("identify", "ku", "--grid", "2:18:1e-9"),  # 16e9 points: ran out of memory before the limit
    ("identify", "ku", "--controller", "pid"),  # printed an empty line before the error
])
def test_cli_input_errors(cli, tmp_path, args):
    code, _out, err = cli(*args, "--archive", tmp_path)
    assert code == 2
    assert_one_line_error(err)


@pytest.mark.parametrize("cmd", [("ku", "--plots"), ("eigen", "--plots"), ("gain", "--plots"),
                                 ("validate", "20261213T000000000000Z-tracking-fo-d1.000-r1-abcdef", "--plots"),
                                 ("ku", "--out", "DIR"), ("gain", "--out", "DIR")])
def test_cli_output_path_refused_before_any_run(cli, tmp_path, cmd):
    # --plots naming a file failed with FileExistsError only after all the runs
    afile = tmp_path / "a-file.txt"
    afile.write_text("keep")
    args = [str(tmp_path) if a == "DIR" else a for a in cmd]
    if args[-1] == "--plots":
        args.append(str(afile))
    code, _out, err = cli("identify", *args, "--archive", tmp_path / "arch")
    assert code == 2, err
    assert_one_line_error(err)
    assert ("not a directory" in err) or ("is a directory" in err) or ("does not exist" in err)
    assert afile.read_text() == "keep"
    assert not (tmp_path / "arch" / "runs").exists() or not any((tmp_path / "arch" / "runs").iterdir())


@pytest.mark.parametrize("cmd", [("ku", "--grid", GRID), ("eigen",), ("gain",)])
def test_cli_unreachable_rig(cli, tmp_path, cmd):
    code, _out, err = cli("identify", *cmd, "--driver", "rig", "--target", "127.0.0.1:1", "--archive", tmp_path,
                         "--out", tmp_path / "id.toml") if cmd[0] != "eigen" else \
        cli("identify", *cmd, "--driver", "rig", "--target", "127.0.0.1:1", "--archive", tmp_path)
    assert code == 2
    assert_one_line_error(err)
    assert "127.0.0.1:1" in err
    assert not (tmp_path / "id.toml").exists()
    from twomass.archive import open_archive

    assert open_archive(tmp_path, create=True).runs().empty  # refused before anything was archived


# --------------------------------------------------------------------------- static friction


@pytest.mark.slow
def test_ku_with_static_friction_below_the_jitter_force(tmp_path):
    # the 0.4 V jitter pushes the active mass with 0.4 V k_m k_u(x1) Psi / R ~ 1.4 N on this twin: stiction
    # well below that is broken by the jitter and does not disturb the steady states
    over = _truth(5e-6)
    over["sim"].update(static_friction_N=0.8, coulomb_friction_N=0.5)
    ku = identify_ku(load_config(overrides=over), make_context(tmp_path, workers=2), grid_mm=parse_grid(GRID))
    assert not ku.unsettled
    assert _max_rel_error(ku.fit.coeffs, TRUE_USS) < 0.02


@pytest.mark.slow
def test_ku_refuses_when_nothing_settles(tmp_path):
    # stiction well above the jitter force: the integrator hunts (stick-slip), no window is steady
    over = _truth(5e-6)
    over["sim"].update(static_friction_N=5.0, coulomb_friction_N=3.0)
    with pytest.raises(IdentificationError, match="settle"):
        identify_ku(load_config(overrides=over), make_context(tmp_path, workers=2), grid_mm=parse_grid(GRID))
    runs = open_archive(tmp_path).runs(protocol="identify-ku")
    assert len(runs) == 6  # the experiments are archived all the same


# --------------------------------------------------------------------------- through the rig driver (target emulator)


@pytest.fixture()
def emulated_rig():
    emulator = pytest.importorskip("twomass.drivers.rig.emulator")
    cfg = load_config(overrides={"actuator": {"u_ss_coeffs": TRUE_USS}, **_truth(5e-6)})
    with emulator.start_emulator(cfg) as emu:
        yield cfg, emu.target


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_eigen_and_gain_through_the_rig_driver(emulated_rig, tmp_path):
    cfg, target = emulated_rig
    e = identify_eigen(cfg, make_context(tmp_path, "rig", target))
    true_pole = model.low_damped_pole(cfg.sim_plant)
    assert e.twin_pole is None  # a rig's truth is unknown to the host
    assert e.fit.omega_d_rad_s == pytest.approx(true_pole.imag, rel=0.005)
    assert e.fit.zeta == pytest.approx(-true_pole.real / abs(true_pole), rel=0.10)
    g = identify_gain(cfg, make_context(tmp_path, "rig", target))
    assert g.fit.k_m == pytest.approx(TRUE_KM, rel=0.03)
    assert set(open_archive(tmp_path).runs()["driver"]) == {"rig"}


@pytest.mark.slow
def test_ku_through_the_rig_driver(emulated_rig, tmp_path):
    cfg, target = emulated_rig
    ku = identify_ku(cfg, make_context(tmp_path, "rig", target), grid_mm=parse_grid(GRID))
    assert _max_rel_error(ku.fit.coeffs, TRUE_USS) < 0.02
    assert all(p["x1_true_m"] is None for p in ku.points)  # x1 is not measured on a rig
