"""What the paper prints: reference values to compare against, never used to build anything.

The controllers here are the paper's printed transfer functions (eqs. for
``C_inf,1``, ``C_inf,2`` and ``C_FO``) on the printed plant, as numpy polynomials
(:class:`~twomass.model.rational.Rational`); the design stage builds its own from
their ingredients and reports both side by side.
"""

from __future__ import annotations

from .model.rational import Rational

__all__ = [
    "PAPER_ANALYSIS",
    "PAPER_TABLE2",
    "PRINTED_TAU_N_S",
    "printed_c_fo",
    "printed_c_inf",
    "printed_g_yu",
]

PRINTED_TAU_N_S = 0.3844
"""The nominal delay as printed [s]."""


def _s() -> Rational:
    """The Laplace variable ``s``."""
    return Rational.s()


def printed_g_yu() -> Rational:
    """Paper eq. (2): ``0.14583 (s + 1e4) / (s (s + 332.4)(s^2 + 1.027 s + 267.4))`` [m/V]."""
    s = _s()
    return 0.14583 * (s + 1e4) / (s * (s + 332.4) * (s**2 + 1.027 * s + 267.4))


def printed_c_fo() -> Rational:
    """Paper eq. for ``C_FO`` [V/m]."""
    s = _s()
    num = 120.2 * (s + 14.09) * (s + 6.092) * (s + 5.292) * (s + 2) * (s + 0.6667) * (s**2 + 1.027 * s + 267.4)
    den = s * (s + 6) * (s + 5.484) * (s + 5.203) * (s + 8.015) * (s + 9) * (s + 33.32)
    return num / den


def printed_c_inf() -> tuple[Rational, Rational]:
    """Paper eqs. for ``C_inf,1`` (reference channel) and ``C_inf,2`` (measurement channel) [V/m]."""
    s = _s()
    den = s * (s + 507.2) * (s + 72.68) * (s**2 + 9.086 * s + 63.62) * (s**2 + 307.9 * s + 1.36e5)
    n1 = -0.030643 * (s - 538.6) * (s + 31.93) * (s + 8.538) * (s**2 - 32.18 * s + 1.846e4) * (s**2 - 314 * s + 1.923e5)
    n2 = -3.3043 * (s - 3.893e4) * (s - 1534) * (s + 62.69) * (s + 7.822) * (s + 0.6413) * (s**2 + 0.5762 * s + 257.6)
    return n1 / den, n2 / den


PAPER_ANALYSIS = {
    "fo": {"order": 7, "crossover_rad_s": 1.49, "phase_margin_deg": 37.36, "gain_margin": 1.81, "syd_hinf_norm": 0.0173},
    "hinf": {"order": 7, "crossover_rad_s": 1.44, "phase_margin_deg": 32.09, "gain_margin": 2.18, "syd_hinf_norm": 0.0203},
}
"""The margins the paper reports (Sec. 3, 4.1)."""

# Table 2: measured on the rig, mean of three repetitions.
# PAPER_TABLE2[experiment][controller][metric] = (0.9 tau_n, tau_n, 1.1 tau_n)
PAPER_TABLE2 = {
    "disturbance": {
        "hinf": {"e_rms_mm": (1.624, 1.702, 1.729), "e_max_mm": (7.603, 7.986, 8.511), "u_max_V": (4.942, 4.974, 5.080)},
        "fo": {"e_rms_mm": (1.637, 1.632, 1.692), "e_max_mm": (8.812, 8.781, 8.683), "u_max_V": (5.031, 5.010, 5.114)},
    },
    "tracking": {
        "hinf": {"e_rms_mm": (1.220, 1.215, 1.214), "e_max_mm": (4.911, 4.934, 4.907), "u_max_V": (5.030, 5.047, 5.061)},
        "fo": {"e_rms_mm": (0.104, 0.149, 0.221), "e_max_mm": (0.474, 0.784, 1.205), "u_max_V": (4.947, 4.789, 4.813)},
    },
}
PAPER_TABLE2_DELAY_FACTORS = (0.9, 1.0, 1.1)
