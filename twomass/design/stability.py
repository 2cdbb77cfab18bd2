"""Closed-loop stability of a loop with an exact input delay.

For the open loop ``L(s) = L0(s) exp(-tau s)`` with a rational, strictly proper
``L0 = N / D``, the closed loop's characteristic roots are the zeros of the
quasi-polynomial ::

    f(s) = D(s) + N(s) exp(-tau s) = D(s) (1 + L(s))

``f`` is entire, so the argument principle needs no indentation around the
open loop's poles on the imaginary axis (the integrators): the number of its
zeros right of the line ``Re s = delta`` (``delta = 0``, or a hair to the right
when a root sits on the imaginary axis) is its winding along that line and a
large half circle.  On the half circle ``|s| = W``, with ``W`` far beyond every
root of ``N`` and ``D``, ``|N exp(-tau s)| << |D|`` (strictly proper) and
``D ≈ d_n s^n``, so the arc adds ``n pi`` and, with ``f(delta - j w) = conj
f(delta + j w)``::

    Z = n / 2 - Δarg_{w: 0 -> W} f(delta + j w) / pi

The turn of ``f`` from one grid point to the next is computed as a product of
ratios near 1 (one per root of ``D``, times that of ``1 + L`` with ``L`` from its
roots), never from ``D`` itself, which overflows for high orders at ``W``.  The
grid is dense around every lightly damped pole and zero of ``L0`` and refined
until no step turns ``f`` by more than :data:`MAX_STEP_RAD`; a root of ``f`` closer
to the axis than the grid resolves may still hide (python-control's
``nyquist_response`` works on rational systems only; here the delay enters exactly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DesignError

__all__ = ["LoopStability", "loop_stability", "rhp_roots"]

MAX_STEP_RAD = np.pi / 8
"""The largest turn of ``f(j w)`` allowed between two grid points [rad]."""
DELAYED_REL = 1e-3
"""Where ``|L0| > DELAYED_REL`` the grid also resolves the delay's turn ``tau w`` to :data:`MAX_STEP_RAD`."""
MARGINAL_REL = 1e-9
"""``|1 + L| / (1 + |L|)`` below this counts as a root on the line of the contour [-]."""
_MAX_REFINE = 14


@dataclass(frozen=True)
class LoopStability:
    """Whether ``1 + L0 exp(-tau s)`` has roots in the closed right half plane.

    Attributes
    ----------
    stable : bool
        No closed-loop root with ``Re s >= 0``.
    rhp_roots : int
        Closed-loop roots in the open right half plane (right of the axis; those on it not counted).
    marginal : bool
        A root lies on the imaginary axis (to :data:`MARGINAL_REL`).
    tau_s : float
        The delay the loop was checked with [s].
    """

    stable: bool
    rhp_roots: int
    marginal: bool
    tau_s: float

    def describe(self) -> str:
        """``"stable"``, ``"marginally stable ..."`` or ``"unstable (2 closed-loop roots in the right half plane)"``."""
        if self.stable:
            return "stable"
        if not self.rhp_roots:
            return "marginally stable (a closed-loop root on the imaginary axis)"
        s = "" if self.rhp_roots == 1 else "s"
        extra = ", and one on the imaginary axis" if self.marginal else ""
        return f"unstable ({self.rhp_roots} closed-loop root{s} in the right half plane{extra})"


def _trim(p: np.ndarray) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p, dtype=float))
    nz = np.flatnonzero(np.abs(p) > 0)
    return p[nz[0]:] if nz.size else np.zeros(1)


class _Loop:
    """``L0 = gain prod(s - z) / prod(s - p)`` and the delay, evaluated without overflow."""

    def __init__(self, N: np.ndarray, D: np.ndarray, tau_s: float) -> None:
        self.z = np.roots(N) if N.size > 1 else np.zeros(0, dtype=complex)
        self.p = np.roots(D)
        self.gain = float(N[0] / D[0])
        self.log_gain = np.log(abs(self.gain))
        self.tau_s = tau_s

    def one_plus_L(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``1 + L(s)`` and ``|L(s)|``: ``L`` as a product of factors near 1 (each zero paired with a pole) and
        of the unpaired poles' ``1/(s - p)``, which can only underflow."""
        m = self.z.size
        with np.errstate(under="ignore"):
            L = self.gain * np.prod((s[:, None] - self.z[None, :]) / (s[:, None] - self.p[None, :m]), axis=1)
            L = L / np.prod(s[:, None] - self.p[None, m:], axis=1) if m < self.p.size else L
            L = L * np.exp(-s * self.tau_s)
        return 1.0 + L, np.abs(L)

    def turns(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per grid step, the turn of ``f = D (1 + L)`` [rad]; ``|1+L| / (1+|L|)`` and ``|L|`` at each point."""
        opl, mag = self.one_plus_L(s)
        ratio_d = np.prod((s[1:, None] - self.p[None, :]) / (s[:-1, None] - self.p[None, :]), axis=1)
        step = np.angle(ratio_d) + np.angle(opl[1:] / opl[:-1])
        return step, np.abs(opl) / (1.0 + mag), mag


def _count(loop: _Loop, n: int, W: float, scale: float, delta: float) -> tuple[int, bool]:
    """Zeros of ``f`` right of ``Re s = delta``, and whether one lies on that line."""
    # from a frequency so low that f turns by nothing below it (not 0 itself: D's factors vanish at its integrators)
    w = np.logspace(np.log10(scale) - 9, np.log10(W), 4001)
    light = [r for r in np.concatenate([loop.p, loop.z]) if abs(r.real) < abs(r.imag)]  # lightly damped pole or zero
    if light:  # dense around each: the phase of its factor turns by pi within a few |Re r|
        extra = [abs(r.imag) + max(abs(r.real), 1e-12 * abs(r.imag)) * np.linspace(-8, 8, 161) for r in light]
        w = np.unique(np.concatenate([w, np.abs(np.concatenate(extra))]))
    for _ in range(_MAX_REFINE):
        s = delta + 1j * w
        step, rel, mag = loop.turns(s)
        if np.any(rel <= MARGINAL_REL):
            return 0, True
        delayed = mag > DELAYED_REL  # where the delayed term matters, the delay's own turn per step is bounded too
        rot = loop.tau_s * np.diff(w) * (delayed[1:] | delayed[:-1])
        bad = np.flatnonzero((np.abs(step) > MAX_STEP_RAD) | (rot > MAX_STEP_RAD))
        if not bad.size:
            break
        fill = (w[bad, None] + (w[bad + 1] - w[bad])[:, None] * np.linspace(0, 1, 17)[None, 1:-1]).ravel()
        w = np.sort(np.concatenate([w, fill]))
    else:
        raise DesignError("the closed-loop stability test did not converge (a root too close to the imaginary axis?)")
    z = n / 2.0 - float(np.sum(step)) / np.pi
    zi = int(round(z))
    if abs(z - zi) > 0.05 or zi < 0:
        raise DesignError(f"the closed-loop stability test gave a non-integer root count ({z:.3f})")
    return zi, False


def rhp_roots(num: np.ndarray, den: np.ndarray, tau_s: float) -> tuple[int, bool]:
    """Zeros of ``den(s) + num(s) exp(-tau s)`` with ``Re s > 0``, and whether one lies on the imaginary axis.

    Parameters
    ----------
    num, den : array_like
        Polynomial coefficients of ``L0 = num / den``, highest power first; ``deg num < deg den``.
    tau_s : float
        Exact delay, ``>= 0`` [s].

    Raises
    ------
    DesignError
        If ``L0`` is not strictly proper, the coefficients are not finite, or the count does not converge.
    """
    N, D = _trim(num), _trim(den)
    if not (np.all(np.isfinite(N)) and np.all(np.isfinite(D))):
        raise DesignError("the open loop has non-finite coefficients")
    if not tau_s >= 0 or not np.isfinite(tau_s):
        raise DesignError(f"the delay must be finite and >= 0, got {tau_s:g} s")
    n = D.size - 1
    if n < 1 or N.size - 1 >= n:
        raise DesignError("the open loop must be strictly proper for the stability test")
    if not np.any(N):  # no feedback: the closed loop's roots are D's
        re = np.roots(D).real
        return int(np.sum(re > 0)), bool(np.any(np.abs(re) <= MARGINAL_REL))
    loop = _Loop(N, D, tau_s)
    roots = np.concatenate([loop.p, loop.z])
    scale = max(1.0, float(np.max(np.abs(roots))) if roots.size else 1.0, 1.0 / tau_s if tau_s > 0 else 1.0)
    # far enough that |N/D| << 1 on the arc: D ~ d_n s^n dominates N by a factor W^(deg D - deg N)
    W = 1e3 * scale * max(1.0, float(np.exp(loop.log_gain)) ** (1.0 / (n - N.size + 1)))
    count, marginal = _count(loop, n, W, scale, 0.0)
    if not marginal:
        return count, False
    # a root on the axis: count those strictly right of it on a line a hair to the right
    count, again = _count(loop, n, W, scale, 1e-7 * scale)
    if again:
        raise DesignError("the closed-loop stability test met roots on the imaginary axis that it cannot separate")
    return count, True


def loop_stability(L0, tau_s: float) -> LoopStability:
    """Closed-loop stability of ``L0(s) exp(-tau s)`` in negative feedback.

    Parameters
    ----------
    L0 : control.TransferFunction
        Rational part of the open loop (SISO, strictly proper), e.g. ``C_fb * G_yu``.
    tau_s : float
        Exact loop delay [s].

    Returns
    -------
    LoopStability
    """
    z, marginal = rhp_roots(np.real(L0.num[0][0]), np.real(L0.den[0][0]), tau_s)
    return LoopStability(stable=(z == 0 and not marginal), rhp_roots=z, marginal=marginal, tau_s=float(tau_s))
