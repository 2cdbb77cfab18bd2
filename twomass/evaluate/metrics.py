"""The paper's metrics (eqs. for e_RMS and the maxima) over the evaluation horizon at Ts."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["METRICS", "METRICS_VERSION", "RunMetrics", "run_metrics"]

METRICS = ("e_rms_mm", "e_max_mm", "u_max_V")
METRICS_VERSION = 1
"""Bump when the definition changes: stored metrics of an older version are stale."""


@dataclass(frozen=True)
class RunMetrics:
    """``e_RMS`` and ``|e_max|`` of ``e = r - y`` [mm] and ``|u_max|`` [V] over ``n`` samples."""

    e_rms_mm: float
    e_max_mm: float
    u_max_V: float
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


def run_metrics(t_s: np.ndarray, r_m: np.ndarray, y_m: np.ndarray, u_V: np.ndarray,
                eval_start_s: float, eval_stop_s: float) -> RunMetrics:
    """Metrics over the samples with ``eval_start <= t < eval_stop`` (a small tolerance absorbs round-off of ``k Ts``).

    ``e_RMS = sqrt(mean(e_n^2))``, ``|e_max| = max |e_n|``, ``|u_max| = max |u_n|``.
    """
    t = np.asarray(t_s, dtype=float)
    tol = 1e-9 * max(1.0, abs(eval_stop_s))
    m = (t >= eval_start_s - tol) & (t < eval_stop_s - tol)
    if not m.any():
        return RunMetrics(float("nan"), float("nan"), float("nan"), 0)
    e = (np.asarray(r_m, dtype=float) - np.asarray(y_m, dtype=float))[m]
    u = np.asarray(u_V, dtype=float)[m]
    return RunMetrics(
        e_rms_mm=float(np.sqrt(np.mean(e**2)) * 1e3),
        e_max_mm=float(np.max(np.abs(e)) * 1e3),
        u_max_V=float(np.max(np.abs(u))),
        n=int(m.sum()),
    )
