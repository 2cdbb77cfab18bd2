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

The gain ``K`` follows the plant (:func:`kpil_gain_for_crossover`): the paper's
213 is its tuning for Table 1's plant of the rule it states, a crossover
"similar to omega_c,inf" (1.49 rad/s) with at least 30 deg of phase margin.
Solved again for a calibrated plant, the loop keeps that crossover; kept
literal, a less damped rig's loop crosses over higher, with little or no margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import control as ct
import numpy as np

from ..config import CROSSOVER_FROM_HINF, Config
from ..errors import DesignError
from ..model import g_yu, low_damped_pole, nominal_delay, pade_nmp_zero

__all__ = ["GAIN_RULES", "FODesign", "design_fo", "kpil_gain_for_crossover", "notch_filter", "oustaloup", "oustaloup_corners",
           "partial_compensator_inverse", "pi_lead"]

GAIN_RULES = ("crossover", "hinf_crossover", "literal")
"""How K_PIL's gain was set: solved for ``crossover_rad_s``, solved for C_inf's crossover, or ``kpil_gain`` as given."""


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


def kpil_gain_for_crossover(shape: ct.TransferFunction, G_yu: ct.TransferFunction, crossover_rad_s: float) -> float:
    """The gain ``K`` [V/m] for which ``K shape G_yu`` crosses 0 dB at ``crossover_rad_s``.

    ``|K shape(j wc) G_yu(j wc)| = 1``; the delay ``exp(-j w tau)`` has unit magnitude, so
    the exact delay does not change the gain (it changes the phase margin the crossover gets).

    Parameters
    ----------
    shape : TransferFunction
        The controller with unit gain, ``C_FO / K`` [V/m per V/m].
    G_yu : TransferFunction
        The plant [m/V].
    crossover_rad_s : float
        The gain crossover to reach [rad/s].
    """
    mag = abs(complex(np.asarray(shape(1j * crossover_rad_s)).item() * np.asarray(G_yu(1j * crossover_rad_s)).item()))
    if not (np.isfinite(mag) and mag > 0):
        raise DesignError(f"the loop has no finite, non-zero gain at {crossover_rad_s:g} rad/s to solve K_PIL's gain for")
    return 1.0 / mag


@dataclass(frozen=True)
class FODesign:
    """The FO controller and its ingredients.

    Attributes
    ----------
    kpil_gain : float
        K_PIL's gain as used [V/m].
    gain_rule : str
        One of :data:`GAIN_RULES`: how that gain was set.
    target_crossover_rad_s : float or None
        The crossover the gain was solved for [rad/s] (None for a literal gain).
    """

    C: ct.TransferFunction            # C_FO [V/m], acting on e = r - y
    K_pil: ct.TransferFunction
    F_pp: ct.TransferFunction
    Q_inv: ct.TransferFunction
    z_rad_s: float                    # Pade NMP zero that is partially compensated
    tau_n_s: float
    kpil_gain: float
    gain_rule: str
    target_crossover_rad_s: float | None


def design_fo(cfg: Config, hinf_crossover_rad_s: float | None = None) -> FODesign:
    """Design ``C_FO`` from the model and ``[design.fo]``.

    Parameters
    ----------
    cfg : Config
        The model (``[plant]``) and the ingredients (``[design.fo]``).
    hinf_crossover_rad_s : float, optional
        The re-synthesised C_inf's crossover [rad/s]: needed when ``crossover_rad_s = "hinf"``.
    """
    d = cfg.design.fo
    tau_n = nominal_delay(cfg.plant)
    z = pade_nmp_zero(tau_n, d.pade_order)
    Q_inv = partial_compensator_inverse(z, d.nu, d.oustaloup_low_rad_s, d.oustaloup_high_rad_s, d.oustaloup_N)
    F_pp = notch_filter(low_damped_pole(cfg.plant), d.fpp_gain, d.fpp_pole_rad_s)
    shape = pi_lead(1.0, d.kpil_zeros_rad_s, d.kpil_pole_rad_s)
    target: float | None
    if d.kpil_gain is not None:
        gain, rule, target = d.kpil_gain, "literal", None
    else:
        if d.crossover_rad_s == CROSSOVER_FROM_HINF:
            if hinf_crossover_rad_s is None:
                raise DesignError('crossover_rad_s = "hinf" needs the crossover of the re-synthesised C_inf')
            rule, target = "hinf_crossover", float(hinf_crossover_rad_s)
        else:
            rule, target = "crossover", float(d.crossover_rad_s)  # type: ignore[arg-type]  # a number unless "hinf"
        gain = kpil_gain_for_crossover(shape * F_pp * Q_inv, g_yu(cfg.plant), target)
    K_pil = pi_lead(gain, d.kpil_zeros_rad_s, d.kpil_pole_rad_s)
    C = ct.tf(K_pil * F_pp * Q_inv)
    C = ct.tf(np.real(C.num[0][0]), np.real(C.den[0][0]), inputs=["e"], outputs=["u"], name="C_FO")
    return FODesign(C=C, K_pil=K_pil, F_pp=F_pp, Q_inv=Q_inv, z_rad_s=z, tau_n_s=tau_n, kpil_gain=float(gain),
                    gain_rule=rule, target_crossover_rad_s=target)
