"""The paper's specification as a verdict on a design (paper Sec. 3).

"A minimum phase margin of 30° is to be achieved to allow for delay
uncertainties": every gain crossover of the loop with the nominal delay keeps
at least ``min_phase_margin_deg``, optionally the gain margin at least
``min_gain_margin``, and the closed loop is stable, with the exact delay, at
every delay the protocols run (``0.9, 1.0, 1.1 tau_n``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .margins import Margins
from .stability import LoopStability, loop_stability

__all__ = ["SpecVerdict", "check_spec"]


@dataclass(frozen=True)
class SpecVerdict:
    """Whether a design meets the specification, and why not.

    Attributes
    ----------
    ok : bool
        No violation.
    violations : tuple of str
        One line each, e.g. ``"phase margin 27.5° at 1.877 rad/s is below the specified 30°"``.
    min_phase_margin_deg : float
        The specification's phase margin [deg].
    min_gain_margin : float or None
        The specification's gain margin [-] (None: not specified).
    stability : dict
        ``delay factor -> LoopStability`` at each protocol delay.
    """

    ok: bool
    violations: tuple[str, ...]
    min_phase_margin_deg: float
    min_gain_margin: float | None
    stability: dict[float, LoopStability] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """``{"ok", "violations", "min_phase_margin_deg", "min_gain_margin", "stability"}``, JSON-ready
        (``stability``: delay factor as text -> ``{"stable", "rhp_roots", "tau_s"}``)."""
        return {
            "ok": self.ok,
            "violations": list(self.violations),
            "min_phase_margin_deg": self.min_phase_margin_deg,
            "min_gain_margin": self.min_gain_margin,
            "stability": {f"{f:g}": {"stable": s.stable, "rhp_roots": s.rhp_roots, "tau_s": s.tau_s}
                          for f, s in self.stability.items()},
        }


def check_spec(L0, margins: Margins, tau_n_s: float, delay_factors: Sequence[float], min_phase_margin_deg: float,
               min_gain_margin: float | None = None) -> SpecVerdict:
    """The verdict on the loop ``L0 exp(-tau s)``.

    Parameters
    ----------
    L0 : control.TransferFunction
        Rational part of the open loop, ``C_fb G_yu`` [-].
    margins : Margins
        Its margins with the nominal delay ``tau_n`` (:func:`~twomass.design.margins.delay_margins`).
    tau_n_s : float
        The nominal delay [s].
    delay_factors : sequence of float
        The protocols' delays ``tau / tau_n`` at which the closed loop must be stable [-].
    min_phase_margin_deg : float
        Smallest phase margin allowed at any gain crossover [deg].
    min_gain_margin : float, optional
        Smallest gain margin allowed [-].
    """
    bad: list[str] = []
    for wc, pm in zip(margins.crossovers_rad_s, margins.phase_margins_deg or (margins.phase_margin_deg,), strict=False):
        if pm < min_phase_margin_deg:
            bad.append(f"phase margin {pm:.1f}° at {wc:.3f} rad/s is below the specified {min_phase_margin_deg:g}°")
    if min_gain_margin is not None and margins.gain_margin < min_gain_margin:
        bad.append(f"gain margin {margins.gain_margin:.2f} is below the specified {min_gain_margin:g}")
    stab = {float(f): loop_stability(L0, f * tau_n_s) for f in delay_factors}
    for f, s in stab.items():
        if not s.stable:
            bad.append(f"closed loop {s.describe()} at {f:g} tau_n")
    return SpecVerdict(ok=not bad, violations=tuple(bad), min_phase_margin_deg=float(min_phase_margin_deg),
                       min_gain_margin=None if min_gain_margin is None else float(min_gain_margin), stability=stab)
