"""Stage 1: the plant model (paper Sec. 2)."""

from .actuator import Precompensation, k_u, linearized_plant, mean_inverse_gain, precompensation, u_ss
from .checks import check_delays
from .delay import delay_frequency_response, pade, pade_nmp_zero
from .plant import (
    StateMatrices,
    g_yu,
    g_yu_response,
    gravity_feedforward,
    low_damped_pole,
    nominal_delay,
    omega0,
    plant_ss,
    state_matrices,
    state_response,
    transfer_function,
    zeta0,
)
from .rational import Rational, zpk_of

__all__ = [
    "Precompensation",
    "Rational",
    "StateMatrices",
    "check_delays",
    "delay_frequency_response",
    "g_yu",
    "g_yu_response",
    "gravity_feedforward",
    "k_u",
    "linearized_plant",
    "low_damped_pole",
    "mean_inverse_gain",
    "nominal_delay",
    "omega0",
    "pade",
    "pade_nmp_zero",
    "plant_ss",
    "precompensation",
    "state_matrices",
    "state_response",
    "transfer_function",
    "u_ss",
    "zeta0",
    "zpk_of",
]
