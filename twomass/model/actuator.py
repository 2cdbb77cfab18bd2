"""The stroke-dependent actuator gain and the controllers' pre-compensation (Sec. 2, 4).

The steady-state voltage that holds the load at ``x1`` is a polynomial
``u_ss(x1) = c0 + c1 x1 + c2 x1^2`` (V, x1 in m).  In steady state the actuator
force balances gravity, so the input gain is
``k_u(x1) = (m + M) g R / (Psi u_ss(x1)) = u_d / u_ss(x1)``.
The controller cannot invert ``k_u`` (x1 is not measured); it multiplies by the
mean of ``k_u^-1`` over the stroke and by ``k_m^-1``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P

from ..config.schema import ActuatorParams, Config, PlantParams
from .plant import StateMatrices, gravity_feedforward, state_matrices

__all__ = ["Precompensation", "k_u", "linearized_plant", "mean_inverse_gain", "precompensation", "u_ss"]


def u_ss(coeffs: Sequence[float], x1_m: np.ndarray | float) -> np.ndarray | float:
    """Steady-state holding voltage [V] at active-mass position ``x1_m`` [m]."""
    return P.polyval(x1_m, np.asarray(coeffs, dtype=float))


def k_u(p: PlantParams, coeffs: Sequence[float], x1_m: np.ndarray | float) -> np.ndarray | float:
    """Input gain ``k_u(x1) = (m+M) g R / (Psi u_ss(x1))`` [-]."""
    return gravity_feedforward(p) / u_ss(coeffs, x1_m)


def mean_inverse_gain(p: PlantParams, coeffs: Sequence[float], x1_min_m: float, x1_max_m: float) -> float:
    """Mean of ``k_u^-1 = u_ss / u_d`` over the stroke ``[x1_min, x1_max]`` [-] (exact integral)."""
    c = np.asarray(coeffs, dtype=float)
    integral = P.polyval(x1_max_m, P.polyint(c)) - P.polyval(x1_min_m, P.polyint(c))
    return float(integral / (x1_max_m - x1_min_m) / gravity_feedforward(p))


@dataclass(frozen=True)
class Precompensation:
    """How a controller output ``u_c`` (model volts) becomes the command: ``bias_V + gain * u_c``.

    ``bias_V = mean(k_u^-1) u_d`` is the gravity feedforward seen through the
    mean input gain; ``gain = mean(k_u^-1) / k_m``.
    """

    bias_V: float
    gain: float
    ku_inv_mean: float
    k_m: float


def precompensation(cfg: Config) -> Precompensation:
    """The static pre-compensation the controllers use, from ``[actuator]`` (model side)."""
    return _precompensation(cfg.plant, cfg.actuator, cfg.rig.x1_min_m, cfg.rig.x1_max_m)


@functools.lru_cache(maxsize=64)
def _precompensation(plant: PlantParams, actuator: ActuatorParams, x1_min_m: float, x1_max_m: float) -> Precompensation:
    """:func:`precompensation`, once per plant, actuator and stroke (every plan asks for it)."""
    mu = mean_inverse_gain(plant, actuator.u_ss_coeffs, x1_min_m, x1_max_m)
    return Precompensation(
        bias_V=mu * gravity_feedforward(plant),
        gain=mu / actuator.k_m,
        ku_inv_mean=mu,
        k_m=actuator.k_m,
    )


def linearized_plant(cfg: Config, x1_m: float) -> StateMatrices:
    """The plant with the actuator linearised at a resting point ``x1_m`` [m], input ``u_c`` [model volts].

    The actuator's force is ``k_m u_d (v / u_ss(x1) - 1)`` in model volts for a plant input ``v`` [V]
    (what the twin computes); at rest at ``x1`` (``v = u_ss(x1)``) a small change gives::

        du = k_m k_u(x1) (dv - u_ss'(x1) dx1),   dv = u_gain du_c (+ d)

    so the input gain is ``k_m k_u(x1) u_gain`` (1 where ``u_ss(x1)`` is its mean over the stroke) and
    ``u_ss'(x1)`` acts as a spring on the active mass (a negative one where ``u_ss`` falls with ``x1``).
    The paper's model (:func:`~twomass.model.plant_ss`) leaves both out; a disturbance that moves the
    active mass far across the stroke sees them.  A disturbance ``d`` [V] at the plant input enters as
    ``d / u_gain`` of ``u_c``.
    """
    base = state_matrices(cfg.plant)
    pre = precompensation(cfg)
    coeffs = np.asarray(cfg.actuator.u_ss_coeffs, dtype=float)
    us0 = float(u_ss(cfg.actuator.u_ss_coeffs, x1_m))
    slope = float(P.polyval(x1_m, P.polyder(coeffs)))
    g0 = cfg.actuator.k_m * gravity_feedforward(cfg.plant) / us0  # k_m k_u(x1): model volts per volt at the plant input
    A = base.A - g0 * slope * base.B @ np.array([[1.0, 0.0, 0.0, 0.0]])
    return StateMatrices(A=A, B=base.B * (g0 * pre.gain), C=base.C, E=base.E)
