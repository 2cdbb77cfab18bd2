"""Linear model of the non-collocated two-mass oscillator (paper Sec. 2).

State ``x = [x1, x1', x3, x3']`` (m, m/s, m, m/s), input ``u`` (V, around the
gravity equilibrium), output ``y = x3`` (load position, m).  Every function
takes a :class:`~twomass.config.PlantParams`; nothing here holds a number of
its own.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # python-control takes ~2 s to import: only where a system is built
    import control as ct

from ..config.schema import PlantParams

__all__ = [
    "StateMatrices",
    "g_yu",
    "g_yu_response",
    "gravity_feedforward",
    "low_damped_pole",
    "nominal_delay",
    "omega0",
    "plant_ss",
    "state_matrices",
    "state_response",
    "transfer_function",
    "zeta0",
]


@dataclass(frozen=True)
class StateMatrices:
    """``x' = A x + B u + E [d, D]``, ``y = C x`` (SI units, u in V)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray


def state_matrices(p: PlantParams) -> StateMatrices:
    """The matrices ``A, B, C, E`` of paper eq. (1)."""
    k, m, M, eta, zeta = p.k, p.m, p.M, p.eta, p.zeta
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / m, -(eta + zeta) / m, k / m, zeta / m],
            [0.0, 0.0, 0.0, 1.0],
            [k / M, zeta / M, -k / M, -zeta / M],
        ]
    )
    B = np.array([[0.0], [p.Psi / (p.R * m)], [0.0], [0.0]])
    C = np.array([[0.0, 0.0, 1.0, 0.0]])
    E = np.array([[0.0, 0.0], [1.0 / m, 0.0], [0.0, 0.0], [0.0, 1.0 / M]])
    return StateMatrices(A, B, C, E)


def plant_ss(p: PlantParams) -> ct.StateSpace:
    """``G_yu`` as a state-space system, input ``u`` [V], output ``y`` [m]."""
    import control as ct

    s = state_matrices(p)
    return ct.ss(s.A, s.B, s.C, 0.0, inputs=["u"], outputs=["y"], name="G_yu")


def g_yu(p: PlantParams) -> ct.TransferFunction:
    """``G_yu(s) = C (sI - A)^-1 B`` [m/V] (paper eq. 2)."""
    return transfer_function(state_matrices(p))


def transfer_function(sm: StateMatrices) -> ct.TransferFunction:
    """``C (sI - A)^-1 B`` of ``sm`` [m/V], with the state-space conversion's round-off removed: leading
    numerator coefficients below 1e-12 of the largest (a spurious zero near infinity), and the tiny
    constant term a free integrator leaves in the denominator."""
    import control as ct

    G = ct.tf(ct.ss(sm.A, sm.B, sm.C, 0.0))
    num = np.real_if_close(G.num[0][0])
    den = np.real_if_close(G.den[0][0])
    # drop round-off leading zeros / the tiny constant term of the free integrator
    num = np.trim_zeros(np.where(np.abs(num) < 1e-12 * np.max(np.abs(num)), 0.0, num), "f")
    den = np.where(np.abs(den) < 1e-12 * np.max(np.abs(den)), 0.0, den)
    return ct.tf(num, den, inputs=["u"], outputs=["y"], name="G_yu")


@functools.lru_cache(maxsize=64)
def low_damped_pole(p: PlantParams) -> complex:
    """The low-damped pole of the pair, with positive imaginary part [rad/s] (computed once per plant)."""
    poles = np.linalg.eigvals(state_matrices(p).A)
    return complex(poles[np.argmax(poles.imag)])


def omega0(p: PlantParams) -> float:
    """Eigenfrequency: imaginary part of the low-damped pole pair [rad/s]."""
    return low_damped_pole(p).imag


def zeta0(p: PlantParams) -> float:
    """Damping ratio of the low-damped pole pair [-]."""
    pole = low_damped_pole(p)
    return -pole.real / abs(pole)


def nominal_delay(p: PlantParams) -> float:
    """Nominal input delay ``tau_n = 2 pi / omega0`` [s]."""
    return 2.0 * np.pi / omega0(p)


def gravity_feedforward(p: PlantParams) -> float:
    """Voltage that compensates gravity, ``u_d = (m + M) g R / Psi`` [V]."""
    return (p.m + p.M) * p.g * p.R / p.Psi


def state_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, w_rad_s: np.ndarray) -> np.ndarray:
    """``C (j w I - A)^-1 B`` at every ``w`` [rad/s] for a single-input system: shape ``(outputs, len(w))``.

    By the eigenvalues of ``A`` (``A = V diag(lam) V^-1``): one division per state and frequency, numpy
    alone (python-control evaluates a state space by one linear solve per frequency, and needs importing).
    """
    lam, V = np.linalg.eig(np.asarray(A, dtype=float))
    left = np.asarray(C, dtype=float) @ V                         # (outputs, n)
    right = np.linalg.solve(V, np.asarray(B, dtype=float))[:, 0]  # (n,)
    s = 1j * np.asarray(w_rad_s, dtype=float)
    return (left * right) @ (1.0 / (s[None, :] - lam[:, None]))


def g_yu_response(p: PlantParams, w_rad_s: np.ndarray) -> np.ndarray:
    """``G_yu(j w)`` [m/V] at every ``w`` [rad/s], numpy alone (:func:`state_response`)."""
    sm = state_matrices(p)
    return state_response(sm.A, sm.B, sm.C, w_rad_s)[0]

