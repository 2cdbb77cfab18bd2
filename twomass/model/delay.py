"""The dominant input delay ``G_d(s) = exp(-tau s)`` and its Pade approximations."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # python-control takes ~2 s to import: only where a system is built
    import control as ct

__all__ = ["delay_frequency_response", "pade", "pade_nmp_zero"]


def pade(tau_s: float, order: int) -> ct.TransferFunction:
    """All-pass Pade approximation of ``exp(-tau s)`` of the given order."""
    import control as ct

    num, den = ct.pade(tau_s, order)
    return ct.tf(num, den)


def pade_nmp_zero(tau_s: float, order: int = 1) -> float:
    """The smallest right-half-plane zero of the Pade approximation [rad/s] (``2/tau`` for order 1)."""
    import control as ct

    num, _ = ct.pade(tau_s, order)
    zeros = np.roots(num)
    rhp = zeros[zeros.real > 0]
    return float(np.min(np.abs(rhp)))


def delay_frequency_response(w_rad_s: np.ndarray, tau_s: float) -> np.ndarray:
    """``exp(-j w tau)`` on a frequency grid."""
    return np.exp(-1j * np.asarray(w_rad_s) * tau_s)
