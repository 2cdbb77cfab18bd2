"""Steady-state detection on recorded data (the settling criterion of ``identify ku``).

The command carries the square-wave jitter of Sec. 4 (``A_j = 0.4 V`` at
``w_j = 450 rad/s``) and the measurement carries sensor noise, so neither
``y`` nor ``u`` is ever constant sample by sample.  The criterion therefore
works on *jitter-period means*: the record is cut into consecutive blocks of
one jitter period ``T_j = 2 pi / w_j`` (rounded to whole samples), and a
window is ``n_w = round(settle_window_s / T_j)`` such blocks long, i.e. an
integer number of jitter periods, so that the jitter averages out of every
mean taken over it.

A window of blocks ``b .. b + n_w - 1`` is **steady** when

1. the reference is constant over it (the move has ended),
2. ``max_b |r_b - y_b| < settle_tolerance_m``: the load is at the reference,
3. ``max_b y_b - min_b y_b < settle_tolerance_m``: the load does not move,
4. ``|mean(u, first half) - mean(u, second half)| < settle_tolerance_V``:
   the command does not drift (no integrator still winding up, e.g. against
   static friction),

with ``r_b, y_b`` the block means.  The run has **settled** at the first
window from which every later window of the record is steady as well (a
transient that passes through the tolerance band does not count).  The steady
state is then read from that window: ``x1,ss = x3,ss = mean(y)`` and
``u_ss = mean(u)`` over exactly ``round(n_w T_j / Ts)`` samples from its start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = ["SettleCriterion", "SteadyState", "find_steady_state"]


@dataclass(frozen=True)
class SettleCriterion:
    """The parameters of the settling criterion (see the module docstring).

    Attributes
    ----------
    window_s : float
        Requested window length [s]; rounded to an integer number of jitter periods.
    tolerance_m : float
        Bound on ``|r - y|`` and on the spread of ``y`` over the window [m].
    tolerance_V : float
        Bound on the drift of the mean command between the window's halves [V].
    jitter_freq_rad_s : float
        Jitter frequency ``w_j`` [rad/s]; sets the block length.
    Ts_s : float
        Sample time [s].
    """

    window_s: float
    tolerance_m: float
    tolerance_V: float
    jitter_freq_rad_s: float
    Ts_s: float

    @property
    def period_s(self) -> float:
        """Jitter period ``T_j = 2 pi / w_j`` [s]."""
        return 2.0 * np.pi / self.jitter_freq_rad_s

    @property
    def block_samples(self) -> int:
        """Samples per block, one jitter period rounded to whole samples [-]."""
        return max(1, int(round(self.period_s / self.Ts_s)))

    @property
    def window_periods(self) -> int:
        """Window length in jitter periods (blocks) [-]."""
        return max(2, int(round(self.window_s / self.period_s)))

    @property
    def window_samples(self) -> int:
        """Samples over which the steady state is averaged: ``round(n_w T_j / Ts)`` [-]."""
        return max(2, int(round(self.window_periods * self.period_s / self.Ts_s)))

    def describe(self) -> dict:
        return {
            "window_s": self.window_samples * self.Ts_s,
            "window_jitter_periods": self.window_periods,
            "block_samples": self.block_samples,
            "tolerance_m": self.tolerance_m,
            "tolerance_V": self.tolerance_V,
            "rule": ("jitter-period means over a window of an integer number of jitter periods: "
                     "r constant, max|r_b - y_b| < tol_m, max y_b - min y_b < tol_m, "
                     "|mean u (1st half) - mean u (2nd half)| < tol_V; settled at the first window "
                     "from which every later window satisfies this"),
        }


@dataclass(frozen=True)
class SteadyState:
    """A detected steady state.

    Attributes
    ----------
    settled : bool
        False if no window up to the end of the record qualifies (then the
        values below describe the last window, for diagnostics).
    t_settle_s : float
        Start of the first steady window [s] (from the start of the record).
    t_stop_s : float
        End of that window [s].
    y_ss_m, r_ss_m : float
        Mean load position and reference over the window [m].
    u_ss_V : float
        Mean command over the window [V].
    x1_ss_m : float
        Mean active-mass position over the window if the driver records it, else NaN [m].
    y_spread_m, error_max_m, u_drift_V : float
        The criterion's quantities in the reported window.
    """

    settled: bool
    t_settle_s: float
    t_stop_s: float
    y_ss_m: float
    r_ss_m: float
    u_ss_V: float
    x1_ss_m: float
    y_spread_m: float
    error_max_m: float
    u_drift_V: float


def _block_means(x: np.ndarray, k0: int, nb: int, nblk: int) -> np.ndarray:
    return x[k0:k0 + nblk * nb].reshape(nblk, nb).mean(axis=1)


def find_steady_state(t_s: np.ndarray, r_m: np.ndarray, y_m: np.ndarray, u_V: np.ndarray, crit: SettleCriterion,
                      t_from_s: float = 0.0, x1_m: np.ndarray | None = None) -> SteadyState:
    """Apply the settling criterion to one recorded run.

    Parameters
    ----------
    t_s, r_m, y_m, u_V : ndarray
        Time [s], reference [m], measured load position [m] and command [V], one value per sample.
    crit : SettleCriterion
        Window and tolerances.
    t_from_s : float
        Only windows starting at or after this time are considered [s] (e.g. the end of the move).
    x1_m : ndarray, optional
        Active-mass position [m] if known (NaN otherwise); only reported.

    Returns
    -------
    SteadyState
        ``settled`` tells whether the criterion was met; never raises for an unsettled record.
    """
    t = np.asarray(t_s, dtype=float)
    r, y, u = (np.asarray(a, dtype=float) for a in (r_m, y_m, u_V))
    nb, nw, ns = crit.block_samples, crit.window_periods, crit.window_samples
    k0 = int(np.searchsorted(t, t_from_s - 0.5 * crit.Ts_s))
    nblk = (y.size - k0) // nb
    if nblk < nw or y.size - k0 < ns:
        raise ValueError(f"record too short for a {crit.window_samples * crit.Ts_s:.3f} s window after t = {t_from_s:.3f} s")
    yb = _block_means(y, k0, nb, nblk)
    rb = _block_means(r, k0, nb, nblk)
    r_lo = r[k0:k0 + nblk * nb].reshape(nblk, nb).min(axis=1)
    r_hi = r[k0:k0 + nblk * nb].reshape(nblk, nb).max(axis=1)
    Y = sliding_window_view(yb, nw)
    E = sliding_window_view(np.abs(rb - yb), nw)
    spread = Y.max(axis=1) - Y.min(axis=1)
    err = E.max(axis=1)
    r_flat = sliding_window_view(r_hi, nw).max(axis=1) - sliding_window_view(r_lo, nw).min(axis=1) <= 1e-12 * max(1.0, np.max(np.abs(r)))
    # u drift between the halves of each window (cumulative sums: O(n))
    cu = np.concatenate([[0.0], np.cumsum(u[k0:])])
    starts = k0 + np.arange(spread.size) * nb
    starts = starts[starts + ns <= u.size]
    m = starts.size
    half = ns // 2
    rel = starts - k0
    first = (cu[rel + half] - cu[rel]) / half
    second = (cu[rel + ns] - cu[rel + half]) / (ns - half)
    drift = np.abs(second - first)
    spread, err, r_flat = spread[:m], err[:m], r_flat[:m]
    ok = r_flat & (err < crit.tolerance_m) & (spread < crit.tolerance_m) & (drift < crit.tolerance_V)
    bad = np.flatnonzero(~ok)
    i = 0 if bad.size == 0 else int(bad[-1]) + 1
    settled = i < m
    if not settled:
        i = m - 1
    ks = int(starts[i])
    sl = slice(ks, ks + ns)
    x1 = np.nan if x1_m is None else float(np.mean(np.asarray(x1_m, dtype=float)[sl]))
    return SteadyState(
        settled=bool(settled),
        t_settle_s=float(t[ks]),
        t_stop_s=float(t[ks] + ns * crit.Ts_s),
        y_ss_m=float(np.mean(y[sl])),
        r_ss_m=float(np.mean(r[sl])),
        u_ss_V=float(np.mean(u[sl])),
        x1_ss_m=x1,
        y_spread_m=float(spread[i]),
        error_max_m=float(err[i]),
        u_drift_V=float(drift[i]),
    )
