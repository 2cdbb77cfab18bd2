"""A designed controller in the form every later stage uses.

Both controllers are two-input systems ``u = C_r r + C_y y`` (model volts
around the gravity equilibrium; r, y in m).  For ``C_FO`` acting on the error,
``C_r = C_FO`` and ``C_y = -C_FO``; for the 2DOF ``C_inf``, ``C_r = C_inf,1``
and ``C_y = C_inf,2``.  The loop is always ``L = C_fb G`` with ``C_fb = -C_y``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import control as ct
import numpy as np

__all__ = ["Controller", "DiscreteController", "from_error_feedback", "from_two_dof"]


@dataclass(frozen=True)
class DiscreteController:
    """Discrete state space ``xc+ = A xc + B [r, y]``, ``u = C xc + D [r, y]`` at ``Ts_s``.

    This is what a real-time target runs.  ``u`` in model volts, r and y in m.
    """

    name: str
    Ts_s: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    method: str = "tustin"

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    def steady_state(self, r_m: float, y_m: float, u_V: float) -> np.ndarray:
        """Controller state that is at rest with inputs ``(r, y)`` and output ``u`` (least squares).

        Used to start a run bumplessly from a held set point.
        """
        n = self.order
        e = np.array([r_m, y_m])
        lhs = np.vstack([np.eye(n) - self.A, self.C])
        rhs = np.concatenate([self.B @ e, [u_V - (self.D @ e).item()]])
        x, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        return x

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "Ts_s": self.Ts_s,
            "method": self.method,
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "D": self.D.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> DiscreteController:
        return cls(
            name=str(d["name"]),
            Ts_s=float(d["Ts_s"]),
            A=np.asarray(d["A"], dtype=float).reshape(len(d["A"]), -1) if len(d["A"]) else np.zeros((0, 0)),
            B=np.asarray(d["B"], dtype=float).reshape(-1, 2),
            C=np.asarray(d["C"], dtype=float).reshape(1, -1),
            D=np.asarray(d["D"], dtype=float).reshape(1, 2),
            method=str(d.get("method", "tustin")),
        )


@dataclass(frozen=True)
class Controller:
    """A continuous-time controller with inputs ``[r, y]`` and output ``u``.

    Attributes
    ----------
    name : str
        ``"fo"`` or ``"hinf"`` (or another short id).
    label : str
        Printable name, e.g. ``"C_FO"``.
    ss : control.StateSpace
        Minimal two-input realisation, inputs ``[r, y]`` [m], output ``u`` [V].
    C_r, C_y : control.TransferFunction
        The two channels [V/m].
    flatness_feedforward : bool
        True if the controller is used with the flatness feedforward ``u*``.
    tuning : mapping
        How the design chose what the configuration leaves to a rule, JSON-ready: for ``C_FO``
        ``kpil_gain`` [V/m], ``gain_rule`` and ``target_crossover_rad_s`` [rad/s]; for ``C_inf`` ``gamma``.
    """

    name: str
    label: str
    ss: ct.StateSpace
    C_r: ct.TransferFunction
    C_y: ct.TransferFunction
    flatness_feedforward: bool
    tuning: Mapping[str, Any] = field(default_factory=dict)

    @property
    def C_fb(self) -> ct.TransferFunction:
        """Feedback part: the loop is ``L = C_fb G`` [V/m]."""
        return -self.C_y

    @property
    def order(self) -> int:
        return int(self.ss.nstates)

    def discretize(self, Ts_s: float, method: str = "tustin") -> DiscreteController:
        """Discretise (Tustin by default) at the target's sample time."""
        d = ct.c2d(self.ss, Ts_s, method=method)
        return DiscreteController(
            name=self.name,
            Ts_s=Ts_s,
            A=np.asarray(d.A, dtype=float),
            B=np.asarray(d.B, dtype=float),
            C=np.asarray(d.C, dtype=float),
            D=np.asarray(d.D, dtype=float),
            method=method,
        )


def _real_tf(G: ct.TransferFunction, name: str) -> ct.TransferFunction:
    return ct.tf(np.real(G.num[0][0]), np.real(G.den[0][0]), name=name)


def from_error_feedback(name: str, label: str, C: ct.TransferFunction, flatness_feedforward: bool = True,
                        tuning: Mapping[str, Any] | None = None) -> Controller:
    """A one-degree-of-freedom controller ``u = C (r - y)`` as a two-input system."""
    S = ct.ss(C)
    ss = ct.ss(S.A, np.hstack([S.B, -S.B]), S.C, np.hstack([S.D, -S.D]), inputs=["r", "y"], outputs=["u"], name=label)
    return Controller(name=name, label=label, ss=ss, C_r=_real_tf(C, label), C_y=_real_tf(-C, label),
                      flatness_feedforward=flatness_feedforward, tuning=dict(tuning or {}))


def from_two_dof(name: str, label: str, K: ct.StateSpace, tuning: Mapping[str, Any] | None = None) -> Controller:
    """A 2DOF controller ``u = K [r; y]`` given in state space."""
    ss = ct.ss(K.A, K.B, K.C, K.D, inputs=["r", "y"], outputs=["u"], name=label)
    C_r = _real_tf(ct.tf(ct.ss(K.A, K.B[:, [0]], K.C, K.D[:, [0]])), label + ",1")
    C_y = _real_tf(ct.tf(ct.ss(K.A, K.B[:, [1]], K.C, K.D[:, [1]])), label + ",2")
    return Controller(name=name, label=label, ss=ss, C_r=C_r, C_y=C_y, flatness_feedforward=False, tuning=dict(tuning or {}))
