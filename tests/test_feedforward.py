"""The transition polynomial (with the erratum fixed) and the flatness feedforward."""

from __future__ import annotations

from math import factorial

import control as ct
import numpy as np
import pytest

from twomass import model
from twomass.design.feedforward import (
    flatness_feedforward,
    relative_degree,
    state_fitting_reference,
)
from twomass.experiments.signals import transition, transition_coefficients


def test_transition_polynomial_is_35_84_70_20():
    assert transition_coefficients() == pytest.approx([0, 0, 0, 0, 35, -84, 70, -20])


def test_transition_boundary_conditions():
    p = np.polynomial.Polynomial(transition_coefficients())
    assert p(0.0) == 0.0 and p(1.0) == pytest.approx(1.0, abs=1e-12)
    for d in (1, 2, 3):
        assert p.deriv(d)(0.0) == pytest.approx(0.0, abs=1e-12)
        assert p.deriv(d)(1.0) == pytest.approx(0.0, abs=1e-12)
    assert abs(p.deriv(4)(0.0)) > 1  # order 7: the 4th derivative does not vanish


def test_the_set_point_change_reaches_r1_with_the_erratum_fixed():
    """The printed (k-2)! would end the change at r0 + 8.3 (r1 - r0) (SPEC erratum); the fixed one lands on r1, at rest."""
    printed_end = sum(840 * (-1) ** (k - 2) / (k * factorial(k - 2) * factorial(7 - k)) for k in range(4, 8))
    r0, r1, start, T = 0.005, 0.010, 1.0, 2.0
    t = np.array([0.0, start, start + T, start + T + 1.0])
    R = transition(t, r0, r1, start, T, n_derivs=3)
    assert R[0] == pytest.approx([r0, r0, r1, r1], abs=1e-15)
    assert R[1:] == pytest.approx(np.zeros((3, 4)), abs=1e-12)  # at rest at both ends
    assert abs(r0 + (r1 - r0) * printed_end - r1) > 0.1 * (r1 - r0)  # what the printed formula would give


def test_transition_derivatives_agree_with_finite_differences():
    Ts = 1e-4
    t = np.arange(0, 4, Ts)
    R = transition(t, 0.005, 0.010, 1.0, 2.0, n_derivs=3)
    assert R[0, 0] == 0.005 and R[0, -1] == pytest.approx(0.010)
    for d in (1, 2, 3):
        fd = np.gradient(R[d - 1], Ts)
        inner = (t > 1.01) & (t < 2.99)
        assert R[d][inner] == pytest.approx(fd[inner], rel=1e-4, abs=1e-9 * 10**d)


def test_relative_degree_is_three(cfg):
    sm = model.state_matrices(cfg.plant)
    assert relative_degree(sm.A, sm.B, sm.C) == 3


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_feedforward_makes_the_model_follow_the_reference(cfg):
    """Drive the model (fine-grid ZOH in python-control) with u*: y follows r."""
    Ts = 2e-4
    t = np.arange(0, 5, Ts)
    R = transition(t, 0.005, 0.010, 1.0, 2.0)
    u = flatness_feedforward(cfg.plant, t, R)
    fine = np.arange(0, 5, Ts / 10)
    res = ct.forced_response(ct.c2d(model.plant_ss(cfg.plant), Ts / 10), T=fine, U=np.interp(fine, t, u),
                             X0=[0.005, 0, 0.005, 0])
    err = res.outputs - np.interp(fine, t, R[0])
    assert np.max(np.abs(err)) < 2e-7  # 0.2 um on a 5 mm move
    # at rest before and after: no feedforward besides holding
    assert np.max(np.abs(u[t < 0.99])) < 1e-9
    assert np.max(np.abs(u[t > 3.2])) < 1e-6


def test_state_fitting_reference_outputs_the_reference(cfg):
    Ts = 2e-4
    t = np.arange(0, 4, Ts)
    R = transition(t, 0.0, 0.004, 0.5, 2.0)
    x = state_fitting_reference(cfg.plant, t, R)
    sm = model.state_matrices(cfg.plant)
    assert (sm.C @ x)[0] == pytest.approx(R[0], abs=1e-15)
    assert (sm.C @ sm.A @ x)[0] == pytest.approx(R[1], abs=1e-12)
    assert (sm.C @ sm.A @ sm.A @ x)[0] == pytest.approx(R[2], abs=1e-9)


def test_feedforward_follows_the_plant_parameters(cfg):
    from twomass.config import load_config

    t = np.arange(0, 4, 2e-4)
    R = transition(t, 0.005, 0.010, 1.0, 2.0)
    heavier = load_config(overrides={"plant": {"M": 1.5}})
    u0 = flatness_feedforward(cfg.plant, t, R)
    u1 = flatness_feedforward(heavier.plant, t, R)
    assert np.max(np.abs(u1 - u0)) > 1e-3  # the load's inertia: ~ M r'' R / Psi
