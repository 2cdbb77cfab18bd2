"""Stage 2: controller design and analysis (paper Sec. 3)."""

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
from .stage import (
    CONTROLLERS,
    analyze_controller,
    analyze_printed,
    build_controller,
    check_controller,
    design_stage,
    plant_summary,
)

__all__ = [
    "CONTROLLERS",
    "Controller",
    "ControllerAnalysis",
    "DiscreteController",
    "FODesign",
    "HinfDesign",
    "Margins",
    "SydPeak",
    "analyze",
    "analyze_controller",
    "analyze_printed",
    "build_controller",
    "check_controller",
    "delay_margins",
    "design_fo",
    "design_hinf",
    "design_stage",
    "disturbance_responses",
    "flatness_feedforward",
    "from_error_feedback",
    "from_two_dof",
    "plant_summary",
    "state_fitting_reference",
    "syd_peak",
    "syd_response",
]
