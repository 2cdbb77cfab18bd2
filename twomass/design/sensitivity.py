"""Closed-loop responses with the exact delay: the disturbance sensitivity and friends.

For a feedback controller ``C`` (the loop is ``L = C G_d G_yu``) and an input
disturbance ``d_u`` entering after the delay (paper Fig. 2/3)::

    S_yd = G_yd / (1 + C G_d G_yd)         (G_yd = G_yu)
    T_ud = -C S_yd                         d_u -> controller output
    T_x1d = G_x1u (1 + G_d T_ud)           d_u -> active-mass position
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from ..model import state_response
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


def disturbance_responses(C_fb: Any, plant: Any, tau_s: float, w_rad_s: np.ndarray) -> dict[str, np.ndarray]:
    """Frequency responses from an input disturbance ``d_u`` [V] to y [m], the controller output [V] and x1 [m].

    ``plant`` is the state-space model (anything with ``A, B, C``: :class:`~twomass.model.StateMatrices`, a
    ``control.StateSpace``) whose first state is x1; ``C_fb`` a SISO transfer function (a
    :class:`~twomass.model.rational.Rational`).  numpy alone: no control toolbox.
    """
    w = np.asarray(w_rad_s, dtype=float)
    A, B, C = (np.asarray(M, dtype=float) for M in (plant.A, plant.B, plant.C))
    G_yu, G_x1u = state_response(A, B, np.vstack([C, np.eye(A.shape[0])[:1]]), w)
    Cw = frequency_response(C_fb, w)
    S = G_yu / (1.0 + Cw * G_yu * np.exp(-1j * w * tau_s))
    T_ud = -Cw * S
    T_x1d = G_x1u * (1.0 + np.exp(-1j * w * tau_s) * T_ud)
    return {"y": S, "u": T_ud, "x1": T_x1d}
