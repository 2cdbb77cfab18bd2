"""Stage 2: controller design and analysis (paper Sec. 3)."""

import importlib
from typing import TYPE_CHECKING, Any

from ..model.rational import Rational
from ..names import CONTROLLERS, DISPLAY, LABELS, LATEX, PAPER_ORDER, check_controller
from .controller import Controller, DiscreteController

# Everything else is imported when first used (PEP 562): the designs (fo, hinf) and the conversions
# (from_error_feedback, from_two_dof) need the control toolbox, which takes over a second to import, and a
# campaign or report whose designs are stored (twomass.design.store) never needs it.
_LAZY = {
    "ControllerAnalysis": "analysis", "analyze": "analysis",
    "from_error_feedback": "controller", "from_two_dof": "controller",
    "flatness_feedforward": "feedforward", "state_fitting_reference": "feedforward",
    "FODesign": "fo", "design_fo": "fo",
    "HinfDesign": "hinf", "design_hinf": "hinf",
    "Margins": "margins", "delay_margins": "margins",
    "SydPeak": "sensitivity", "disturbance_responses": "sensitivity", "syd_peak": "sensitivity", "syd_response": "sensitivity",
    "SpecVerdict": "spec", "check_spec": "spec",
    "LoopStability": "stability", "loop_stability": "stability",
    **dict.fromkeys(("analyze_controller", "analyze_printed", "build_controller", "describe_loop", "design_stage",
                     "design_verdict", "loop_check", "loop_prediction", "plant_summary", "warn_if_violating"), "stage"),
}

if TYPE_CHECKING:
    from .analysis import ControllerAnalysis, analyze
    from .controller import from_error_feedback, from_two_dof
    from .feedforward import flatness_feedforward, state_fitting_reference
    from .fo import FODesign, design_fo
    from .hinf import HinfDesign, design_hinf
    from .margins import Margins, delay_margins
    from .sensitivity import SydPeak, disturbance_responses, syd_peak, syd_response
    from .spec import SpecVerdict, check_spec
    from .stability import LoopStability, loop_stability
    from .stage import (
        analyze_controller,
        analyze_printed,
        build_controller,
        describe_loop,
        design_stage,
        design_verdict,
        loop_check,
        loop_prediction,
        plant_summary,
        warn_if_violating,
    )


def __getattr__(name: str) -> Any:
    """A name of :data:`_LAZY`, imported from its module on first use."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "CONTROLLERS",
    "DISPLAY",
    "LABELS",
    "LATEX",
    "PAPER_ORDER",
    "Controller",
    "ControllerAnalysis",
    "DiscreteController",
    "FODesign",
    "HinfDesign",
    "LoopStability",
    "Margins",
    "Rational",
    "SpecVerdict",
    "SydPeak",
    "analyze",
    "analyze_controller",
    "analyze_printed",
    "build_controller",
    "check_controller",
    "check_spec",
    "delay_margins",
    "describe_loop",
    "design_fo",
    "design_hinf",
    "design_stage",
    "design_verdict",
    "disturbance_responses",
    "flatness_feedforward",
    "from_error_feedback",
    "from_two_dof",
    "loop_check",
    "loop_prediction",
    "loop_stability",
    "plant_summary",
    "state_fitting_reference",
    "syd_peak",
    "syd_response",
    "warn_if_violating",
]
