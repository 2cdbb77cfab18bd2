"""The design stage against the paper's printed controllers and independent computation."""

from __future__ import annotations

import json

import control as ct
import numpy as np
import pytest
import scipy.io

from twomass import model
from twomass.design import (
    analyze_controller,
    analyze_printed,
    delay_margins,
    design_fo,
    design_hinf,
    syd_peak,
)
from twomass.design.export import write_controller_files
from twomass.design.fo import oustaloup, oustaloup_corners
from twomass.design.hinf import generalized_plant, substitute_integrator, weights
from twomass.paper import PAPER_ANALYSIS, printed_c_fo


def _match(a, b):
    """Pair each root of ``a`` with its nearest in ``b``; return the relative distances."""
    a, b = list(np.asarray(a, dtype=complex)), list(np.asarray(b, dtype=complex))
    out = []
    for x in a:
        j = int(np.argmin([abs(x - y) for y in b]))
        out.append(abs(x - b[j]) / max(abs(b[j]), 1e-12))
        b.pop(j)
    return np.array(out)


# --------------------------------------------------------------------- FO
def test_oustaloup_corners_match_the_decoded_c_fo():
    wz, wp = oustaloup_corners(0.5, 0.05, 50.0, 1)
    assert wz == pytest.approx([0.0889, 0.889, 8.89], rel=2e-3)
    assert wp == pytest.approx([0.281, 2.81, 28.1], rel=2e-3)


def test_oustaloup_approximates_the_fractional_power():
    F = oustaloup(0.5, 0.05, 50.0, 3)
    w = np.logspace(np.log10(0.5), np.log10(5), 20)  # well inside the band
    assert np.abs(F(1j * w)) == pytest.approx(np.abs((1j * w) ** 0.5), rel=0.02)
    # a band-limited approximation falls a little short of alpha * 90 deg of phase
    assert np.degrees(np.angle(F(1j * w))) == pytest.approx(np.full(w.size, 45.0), abs=4.0)
    wc = np.sqrt(0.05 * 50.0)  # by symmetry exact at the geometric centre
    assert abs(F(1j * wc)) == pytest.approx(wc**0.5, rel=1e-3)


def test_fo_zeros_and_poles_match_the_printed_controller(cfg):
    C = design_fo(cfg).C
    P = printed_c_fo()
    assert len(C.zeros()) == len(P.zeros()) == 7
    assert np.max(_match(C.zeros(), P.zeros())) < 0.01
    assert np.max(_match([p for p in C.poles() if abs(p) > 1e-9], [p for p in P.poles() if abs(p) > 1e-6])) < 0.01
    assert np.sum(np.abs(C.poles()) < 1e-9) == 1  # the integrator
    assert ct.dcgain(design_fo(cfg).Q_inv) == pytest.approx(1.0)


def test_fo_margins_match_the_printed_controller(cfg, ctrls):
    mine = analyze_controller(cfg, ctrls["fo"]).margins
    ref = analyze_printed("fo").margins
    assert abs(mine.crossover_rad_s - ref.crossover_rad_s) <= 0.05
    assert abs(mine.phase_margin_deg - ref.phase_margin_deg) <= 1.5
    assert abs(mine.gain_margin - ref.gain_margin) <= 0.1


def test_printed_controllers_reproduce_spec_values():
    fo, hi = analyze_printed("fo"), analyze_printed("hinf")
    assert fo.margins.crossover_rad_s == pytest.approx(1.49, abs=0.01)
    assert fo.margins.phase_margin_deg == pytest.approx(37.4, abs=0.1)
    assert fo.margins.gain_margin == pytest.approx(1.87, abs=0.01)
    assert fo.syd.norm == pytest.approx(0.0175, abs=1e-4)
    assert hi.margins.crossover_rad_s == pytest.approx(1.44, abs=0.01)
    assert hi.margins.phase_margin_deg == pytest.approx(32.1, abs=0.1)
    assert hi.margins.gain_margin == pytest.approx(2.18, abs=0.01)
    assert hi.syd.norm == pytest.approx(0.0207, abs=1e-4)


# --------------------------------------------------------------------- H-infinity
def test_generalized_plant_has_the_printed_structure(cfg):
    h = cfg.design.hinf
    tau = model.nominal_delay(cfg.plant)
    Gt = ct.series(ct.ss(model.pade(tau, h.pade_order)), model.plant_ss(cfg.plant))
    W1, W2 = weights(h)
    eps = 1e-3
    P = generalized_plant(Gt, W1, W2, eps)
    for w in (0.3, 2.0, 40.0):
        s = 1j * w
        g, w1, w2 = Gt(s), W1(s), W2(s)
        expected = np.array([[-w1, w1 * g, 0, w1 * g], [0, w2, 0, w2], [1, 0, 0, 0], [0, g, eps, g]])
        assert np.asarray(P(s)).reshape(4, 4) == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_hinf_is_order_7_with_an_integrator_and_otherwise_stable(cfg, ctrls):
    K = ctrls["hinf"].ss
    assert K.nstates == 7
    poles = np.linalg.eigvals(K.A)
    integ = np.abs(poles) < 1e-9
    assert integ.sum() == 1
    assert np.all(poles[~integ].real < 0)


def test_hinf_lands_near_the_paper(cfg, ctrls):
    an = analyze_controller(cfg, ctrls["hinf"])
    paper = PAPER_ANALYSIS["hinf"]
    assert an.margins.crossover_rad_s == pytest.approx(paper["crossover_rad_s"], rel=0.07)
    assert an.margins.phase_margin_deg == pytest.approx(paper["phase_margin_deg"], abs=3.0)
    assert an.margins.gain_margin == pytest.approx(paper["gain_margin"], rel=0.10)
    assert an.syd.norm == pytest.approx(paper["syd_hinf_norm"], rel=0.10)


@pytest.mark.slow  # measured >= 3 s on 2 cores; CI runs it
def test_integrator_substitution_moves_one_pole_and_keeps_its_residue(cfg):
    d = design_hinf(cfg)
    K, Ki = d.K_full, d.K_integrator
    assert d.replaced_pole_rad_s == pytest.approx(-cfg.design.hinf.w1_pole_rad_s, rel=0.01)
    old = np.sort_complex(np.linalg.eigvals(K.A))
    new = np.sort_complex(np.linalg.eigvals(Ki.A))
    keep_old = old[np.abs(old - d.replaced_pole_rad_s) > 1e-9]
    keep_new = new[np.abs(new) > 1e-12]
    assert np.max(_match(keep_new, keep_old)) < 1e-8
    # away from the moved pole the frequency responses agree; at low frequency Ki ~ K (s - lam)/s
    for w in (1.0, 10.0, 100.0):
        a, b = np.asarray(K(1j * w)), np.asarray(Ki(1j * w))
        assert b == pytest.approx(a, rel=3e-3)


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_hinf_design_is_not_fragile_to_the_regularisation(cfg):
    """The measurement-noise weight is a numerical device: a decade either way changes little."""
    from twomass.config import load_config
    from twomass.design import build_controller

    base = analyze_controller(cfg, build_controller(cfg, "hinf"))
    for eps in (3e-7, 3e-6):
        c2 = load_config(overrides={"design": {"hinf": {"measurement_noise_weight": eps}}})
        an = analyze_controller(c2, build_controller(c2, "hinf"))
        assert an.margins.crossover_rad_s == pytest.approx(base.margins.crossover_rad_s, rel=0.02)
        assert an.margins.phase_margin_deg == pytest.approx(base.margins.phase_margin_deg, abs=1.0)


def test_substitute_integrator_on_a_known_system():
    # K(s) = 2/(s + 0.001) + 3/(s + 5): the slow pole becomes 2/s exactly
    K = ct.ss(ct.tf([2], [1, 0.001]) + ct.tf([3], [1, 5]))
    Ki, lam = substitute_integrator(K, -0.001)
    assert lam == pytest.approx(-0.001)
    ref = ct.tf([2], [1, 0]) + ct.tf([3], [1, 5])
    for w in (0.01, 1.0, 30.0):
        assert complex(np.asarray(Ki(1j * w)).ravel()[0]) == pytest.approx(complex(ref(1j * w)), rel=1e-9)


# --------------------------------------------------------------------- analysis
def test_delay_margins_without_delay_agree_with_python_control():
    L = ct.tf([1.0], [1, 2, 1, 0])  # 1 / (s (s+1)^2): GM 2 at 1 rad/s
    gm, pm, wpc, wgc = ct.margin(L)
    m = delay_margins(L, 0.0)
    assert m.crossover_rad_s == pytest.approx(wgc, rel=1e-6)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-4)
    assert m.gain_margin == pytest.approx(gm, rel=1e-6)
    assert m.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-6)


def test_delay_margin_is_the_delay_that_destabilises():
    L = ct.tf([0.5], [1, 0])  # crossover 0.5 rad/s, PM 90 deg: delay margin pi/2/0.5
    m = delay_margins(L, 0.0)
    assert m.delay_margin_s == pytest.approx(np.pi, rel=1e-6)
    m2 = delay_margins(L, 1.0)
    assert m2.phase_margin_deg == pytest.approx(90 - np.degrees(0.5), abs=1e-6)
    assert m2.delay_margin_s == pytest.approx(np.pi - 1.0, rel=1e-6)


def test_syd_peak_against_a_dense_sweep(cfg, ctrls):
    G = model.g_yu(cfg.plant)
    tau = model.nominal_delay(cfg.plant)
    C = ctrls["fo"].C_fb
    pk = syd_peak(C, G, tau)
    w = np.linspace(0.5, 3.0, 200001)
    S = G(1j * w) / (1 + C(1j * w) * G(1j * w) * np.exp(-1j * w * tau))
    assert pk.norm == pytest.approx(np.max(np.abs(S)), rel=1e-6)
    assert pk.norm == pytest.approx(PAPER_ANALYSIS["fo"]["syd_hinf_norm"], rel=0.03)


# --------------------------------------------------------------------- export
def test_controller_files_round_trip(tmp_path, cfg, ctrls):
    for c in ctrls.values():
        disc = c.discretize(cfg.rig.Ts_s)
        jpath, mpath = write_controller_files(c, disc, tmp_path)
        doc = json.loads(jpath.read_text())
        assert doc["order"] == 7 and doc["discrete"]["Ts_s"] == cfg.rig.Ts_s
        num, den = doc["continuous"]["C_y"]["num"], doc["continuous"]["C_y"]["den"]
        w = np.array([0.5, 5.0, 50.0])
        assert np.polyval(num, 1j * w) / np.polyval(den, 1j * w) == pytest.approx(c.C_y(1j * w), rel=1e-9)
        # the Tustin discretisation matches the continuous controller well below Nyquist
        Dz = ct.ss(np.array(doc["discrete"]["A"]), np.array(doc["discrete"]["B"]), np.array(doc["discrete"]["C"]),
                   np.array(doc["discrete"]["D"]), cfg.rig.Ts_s)
        for wi in (1.0, 10.0):
            zc = np.exp(1j * wi * cfg.rig.Ts_s)
            assert np.asarray(Dz(zc)).ravel() == pytest.approx(np.asarray(c.ss(1j * wi)).ravel(), rel=1e-3)
        mat = scipy.io.loadmat(mpath)
        assert mat["Ad"].shape == (7, 7) and mat["Ts"].item() == cfg.rig.Ts_s


def test_steady_state_start_is_at_rest(cfg, ctrls):
    disc = ctrls["hinf"].discretize(cfg.rig.Ts_s)
    x = disc.steady_state(0.005, 0.005, 0.3)
    e = np.array([0.005, 0.005])
    assert disc.A @ x + disc.B @ e == pytest.approx(x, abs=1e-9)
    assert (disc.C @ x + disc.D @ e).item() == pytest.approx(0.3, abs=1e-9)


# ------------------------------------------------------- numerical failures
@pytest.mark.parametrize(
    "overrides, controller, match",
    [
        ({"plant": {"k": 1e300}}, "fo", "cannot design C_FO with these parameters: the loop has no finite, non-zero gain at 1.49 rad/s"),
        ({"plant": {"m": 1e-300}}, "fo", "cannot design C_FO with these parameters: the plant has no low-damped pole pair"),
        ({"plant": {"m": 1e-300}}, "hinf", "cannot design C_inf with these parameters"),
        ({"plant": {"k": 1e26}}, "hinf", "cannot design C_inf with these parameters: hinfsyn failed"),
    ],
)
def test_numerical_failures_are_design_errors(overrides, controller, match):
    """The configuration refuses such plants; should one get past it, the design still fails cleanly."""
    from twomass.config import load_config
    from twomass.design import build_controller
    from twomass.errors import ConfigError, DesignError

    with pytest.raises(ConfigError, match="not a plausible rig"):
        load_config(overrides=overrides)
    with pytest.raises(DesignError, match=match) as exc:
        build_controller(_unchecked(**overrides["plant"]), controller)
    assert "\n" not in str(exc.value)


def _unchecked(**plant: float):
    """The default configuration with ``plant`` values put in past the configuration's own checks
    (the design's guards are tested on their own, as a second line of defence)."""
    import dataclasses

    from twomass.config import load_config

    cfg = load_config()
    object.__setattr__(cfg, "plant", dataclasses.replace(cfg.plant, **plant))
    return cfg


def test_no_gain_crossover_is_a_design_error_without_warnings(recwarn):
    """With a literal gain the analysis finds no crossover; with the gain rule there is no gain to solve for."""
    import dataclasses

    from twomass.design import design_stage
    from twomass.errors import DesignError

    cfg = _unchecked(k=1e26)
    literal = dataclasses.replace(cfg.design.fo, kpil_gain=213.0, crossover_rad_s=None)
    object.__setattr__(cfg, "design", dataclasses.replace(cfg.design, fo=literal))
    with pytest.raises(DesignError, match="cannot design C_FO with these parameters: the open loop has no gain crossover"):
        design_stage(cfg, ["fo"])
    with pytest.raises(DesignError, match="cannot design C_FO with these parameters: the loop has no finite, non-zero gain"):
        design_stage(_unchecked(k=1e26), ["fo"])
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize("text", ["[plant]\nk = 1e300\n", "[plant]\nm = 1e-300\n", "[plant]\nk = 99999999999999999999999999\n"])
@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_cli_design_failure_is_one_line(tmp_path, text):
    from .conftest import assert_one_line_error, run_twomass

    f = tmp_path / "c.toml"
    f.write_text(text)
    res = run_twomass("--config", f, "design", "--out", tmp_path / "d", timeout=120)
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    assert "not a plausible rig" in res.stderr and "internal error" not in res.stderr
