"""Closed-loop responses with the exact delay: the disturbance sensitivity and friends.

For a feedback controller ``C`` (the loop is ``L = C G_d G_yu``) and an input
disturbance ``d_u`` entering after the delay (paper Fig. 2/3)::

    S_yd = G_yd / (1 + C G_d G_yd)         (G_yd = G_yu)
    T_ud = -C S_yd                         d_u -> controller output
    T_x1d = G_x1u (1 + G_d T_ud)           d_u -> active-mass position
"""

from __future__ import annotations

from dataclasses import dataclass

import control as ct
import numpy as np
from scipy.optimize import minimize_scalar

from .margins import default_grid, frequency_response

__all__ = ["SydPeak", "disturbance_responses", "syd_peak", "syd_response"]


def syd_response(C_fb, G_yu, tau_s: float, w_rad_s: np.ndarray) -> np.ndarray:
    """``S_yd(j w)`` [m/V] of the feedback controller ``C_fb`` on ``G_yu`` with delay ``tau``."""
    G = frequency_response(G_yu, w_rad_s)
    C = frequency_response(C_fb, w_rad_s)
    return G / (1.0 + C * G * np.exp(-1j * np.asarray(w_rad_s) * tau_s))


@dataclass(frozen=True)
class SydPeak:
    """``||S_yd||_inf`` [m/V] and the frequency where it peaks [rad/s]."""

    norm: float
    peak_rad_s: float


def syd_peak(C_fb, G_yu, tau_s: float, w_rad_s: np.ndarray | None = None) -> SydPeak:
    """H-infinity norm of the disturbance sensitivity (grid search, then a bounded refinement)."""
    w = default_grid(1e-3, 1e3, 40000) if w_rad_s is None else w_rad_s
    mag = np.abs(syd_response(C_fb, G_yu, tau_s, w))
    i = int(np.argmax(mag))
    lo, hi = np.log10(w[max(i - 1, 0)]), np.log10(w[min(i + 1, len(w) - 1)])
    res = minimize_scalar(
        lambda lw: -np.abs(syd_response(C_fb, G_yu, tau_s, np.array([10**lw])))[0],
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-10},
    )
    if -res.fun > mag[i]:
        return SydPeak(float(-res.fun), float(10**res.x))
    return SydPeak(float(mag[i]), float(w[i]))


def disturbance_responses(C_fb, plant: ct.StateSpace, tau_s: float, w_rad_s: np.ndarray) -> dict[str, np.ndarray]:
    """Frequency responses from an input disturbance ``d_u`` [V] to y [m], the controller output [V] and x1 [m].

    ``plant`` is the state-space model with all states as outputs available via
    its ``A, B`` (x1 is the first state).
    """
    w = np.asarray(w_rad_s, dtype=float)
    # as transfer functions: python-control evaluates a state space by one linear solve per frequency (10 us each)
    G_yu = ct.tf(ct.ss(plant.A, plant.B, plant.C, 0))
    G_x1u = ct.tf(ct.ss(plant.A, plant.B, np.eye(plant.nstates)[:1], 0))
    S = syd_response(C_fb, G_yu, tau_s, w)
    T_ud = -frequency_response(C_fb, w) * S
    T_x1d = frequency_response(G_x1u, w) * (1.0 + np.exp(-1j * w * tau_s) * T_ud)
    return {"y": S, "u": T_ud, "x1": T_x1d}
