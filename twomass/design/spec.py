"""The paper's specification as a verdict on a design (paper Sec. 3).

"A minimum phase margin of 30° is to be achieved to allow for delay
uncertainties": every gain crossover of the loop with the nominal delay keeps
at least ``min_phase_margin_deg``, optionally the gain margin at least
``min_gain_margin`` (up, and down for a conditionally stable loop), and the
closed loop is stable, with the exact delay, at every delay the protocols run
(``0.9, 1.0, 1.1 tau_n``) on every plant it is checked with.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .margins import Margins
from .stability import LoopStability

__all__ = ["PlantsStability", "SpecVerdict", "check_spec"]


@dataclass(frozen=True)
class PlantsStability:
    """A loop's stability at one delay on several plants (the design model, the actuator linearised ...).

    Attributes
    ----------
    each : dict
        Plant name -> :class:`~twomass.design.stability.LoopStability`.
    """

    each: dict[str, LoopStability]

    @property
    def stable(self) -> bool:
        """Stable on every plant."""
        return all(s.stable for s in self.each.values())

    @property
    def worst(self) -> str:
        """The plant with the most right-half-plane roots (the first unstable one; the first if all are stable)."""
        names = list(self.each)
        return max(names, key=lambda n: (not self.each[n].stable, self.each[n].rhp_roots, -names.index(n)))

    def describe(self) -> str:
        """``"stable"`` or ``"unstable (2 closed-loop roots ...) on the actuator linearised at x1 = 0 mm"``."""
        if self.stable:
            return "stable"
        w = self.worst
        return self.each[w].describe() + ("" if w == next(iter(self.each)) else f" on {w}")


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
        ``delay factor -> PlantsStability`` at each protocol delay.
    """

    ok: bool
    violations: tuple[str, ...]
    min_phase_margin_deg: float
    min_gain_margin: float | None
    stability: dict[float, PlantsStability] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """``{"ok", "violations", "min_phase_margin_deg", "min_gain_margin", "stability"}``, JSON-ready
        (``stability``: delay factor as text -> ``{"stable", "rhp_roots", "tau_s"}``)."""
        return {
            "ok": self.ok,
            "violations": list(self.violations),
            "min_phase_margin_deg": self.min_phase_margin_deg,
            "min_gain_margin": self.min_gain_margin,
            "stability": {f"{f:g}": {"stable": s.stable, "rhp_roots": s.each[s.worst].rhp_roots,
                                     "tau_s": s.each[s.worst].tau_s, "unstable_on": "" if s.stable else s.worst}
                          for f, s in self.stability.items()},
        }

    def to_record(self) -> dict[str, Any]:
        """Everything the verdict is, JSON-ready (the design store keeps it; :meth:`from_record` reads it back)."""
        return {"ok": self.ok, "violations": list(self.violations), "min_phase_margin_deg": self.min_phase_margin_deg,
                "min_gain_margin": self.min_gain_margin,
                "stability": [[f, {name: {"stable": ls.stable, "rhp_roots": ls.rhp_roots, "marginal": ls.marginal,
                                          "tau_s": ls.tau_s} for name, ls in s.each.items()}]
                              for f, s in self.stability.items()]}

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> SpecVerdict:
        """The verdict :meth:`to_record` wrote."""
        stability = {float(f): PlantsStability({name: LoopStability(bool(v["stable"]), int(v["rhp_roots"]), bool(v["marginal"]),
                                                                     float(v["tau_s"])) for name, v in each.items()})
                     for f, each in d["stability"]}
        return cls(ok=bool(d["ok"]), violations=tuple(d["violations"]), min_phase_margin_deg=float(d["min_phase_margin_deg"]),
                   min_gain_margin=None if d["min_gain_margin"] is None else float(d["min_gain_margin"]), stability=stability)


def check_spec(margins: Margins, stability: Mapping[float, PlantsStability], min_phase_margin_deg: float,
               min_gain_margin: float | None = None) -> SpecVerdict:
    """The verdict on a loop.

    Parameters
    ----------
    margins : Margins
        Its margins with the nominal delay ``tau_n`` on the design model (:func:`~twomass.design.margins.delay_margins`).
    stability : mapping
        ``delay factor tau / tau_n -> PlantsStability``: the closed loop at each protocol delay.
    min_phase_margin_deg : float
        Smallest phase margin allowed at any gain crossover [deg].
    min_gain_margin : float, optional
        Smallest gain margin allowed [-]: the loop gain may rise by this factor, and (a conditionally
        stable loop) fall by it.
    """
    bad: list[str] = []
    for wc, pm in zip(margins.crossovers_rad_s, margins.phase_margins_deg or (margins.phase_margin_deg,), strict=False):
        if pm < min_phase_margin_deg:
            bad.append(f"phase margin {pm:.1f}° at {wc:.3f} rad/s is below the specified {min_phase_margin_deg:g}°")
    if min_gain_margin is not None:
        if margins.gain_margin < min_gain_margin:
            bad.append(f"gain margin {margins.gain_margin:.2f} is below the specified {min_gain_margin:g}")
        if margins.gain_reduction_margin > 1.0 / min_gain_margin:
            bad.append(f"gain reduction margin {margins.gain_reduction_margin:.2f} is above the specified 1/{min_gain_margin:g} "
                       "(the conditionally stable loop goes unstable if its gain falls that far)")
    for f, s in stability.items():
        if not s.stable:
            bad.append(f"closed loop at {f:g} tau_n {s.describe()}")
    return SpecVerdict(ok=not bad, violations=tuple(bad), min_phase_margin_deg=float(min_phase_margin_deg),
                       min_gain_margin=None if min_gain_margin is None else float(min_gain_margin), stability=dict(stability))
