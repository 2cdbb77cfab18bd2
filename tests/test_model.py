"""The plant model against the paper's printed numbers and independent computation."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

from twomass import model
from twomass.config import load_config
from twomass.design.fo import design_fo
from twomass.paper import printed_g_yu


def test_g_yu_matches_the_paper(cfg):
    G = model.g_yu(cfg.plant)
    num, den = G.num[0][0], G.den[0][0]
    # 0.14583 (s + 1e4) / (s (s + 332.4)(s^2 + 1.027 s + 267.4))
    assert num[-2] / den[0] == pytest.approx(0.14583, rel=1e-4)
    assert np.sort(G.zeros().real) == pytest.approx([-1e4], rel=1e-6)
    poles = np.sort_complex(G.poles())
    assert poles[0].real == pytest.approx(-332.4, abs=0.05)
    pair = poles[np.abs(poles.imag) > 1]
    assert np.poly(pair).real[1:] == pytest.approx([1.027, 267.4], rel=2e-3)
    assert np.min(np.abs(poles)) < 1e-9  # the free integrator
    w = np.logspace(-1, 3, 50)
    assert np.abs(G(1j * w)) == pytest.approx(np.abs(printed_g_yu()(1j * w)), rel=2e-3)


def test_omega0_tau_n_and_gravity(cfg):
    assert model.omega0(cfg.plant) == pytest.approx(16.346, abs=5e-4)
    assert model.nominal_delay(cfg.plant) == pytest.approx(0.3844, abs=5e-5)
    assert model.zeta0(cfg.plant) == pytest.approx(0.514 / np.hypot(0.514, 16.346), rel=2e-3)
    p = cfg.plant
    assert model.gravity_feedforward(p) == pytest.approx((0.6 + 0.75) * 9.81 * 5.23 / 17.16)
    assert model.gravity_feedforward(p) == pytest.approx(4.04, abs=5e-3)


def test_state_matrices_follow_newton(cfg):
    """A x + B u equals the forces of the free-body diagram divided by the masses."""
    p = cfg.plant
    sm = model.state_matrices(p)
    x = np.array([0.003, 0.02, 0.001, -0.01])
    u = 0.7
    dx = sm.A @ x + sm.B[:, 0] * u
    f1 = -p.k * (x[0] - x[2]) - p.eta * x[1] - p.zeta * (x[1] - x[3]) + p.Psi / p.R * u
    f3 = p.k * (x[0] - x[2]) + p.zeta * (x[1] - x[3])
    assert dx == pytest.approx([x[1], f1 / p.m, x[3], f3 / p.M])


def test_ku_and_precompensation(cfg):
    c = cfg.actuator.u_ss_coeffs
    x = np.linspace(0, 0.02, 5)
    ku = model.k_u(cfg.plant, c, x)
    assert ku == pytest.approx(model.gravity_feedforward(cfg.plant) / (c[0] + c[1] * x + c[2] * x**2))
    mu = model.mean_inverse_gain(cfg.plant, c, 0.0, 0.02)
    xs = np.linspace(0, 0.02, 200001)
    assert mu == pytest.approx(np.mean(1 / model.k_u(cfg.plant, c, xs)), rel=1e-6)
    pre = model.precompensation(cfg)
    assert pre.gain == pytest.approx(mu / cfg.actuator.k_m)
    assert pre.bias_V == pytest.approx(mu * model.gravity_feedforward(cfg.plant))


def test_changing_k_moves_every_derived_number():
    base = load_config()
    stiff = load_config(overrides={"plant": {"k": 250.0}})
    # independent: eigenvalues of the characteristic polynomial of the mechanics
    p = stiff.plant
    # det(M s^2 + D s + K) of the two-mass system
    char = np.polysub(np.polymul([p.m, p.eta + p.zeta, p.k], [p.M, p.zeta, p.k]), np.polymul([p.zeta, p.k], [p.zeta, p.k]))
    w0 = np.max(np.roots(char).imag)
    assert model.omega0(stiff.plant) == pytest.approx(w0, rel=1e-9)
    assert model.omega0(stiff.plant) > model.omega0(base.plant) * 1.1
    tau = model.nominal_delay(stiff.plant)
    assert tau == pytest.approx(2 * np.pi / w0)
    fo = design_fo(stiff)
    assert fo.z_rad_s == pytest.approx(2 / tau)
    notch = fo.F_pp.zeros()
    pole = model.low_damped_pole(stiff.plant)
    assert np.sort(notch.imag) == pytest.approx([-pole.imag, pole.imag])
    assert notch.real == pytest.approx([pole.real, pole.real])
    # and the shifted Oustaloup corners move with z
    assert np.sort(-fo.Q_inv.poles().real)[0] == pytest.approx(2 / tau)


def test_pade_zero_is_two_over_tau():
    assert model.pade_nmp_zero(0.5, 1) == pytest.approx(4.0)
    num, _den = ct.pade(0.5, 2)
    assert model.pade_nmp_zero(0.5, 2) == pytest.approx(np.min(np.abs(np.roots(num))))
