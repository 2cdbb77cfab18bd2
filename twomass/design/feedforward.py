"""Flatness-based feedforward for the FO loop (paper eq. for ``u*``).

``y = x3`` has relative degree ``rho = 3`` (``C B = C A B = 0``).  For a
reference ``r`` known ahead with derivatives up to ``r^(rho)``::

    u*(t) = (r^(rho)(t) - C A^rho x*(t)) / (C A^(rho-1) B)

where ``x*`` is the state that fits the reference: ``x* = (sI - A)^-1 B G^-1 r``.
Each entry of ``(sI - A)^-1 B / G`` splits into a polynomial part (a
combination of ``r, r', r''``) and a strictly proper part whose poles are the
plant's zeros (the stable zero dynamics, here the fast zero at ``-k/zeta``),
which filters ``r``.  Nothing here is specific to the two-mass numbers.
"""

from __future__ import annotations

import numpy as np

from ..config import PlantParams
from ..errors import DesignError
from ..model import state_matrices

__all__ = ["flatness_feedforward", "relative_degree", "state_fitting_reference"]


def relative_degree(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> int:
    """Smallest ``rho`` with ``C A^(rho-1) B != 0``."""
    n = A.shape[0]
    Ak = np.eye(n)
    scale = float(np.linalg.norm(C) * np.linalg.norm(B))
    for rho in range(1, n + 1):
        if abs((C @ Ak @ B).item()) > 1e-12 * scale * max(1.0, float(np.linalg.norm(Ak))):
            return rho
        Ak = Ak @ A
    raise DesignError("the output does not depend on the input (infinite relative degree)")


def _state_transfer_numerators(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerators ``N_i(s)`` and denominator ``det(sI - A)`` of ``(sI - A)^-1 B``."""
    from scipy import signal  # imported only where a feedforward is computed (the design store keeps it)

    n = A.shape[0]
    num, den = signal.ss2tf(A, B, np.eye(n), np.zeros((n, 1)))
    return np.atleast_2d(num), den


def _trim(poly: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Drop leading coefficients that are round-off (below ``rtol`` of the largest)."""
    poly = np.asarray(poly, dtype=float)
    big = np.max(np.abs(poly))
    i = int(np.argmax(np.abs(poly) > rtol * big))
    return poly[i:]


def _ascending_division(num: np.ndarray, den: np.ndarray, terms: int) -> tuple[np.ndarray, np.ndarray]:
    """Divide polynomials in ascending powers: ``num = den * q + s^terms * c``.

    Coefficients are given highest power first (numpy convention); ``q`` has
    ``terms`` coefficients (lowest power first) and ``c`` is returned highest
    power first.  Needs ``den(0) != 0``.
    """
    n = np.asarray(num, dtype=float)[::-1]
    d = np.asarray(den, dtype=float)[::-1]
    if d[0] == 0.0:
        raise DesignError("flatness feedforward: the plant has a zero at s = 0")
    q = np.zeros(terms)
    for k in range(terms):
        acc = n[k] if k < n.size else 0.0
        for j in range(1, min(k, d.size - 1) + 1):
            acc -= d[j] * q[k - j]
        q[k] = acc / d[0]
    prod = np.convolve(d, q)
    size = max(n.size, prod.size)
    rem = np.zeros(size)
    rem[: n.size] += n
    rem[: prod.size] -= prod
    c = rem[terms:]
    return q, _trim(c[::-1], 1e-14) if np.any(c) else np.zeros(1)


def state_fitting_reference(p: PlantParams, t_s: np.ndarray, r_derivs: np.ndarray) -> np.ndarray:
    """The state ``x*(t)`` that makes ``y = r`` [SI], shape ``(n, len(t))``.

    ``x*_i = (N_i / N_G) r`` with ``(sI - A)^-1 B = N / det`` and ``G = N_G / det``.
    Dividing in ascending powers, ``N_i = N_G q_i + s^rho c_i``, gives
    ``x*_i = sum_k q_ik r^(k) + (c_i / N_G) r^(rho)``: a combination of the
    reference's derivatives plus the zero dynamics driven by ``r^(rho)``, which
    is zero while the reference rests.

    Parameters
    ----------
    t_s : array
        Uniform time grid [s]; the reference is at rest at ``t_s[0]``.
    r_derivs : array, shape (rho + 1, len(t))
        ``r, r', ..., r^(rho)`` on the grid [m, m/s, ...].
    """
    from scipy import signal

    sm = state_matrices(p)
    A, B, C = sm.A, sm.B, sm.C
    rho = relative_degree(A, B, C)
    num_x, _ = _state_transfer_numerators(A, B)
    num_g = _trim(signal.ss2tf(A, B, C, np.zeros((1, 1)))[0][0])
    if np.any(np.roots(num_g).real >= 0):
        raise DesignError("flatness feedforward needs stable zero dynamics; the plant has zeros in the closed right half-plane")
    t = np.asarray(t_s, dtype=float)
    Ts = float(t[1] - t[0])
    if not np.allclose(np.diff(t), Ts, rtol=1e-9, atol=1e-12):
        raise DesignError("the feedforward needs a uniform time grid")
    n = A.shape[0]
    x = np.zeros((n, t.size))
    for i in range(n):
        q, c = _ascending_division(num_x[i], num_g, rho)
        for k in range(rho):
            x[i] += q[k] * r_derivs[k]
        if np.any(c):
            # exact for an input that is linear between samples (first-order hold)
            numd, dend, _ = signal.cont2discrete((c, num_g), Ts, method="foh")
            x[i] += signal.lfilter(np.ravel(numd), dend, r_derivs[rho])
    return x


def flatness_feedforward(p: PlantParams, t_s: np.ndarray, r_derivs: np.ndarray) -> np.ndarray:
    """``u*(t) = (r^(rho) - C A^rho x*) / (C A^(rho-1) B)`` [V] on the grid ``t_s``.

    ``r_derivs`` holds ``r, r', ..., r^(rho)`` (rows) on ``t_s``.  To issue the
    feedforward ahead of a delay, evaluate the reference at ``t + tau``.
    """
    sm = state_matrices(p)
    A, B, C = sm.A, sm.B, sm.C
    rho = relative_degree(A, B, C)
    if r_derivs.shape[0] < rho + 1:
        raise DesignError(f"the feedforward needs the reference and its first {rho} derivatives")
    x = state_fitting_reference(p, t_s, r_derivs[: rho + 1])
    CA = C @ np.linalg.matrix_power(A, rho)
    CAB = (C @ np.linalg.matrix_power(A, rho - 1) @ B).item()
    return (r_derivs[rho] - (CA @ x)[0]) / CAB
