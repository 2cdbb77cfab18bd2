"""Closed-loop stability of a loop with an exact input delay.

For the open loop ``L(s) = L0(s) exp(-tau s)`` with a rational, strictly proper
``L0 = N / D``, the closed loop's characteristic roots are the zeros of the
quasi-polynomial ::

    f(s) = D(s) + N(s) exp(-tau s)

(``1 + L = f / D``).  ``f`` is entire, so the argument principle needs no
indentation around the open loop's poles on the imaginary axis (the
integrators): the number of zeros in the closed right half plane is the winding
number of ``f`` along the imaginary axis and a large half circle.  On the half
circle ``|s| = W`` with ``W`` far beyond every root of ``N`` and ``D``,
``|N exp(-tau s)| << |D|`` (strictly proper) and ``D ≈ d_n s^n``, so the arc
adds ``n pi`` and, with ``f(-j w) = conj f(j w)``::

    Z = n / 2 - Δarg_{w: 0 -> W} f(j w) / pi

python-control's ``nyquist_response`` works on rational systems only; the
delay enters here exactly.  The grid is refined until no step turns ``f`` by
more than :data:`MAX_STEP_RAD`, so the count does not depend on the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DesignError

__all__ = ["LoopStability", "loop_stability", "rhp_roots"]

MAX_STEP_RAD = np.pi / 8
"""The largest turn of ``f(j w)`` allowed between two grid points [rad]."""
DELAYED_REL = 1e-3
"""Where ``|N| > DELAYED_REL |D|`` the grid also resolves the delay's turn ``tau w`` to :data:`MAX_STEP_RAD`."""
MARGINAL_REL = 1e-9
"""``|f(j w)| / (|D(j w)| + |N(j w)|)`` below this counts as a root on the imaginary axis [-]."""
_MAX_REFINE = 12


@dataclass(frozen=True)
class LoopStability:
    """Whether ``1 + L0 exp(-tau s)`` has roots in the closed right half plane.

    Attributes
    ----------
    stable : bool
        No closed-loop root with ``Re s >= 0``.
    rhp_roots : int
        Closed-loop roots in the open right half plane.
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
        """``"stable"``, ``"marginally stable"`` or ``"unstable (2 closed-loop roots in the right half plane)"``."""
        if self.stable:
            return "stable"
        if self.marginal and not self.rhp_roots:
            return "marginally stable (a closed-loop root on the imaginary axis)"
        s = "" if self.rhp_roots == 1 else "s"
        return f"unstable ({self.rhp_roots} closed-loop root{s} in the right half plane)"


def _trim(p: np.ndarray) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p, dtype=float))
    nz = np.flatnonzero(np.abs(p) > 0)
    return p[nz[0]:] if nz.size else np.zeros(1)


def _f(N: np.ndarray, D: np.ndarray, tau_s: float, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = 1j * w
    n, d = np.polyval(N, s), np.polyval(D, s)
    return d + n * np.exp(-s * tau_s), np.abs(d) + np.abs(n)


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
    roots = np.concatenate([np.roots(D), np.roots(N) if N.size > 1 else np.zeros(0)])
    scale = max(1.0, float(np.max(np.abs(roots))) if roots.size else 1.0, 1.0 / tau_s if tau_s > 0 else 1.0)
    # far enough that |N/D| << 1 on the arc: D ~ d_n s^n dominates N by a factor W^(deg D - deg N)
    W = 1e3 * scale * max(1.0, (abs(N[0]) / abs(D[0])) ** (1.0 / (n - N.size + 1)))
    w = np.concatenate([[0.0], np.logspace(np.log10(scale) - 9, np.log10(W), 20001)])
    for _ in range(_MAX_REFINE):
        fw, size = _f(N, D, tau_s, w)
        if np.any(np.abs(fw) <= MARGINAL_REL * size):
            return 0, True
        step = np.abs(np.angle(fw[1:] / fw[:-1]))
        # where the delayed term matters, the delay's own turn per step is bounded too (no full turn hides in a step)
        delayed = np.abs(np.polyval(N, 1j * w)) > DELAYED_REL * np.abs(np.polyval(D, 1j * w))
        rot = tau_s * np.diff(w) * (delayed[1:] | delayed[:-1])
        bad = np.flatnonzero((step > MAX_STEP_RAD) | (rot > MAX_STEP_RAD))
        if not bad.size:
            break
        extra = (w[bad, None] + (w[bad + 1] - w[bad])[:, None] * np.linspace(0, 1, 17)[None, 1:-1]).ravel()
        w = np.sort(np.concatenate([w, extra]))
    else:
        raise DesignError("the closed-loop stability test did not converge (a root too close to the imaginary axis?)")
    turn = float(np.sum(np.angle(fw[1:] / fw[:-1])))
    z = n / 2.0 - turn / np.pi
    zi = int(round(z))
    if abs(z - zi) > 0.05 or zi < 0:
        raise DesignError(f"the closed-loop stability test gave a non-integer root count ({z:.3f})")
    return zi, False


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
