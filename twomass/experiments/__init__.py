"""Stage 3: experiment plans (plain data) built by pure functions (paper Sec. 4)."""

from .plan import ExperimentPlan, Limits, plan_key
from .planset import PlanRequest, PlanSet
from .protocols import (
    PROTOCOLS,
    campaign_plans,
    check_delay_factor,
    disturbance_plan,
    max_disturbance_amplitude,
    open_loop_plan,
    predict_disturbance_peaks,
    setpoint_plan,
    tracking_plan,
)
from .signals import bandlimited_noise, square_wave, transition, transition_coefficients

__all__ = [
    "PROTOCOLS",
    "ExperimentPlan",
    "Limits",
    "PlanRequest",
    "PlanSet",
    "bandlimited_noise",
    "campaign_plans",
    "check_delay_factor",
    "disturbance_plan",
    "max_disturbance_amplitude",
    "open_loop_plan",
    "plan_key",
    "predict_disturbance_peaks",
    "setpoint_plan",
    "square_wave",
    "tracking_plan",
    "transition",
    "transition_coefficients",
]
