"""The stability verdict of a run on the nonlinear twin.

An unstable loop on the twin does not blow up: it settles into a limit cycle
bounded by the end stops of the active mass (and, further out, the input
limits), inside the stroke watchdog, so such a run ends ``complete`` with a
few mm of e_RMS.  The verdict looks at two windows of ``window_s`` at the end
of the run, ``prev`` and ``last``:

1. **watchdog** -- the stroke watchdog ended the run; **diverged** -- its
   command or measurement became NaN or infinite, which ended it (as it ends a
   single run, ``aborted`` with a reason ``"diverged: ..."``): both before all else;
2. **saturated** -- in ``last`` the actuator is at a limit (command at
   ``u_min``/``u_max`` or the active mass at an end stop) in at least
   ``limit_fraction`` of the samples: the loop rides on its limits;
3. **not-decaying** (tracking only, whose excitation is over before the windows)
   -- the error oscillation does not decay: ``std(e)`` over ``last`` is at
   least ``decay_ratio`` times that over ``prev`` while it is at least
   ``floor_mm`` (25x the sensor noise by default): a growing oscillation, or a
   limit cycle that has not reached the limits.

Anything else is **stable**.  For the disturbance protocol the excitation
lasts to the end, so rule 3 does not apply there (an oscillation that grows
but stays off the limits within the run is not detected); docs/design.md
gives the numbers behind the thresholds.
"""

from __future__ import annotations

import numpy as np

from ..drivers.lanes import LaneStats
from ..errors import InputError
from ..experiments.plan import ExperimentPlan
from .criterion import VERDICT_VERSION, VERDICTS, VerdictCriterion

__all__ = ["VERDICTS", "VERDICT_VERSION", "classify", "verdict_windows"]


def verdict_windows(plan: ExperimentPlan, crit: VerdictCriterion, quiet_from_s: float | None) -> tuple[int, int, int]:
    """Sample indices ``(p0, p1, p2)`` of ``prev = [p0, p1)`` and ``last = [p1, p2)``, ending with the plan.

    Parameters
    ----------
    plan : ExperimentPlan
    crit : VerdictCriterion
    quiet_from_s : float or None
        Time [s] after which the protocol's excitation is over (tracking: the end of the
        transition); both windows must lie after it.  None: the excitation lasts (disturbance),
        and both windows must lie in the evaluation window.

    Raises
    ------
    InputError
        If the run is too short for the two windows.
    """
    w = round(crit.window_s / plan.Ts_s)
    p2 = plan.n_samples
    p1, p0 = p2 - w, p2 - 2 * w
    start = quiet_from_s if quiet_from_s is not None else plan.eval_start_s
    if w < 2 or p0 * plan.Ts_s < start - 1e-9:
        what = "after the end of the transition" if quiet_from_s is not None else "inside the evaluation window"
        raise InputError(f"the verdict's two windows of {crit.window_s:g} s must lie {what} (from {start:g} s) of the "
                         f"{p2 * plan.Ts_s:g} s {plan.protocol} run; lower sweep.verdict.window_s")
    return p0, p1, p2


def classify(stats: LaneStats, crit: VerdictCriterion, growth_rule: bool) -> tuple[np.ndarray, np.ndarray]:
    """The verdict of each lane: ``(stable, verdict)`` arrays (bool, and one of :data:`VERDICTS`).

    Parameters
    ----------
    stats : LaneStats
    crit : VerdictCriterion
    growth_rule : bool
        Apply rule 3 (the protocol's excitation is over before the windows: tracking).
    """
    n = stats.watchdog.size
    verdict = np.full(n, "stable", dtype=object)
    lim = np.nan_to_num(stats.limit_fraction, nan=0.0)
    if growth_rule:
        with np.errstate(invalid="ignore"):
            grow = (stats.sigma_last_mm >= crit.decay_ratio * stats.sigma_prev_mm) & (stats.sigma_last_mm >= crit.floor_mm)
        verdict[np.nan_to_num(grow, nan=0.0).astype(bool)] = "not-decaying"
    verdict[lim >= crit.limit_fraction] = "saturated"
    verdict[stats.watchdog] = "watchdog"
    verdict[stats.diverged] = "diverged"
    return verdict == "stable", verdict
