"""Stage 2: controller design and analysis (paper Sec. 3)."""

from ..names import CONTROLLERS, DISPLAY, LABELS, LATEX, PAPER_ORDER, check_controller
from .analysis import ControllerAnalysis, analyze
from .controller import (
    Controller,
    DiscreteController,
    from_error_feedback,
    from_two_dof,
)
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
