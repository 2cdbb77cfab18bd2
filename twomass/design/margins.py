"""Stability margins of a loop with an exact input delay.

``L(jw) = L0(jw) exp(-j w tau)`` where ``L0`` is rational.  python-control's
``stability_margins`` works on rational systems only; here the delay enters
exactly, so crossings are found on a dense logarithmic grid and refined with
Brent's method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config.schema import CROSSOVER_RANGE_RAD_S
from ..errors import DesignError

__all__ = ["Margins", "default_grid", "delay_margins", "frequency_response"]


def default_grid(w_min_rad_s: float = CROSSOVER_RANGE_RAD_S[0], w_max_rad_s: float = CROSSOVER_RANGE_RAD_S[1],
                 n: int = 60000) -> np.ndarray:
    """Logarithmic frequency grid [rad/s] (by default the band a crossover may lie in)."""
    return np.logspace(np.log10(w_min_rad_s), np.log10(w_max_rad_s), n)


PRUNE = 1.1
"""A phase crossover whose grid value of ``1/|L|`` exceeds the best gain margin so far by this factor is not refined."""


def frequency_response(sys, w_rad_s: np.ndarray, tau_s: float = 0.0) -> np.ndarray:
    """Complex response of an LTI system at ``j w``, times ``exp(-j w tau)``.

    A SISO transfer function is evaluated from its polynomials (python-control's call goes through
    its MIMO machinery: 0.1 ms per call, which the margins' root finding pays thousands of times).
    """
    w = np.asarray(w_rad_s, dtype=float)
    num, den = getattr(sys, "num", None), getattr(sys, "den", None)
    if num is not None and den is not None and len(num) == 1 and len(num[0]) == 1:
        s = 1j * w
        resp = np.polyval(num[0][0], s) / np.polyval(den[0][0], s)
    else:
        resp = np.asarray(sys(1j * w), dtype=complex).reshape(w.shape)
    return resp * np.exp(-1j * w * tau_s)


@dataclass(frozen=True)
class Margins:
    """Margins of ``L = L0 exp(-tau s)``.

    Attributes
    ----------
    crossover_rad_s : float
        First gain crossover ``|L(j wc)| = 1`` [rad/s].
    phase_margin_deg : float
        ``180 + arg L(j wc)`` wrapped to (-180, 180] [deg].
    gain_margin : float
        Smallest ``1/|L|`` above 1 at the phase crossovers ``arg L = -180 (mod 360)`` [-].
    phase_crossover_rad_s : float
        Frequency of that phase crossover [rad/s].
    delay_margin_s : float
        Additional delay that destabilises the loop, ``min PM_i / wc_i`` over all gain crossovers [s].
    crossovers_rad_s : tuple of float
        All gain crossovers found on the grid [rad/s].
    phase_margins_deg : tuple of float
        The phase margin at each of them [deg].
    gain_reduction_margin : float
        Largest ``1/|L|`` below 1 at the phase crossovers [-]: the loop gain may fall to this factor
        (a conditionally stable loop, e.g. with a double integrator, goes unstable below it); 0 if none.
    """

    crossover_rad_s: float
    phase_margin_deg: float
    gain_margin: float
    phase_crossover_rad_s: float
    delay_margin_s: float
    crossovers_rad_s: tuple[float, ...]
    phase_margins_deg: tuple[float, ...] = ()
    gain_reduction_margin: float = 0.0

    @property
    def min_phase_margin_deg(self) -> float:
        """The smallest phase margin over all gain crossovers [deg]."""
        return min(self.phase_margins_deg or (self.phase_margin_deg,))


def _refine(f: Callable[[float], float], w: np.ndarray, idx: np.ndarray) -> list[float]:
    from scipy.optimize import brentq  # here: a stored design's report needs no scipy.optimize (0.2 s)

    out = []
    for i in idx:
        a, b = np.log10(w[i]), np.log10(w[i + 1])
        out.append(10 ** brentq(lambda lw: f(10**lw), a, b, xtol=1e-13))
    return out


def delay_margins(L0, tau_s: float, w_rad_s: np.ndarray | None = None) -> Margins:
    """Gain crossover, phase, gain and delay margins of ``L0(s) exp(-tau s)``.

    Parameters
    ----------
    L0 : LTI
        Rational part of the open loop (SISO), e.g. ``C * G_yu``.
    tau_s : float
        Exact input delay [s].
    w_rad_s : array, optional
        Search grid [rad/s]; default ``1e-3 .. 1e3`` rad/s.
    """
    w = default_grid() if w_rad_s is None else np.asarray(w_rad_s, dtype=float)
    Lw = frequency_response(L0, w, tau_s)
    mag = np.abs(Lw)

    def lmag(x: float) -> float:
        return float(np.log(np.abs(frequency_response(L0, np.array([x]), tau_s))[0]))

    gidx = np.where(np.diff(np.sign(np.log(mag))) != 0)[0]
    if len(gidx) == 0:
        raise DesignError(f"the open loop has no gain crossover in {w[0]:g}..{w[-1]:g} rad/s")
    wcs = _refine(lmag, w, gidx)

    def phase(x: float) -> float:
        return float(np.angle(frequency_response(L0, np.array([x]), tau_s))[0])

    pms = [np.degrees(phase(wc)) + 180.0 for wc in wcs]
    pms = [((pm + 180.0) % 360.0) - 180.0 for pm in pms]  # wrap to [-180, 180)
    delay_margin = min(np.radians(pm % 360.0) / wc for pm, wc in zip(pms, wcs, strict=False))

    # phase crossovers: arg L passes through -180 deg (mod 360); on the unwrapped phase
    ph = np.unwrap(np.angle(Lw))
    k = np.floor((ph + np.pi) / (2 * np.pi))
    pidx = np.where(np.diff(k) != 0)[0]
    gm, wpc = np.inf, np.nan
    gm_down = 0.0
    coarse = 1.0 / np.maximum(mag[pidx], mag[pidx + 1])  # 1/|L| near each crossing, from the grid (within 0.1 %)
    for i, g0 in sorted(zip(pidx, coarse, strict=True), key=lambda t: t[1]):
        if g0 > 1.0 and g0 > PRUNE * gm:  # no crossing further on can beat the best one (the delay's many
            break                         # crossings at high frequency, where |L| is tiny, are never refined)
        target = (max(k[i], k[i + 1])) * 2 * np.pi - np.pi
        a, b = np.log10(w[i]), np.log10(w[i + 1])

        def f(lw: float, i=i, target=target) -> float:
            x = 10**lw
            val = np.angle(frequency_response(L0, np.array([x]), tau_s))[0]
            # continue the unwrapped branch between the two grid points
            ref = ph[i]
            val = val + 2 * np.pi * np.round((ref - val) / (2 * np.pi))
            return val - target

        try:
            from scipy.optimize import brentq

            x = 10 ** brentq(f, a, b, xtol=1e-13)
        except ValueError:
            x = np.sqrt(w[i] * w[i + 1])
        g = 1.0 / np.exp(lmag(x))
        if 1.0 < g < gm:
            gm, wpc = g, x
        elif g < 1.0:
            gm_down = max(gm_down, g)
    return Margins(
        crossover_rad_s=wcs[0],
        phase_margin_deg=float(pms[0]),
        gain_margin=float(gm),
        phase_crossover_rad_s=float(wpc),
        delay_margin_s=float(delay_margin),
        crossovers_rad_s=tuple(wcs),
        phase_margins_deg=tuple(float(pm) for pm in pms),
        gain_reduction_margin=float(gm_down),
    )
