"""FO loop shaping with partial compensation of the Pade NMP zero (paper Sec. 3.2).

``C_FO = K_PIL * F_pp * Q~^-1`` where

* ``Q~^-1 ∝ (s + z)^(-1/nu)`` partially compensates the non-minimum-phase zero
  ``z`` of the Pade approximation of the delay.  It is realised as
  ``(s + z)^(1 - 1/nu) / (s + z)``, with ``(s + z)^(1-1/nu)`` the Oustaloup
  approximation of ``p^(1-1/nu)`` in the shifted variable ``p = s + z``, and
  normalised to unit DC gain;
* ``F_pp = g (s^2 + 2 zeta0 w0 s + w0^2) / (s + p)`` notches the plant's
  low-damped pole pair (taken from the model);
* ``K_PIL = K (s + z1)(s + z2) / (s (s + p_lead))`` is the PI-lead part.
"""

from __future__ import annotations

from dataclasses import dataclass

import control as ct
import numpy as np

from ..config import Config
from ..model import low_damped_pole, nominal_delay, pade_nmp_zero

__all__ = ["FODesign", "design_fo", "notch_filter", "oustaloup", "oustaloup_corners", "partial_compensator_inverse", "pi_lead"]


def oustaloup_corners(alpha: float, w_low_rad_s: float, w_high_rad_s: float, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Zero and pole corner frequencies ``w'_k, w_k`` (k = -N..N) of Oustaloup's filter for ``s^alpha`` [rad/s]."""
    k = np.arange(-N, N + 1)
    ratio = w_high_rad_s / w_low_rad_s
    wz = w_low_rad_s * ratio ** ((k + N + 0.5 * (1 - alpha)) / (2 * N + 1))
    wp = w_low_rad_s * ratio ** ((k + N + 0.5 * (1 + alpha)) / (2 * N + 1))
    return wz, wp


def oustaloup(alpha: float, w_low_rad_s: float, w_high_rad_s: float, N: int, shift_rad_s: float = 0.0) -> ct.TransferFunction:
    """Oustaloup approximation of ``p^alpha`` in ``p = s + shift`` over ``[w_low, w_high]``.

    ``p^alpha ≈ w_high^alpha * prod_k (p + w'_k) / (p + w_k)``.
    """
    wz, wp = oustaloup_corners(alpha, w_low_rad_s, w_high_rad_s, N)
    gain = w_high_rad_s**alpha
    return ct.zpk(-(shift_rad_s + wz), -(shift_rad_s + wp), gain)


def partial_compensator_inverse(z_rad_s: float, nu: float, w_low_rad_s: float, w_high_rad_s: float, N: int) -> ct.TransferFunction:
    """``Q~^-1_{z,nu} ∝ (s+z)^(-1/nu) = (s+z)^(1-1/nu) / (s+z)``, unit DC gain."""
    q = oustaloup(1.0 - 1.0 / nu, w_low_rad_s, w_high_rad_s, N, shift_rad_s=z_rad_s) * ct.zpk([], [-z_rad_s], 1.0)
    return q / ct.dcgain(q)


def notch_filter(pole: complex, gain_s: float, pole_rad_s: float) -> ct.TransferFunction:
    """``F_pp = gain (s - p)(s - conj p) / (s + pole)``: zeros on the plant's low-damped pair."""
    return ct.zpk([pole, np.conj(pole)], [-pole_rad_s], gain_s)


def pi_lead(gain: float, zeros_rad_s, lead_pole_rad_s: float) -> ct.TransferFunction:
    """``K_PIL = gain prod (s + z_i) / (s (s + p_lead))``."""
    return ct.zpk([-z for z in zeros_rad_s], [0.0, -lead_pole_rad_s], gain)


@dataclass(frozen=True)
class FODesign:
    """The FO controller and its ingredients."""

    C: ct.TransferFunction            # C_FO [V/m], acting on e = r - y
    K_pil: ct.TransferFunction
    F_pp: ct.TransferFunction
    Q_inv: ct.TransferFunction
    z_rad_s: float                    # Pade NMP zero that is partially compensated
    tau_n_s: float


def design_fo(cfg: Config) -> FODesign:
    """Design ``C_FO`` from the model and ``[design.fo]``."""
    d = cfg.design.fo
    tau_n = nominal_delay(cfg.plant)
    z = pade_nmp_zero(tau_n, d.pade_order)
    Q_inv = partial_compensator_inverse(z, d.nu, d.oustaloup_low_rad_s, d.oustaloup_high_rad_s, d.oustaloup_N)
    F_pp = notch_filter(low_damped_pole(cfg.plant), d.fpp_gain, d.fpp_pole_rad_s)
    K_pil = pi_lead(d.kpil_gain, d.kpil_zeros_rad_s, d.kpil_pole_rad_s)
    C = ct.tf(K_pil * F_pp * Q_inv)
    C = ct.tf(np.real(C.num[0][0]), np.real(C.den[0][0]), inputs=["e"], outputs=["u"], name="C_FO")
    return FODesign(C=C, K_pil=K_pil, F_pp=F_pp, Q_inv=Q_inv, z_rad_s=z, tau_n_s=tau_n)
