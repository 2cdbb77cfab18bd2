"""Analysis of a feedback controller on the plant with the exact delay (paper Sec. 3, 4.1)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.rational import zpk_of
from .margins import Margins, delay_margins
from .sensitivity import SydPeak, syd_peak

__all__ = ["ControllerAnalysis", "analyze", "zpk_of"]


@dataclass(frozen=True)
class ControllerAnalysis:
    """Order, margins (exact delay) and disturbance sensitivity of one controller.

    Attributes
    ----------
    order : int
        Number of controller states.
    margins : Margins
        Crossover [rad/s], phase margin [deg], gain margin [-], delay margin [s].
    syd : SydPeak
        ``||S_yd||_inf`` [m/V] and its peak frequency [rad/s].
    zeros, poles : ndarray
        Of the feedback channel as printed (``C_FO``, ``C_inf,2``) [rad/s].
    gain : float
        Leading-coefficient gain of the feedback channel as printed [V/m].
    """

    order: int
    margins: Margins
    syd: SydPeak
    zeros: np.ndarray
    poles: np.ndarray
    gain: float

    def to_dict(self) -> dict:
        m = self.margins
        return {
            "order": self.order,
            "crossover_rad_s": m.crossover_rad_s,
            "phase_margin_deg": m.phase_margin_deg,
            "gain_margin": m.gain_margin,
            "phase_crossover_rad_s": m.phase_crossover_rad_s,
            "delay_margin_s": m.delay_margin_s,
            "syd_hinf_norm": self.syd.norm,
            "syd_peak_rad_s": self.syd.peak_rad_s,
            "zeros": _pairs(self.zeros),
            "poles": _pairs(self.poles),
            "gain": self.gain,
        }


def _pairs(z: np.ndarray) -> list[list[float]]:
    z = np.asarray(z, dtype=complex)
    z = z[np.lexsort((z.imag, z.real))]
    return [[float(v.real), float(v.imag)] for v in z]


def analyze(printed_channel: Any, loop_sign: float, G_yu: Any, tau_s: float, order: int | None = None) -> ControllerAnalysis:
    """Analyse a controller given by its printed feedback channel.

    Parameters
    ----------
    printed_channel : Rational or TransferFunction
        ``C_FO`` or ``C_inf,2`` [V/m].
    loop_sign : float
        ``+1`` if the loop is ``C G`` (FO), ``-1`` if it is ``-C G`` (H-infinity).
    G_yu : LTI
        Plant without the delay [m/V].
    tau_s : float
        Exact delay [s].
    order : int, optional
        Controller order; default the channel's denominator degree.
    """
    C_fb = loop_sign * printed_channel
    margins = delay_margins(C_fb * G_yu, tau_s)
    syd = syd_peak(C_fb, G_yu, tau_s)
    zeros, poles, gain = zpk_of(printed_channel)
    n = len(poles) if order is None else int(order)
    return ControllerAnalysis(order=n, margins=margins, syd=syd, zeros=zeros, poles=poles, gain=gain)
