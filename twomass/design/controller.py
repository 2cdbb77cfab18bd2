"""A designed controller in the form every later stage uses.

Both controllers are two-input systems ``u = C_r r + C_y y`` (model volts
around the gravity equilibrium; r, y in m).  For ``C_FO`` acting on the error,
``C_r = C_FO`` and ``C_y = -C_FO``; for the 2DOF ``C_inf``, ``C_r = C_inf,1``
and ``C_y = C_inf,2``.  The loop is always ``L = C_fb G`` with ``C_fb = -C_y``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model.rational import Rational

if TYPE_CHECKING:  # the control toolbox takes over a second to import: only where a design is made
    import control as ct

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


@dataclass(frozen=True, eq=False)
class Controller:
    """A continuous-time controller with inputs ``[r, y]`` and output ``u``, as numpy data.

    Nothing here needs the control toolbox: a stored design (:mod:`twomass.design.store`) is rebuilt from its
    arrays, and the plans, the checks and the figures read them.  :attr:`ss` builds the python-control state
    space on demand.

    Attributes
    ----------
    name : str
        ``"fo"`` or ``"hinf"`` (or another short id).
    label : str
        Printable name, e.g. ``"C_FO"``.
    A, B, C, D : numpy.ndarray
        Minimal two-input realisation, inputs ``[r, y]`` [m], output ``u`` [V] (read-only).
    C_r, C_y : Rational
        The two channels [V/m].
    flatness_feedforward : bool
        True if the controller is used with the flatness feedforward ``u*``.
    tuning : mapping
        How the design chose what the configuration leaves to a rule, JSON-ready: for ``C_FO``
        ``kpil_gain`` [V/m], ``gain_rule`` and ``target_crossover_rad_s`` [rad/s]; for ``C_inf`` ``gamma``.
    """

    name: str
    label: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    C_r: Rational
    C_y: Rational
    flatness_feedforward: bool
    tuning: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = np.asarray(self.A).shape[0] if np.asarray(self.A).size else 0
        for key, shape in (("A", (n, n)), ("B", (n, 2)), ("C", (1, n)), ("D", (1, 2))):
            a = np.array(getattr(self, key), dtype=float).reshape(shape)
            a.flags.writeable = False
            object.__setattr__(self, key, a)

    @property
    def ss(self) -> ct.StateSpace:
        """The realisation as a ``control.StateSpace`` (inputs ``r, y``, output ``u``; imports the control toolbox)."""
        import control as ct

        return ct.ss(self.A, self.B, self.C, self.D, inputs=["r", "y"], outputs=["u"], name=self.label)

    @property
    def C_fb(self) -> Rational:
        """Feedback part: the loop is ``L = C_fb G`` [V/m]."""
        return -self.C_y

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    def discretize(self, Ts_s: float, method: str = "tustin") -> DiscreteController:
        """Discretise at the target's sample time: Tustin (the bilinear transform; what ``control.c2d`` does, with
        scipy's ``cont2discrete``, to the bit), or ``"zoh"``."""
        A, B, C, D = self.A, self.B, self.C, self.D
        n = A.shape[0]
        import scipy.linalg as sla  # here: what uses a stored design needs no scipy.linalg

        if method == "tustin":  # scipy.signal.cont2discrete's generalized bilinear transform with alpha = 1/2
            ima = np.eye(n) - 0.5 * Ts_s * A
            Ad = sla.solve(ima, np.eye(n) + 0.5 * Ts_s * A)
            Bd = sla.solve(ima, Ts_s * B)
            Cd = sla.solve(ima.transpose(), C.transpose()).transpose()
            Dd = D + 0.5 * (C @ Bd)
        elif method == "zoh":
            M = np.zeros((n + 2, n + 2))
            M[:n, :n], M[:n, n:] = A * Ts_s, B * Ts_s
            E = sla.expm(M)
            Ad, Bd, Cd, Dd = E[:n, :n], E[:n, n:], C, D
        else:
            raise ValueError(f"unknown discretisation method {method!r} (tustin or zoh)")
        return DiscreteController(name=self.name, Ts_s=Ts_s, A=np.asarray(Ad, dtype=float), B=np.asarray(Bd, dtype=float),
                                  C=np.asarray(Cd, dtype=float), D=np.asarray(Dd, dtype=float), method=method)

    def to_dict(self) -> dict[str, Any]:
        """Everything it is, JSON-ready and exact (floats round-trip): what the design store keeps."""
        return {"name": self.name, "label": self.label, "A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
                "D": self.D.tolist(), "C_r": self.C_r.to_dict(), "C_y": self.C_y.to_dict(),
                "flatness_feedforward": self.flatness_feedforward, "tuning": dict(self.tuning)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Controller:
        """The controller :meth:`to_dict` describes."""
        return cls(name=str(d["name"]), label=str(d["label"]), A=np.asarray(d["A"], dtype=float), B=np.asarray(d["B"], dtype=float),
                   C=np.asarray(d["C"], dtype=float), D=np.asarray(d["D"], dtype=float), C_r=Rational.from_dict(d["C_r"]),
                   C_y=Rational.from_dict(d["C_y"]), flatness_feedforward=bool(d["flatness_feedforward"]),
                   tuning=dict(d.get("tuning", {})))


def _real_tf(G: ct.TransferFunction, name: str) -> Rational:
    import control as ct

    return Rational.of(ct.tf(np.real(G.num[0][0]), np.real(G.den[0][0]), name=name))


def from_error_feedback(name: str, label: str, C: ct.TransferFunction, flatness_feedforward: bool = True,
                        tuning: Mapping[str, Any] | None = None) -> Controller:
    """A one-degree-of-freedom controller ``u = C (r - y)`` as a two-input system."""
    import control as ct

    S = ct.ss(C)
    return Controller(name=name, label=label, A=S.A, B=np.hstack([S.B, -S.B]), C=S.C, D=np.hstack([S.D, -S.D]),
                      C_r=_real_tf(C, label), C_y=_real_tf(-C, label), flatness_feedforward=flatness_feedforward,
                      tuning=dict(tuning or {}))


def from_two_dof(name: str, label: str, K: ct.StateSpace, tuning: Mapping[str, Any] | None = None) -> Controller:
    """A 2DOF controller ``u = K [r; y]`` given in state space."""
    import control as ct

    C_r = _real_tf(ct.tf(ct.ss(K.A, K.B[:, [0]], K.C, K.D[:, [0]])), label + ",1")
    C_y = _real_tf(ct.tf(ct.ss(K.A, K.B[:, [1]], K.C, K.D[:, [1]])), label + ",2")
    return Controller(name=name, label=label, A=K.A, B=K.B, C=K.C, D=K.D, C_r=C_r, C_y=C_y, flatness_feedforward=False,
                      tuning=dict(tuning or {}))
