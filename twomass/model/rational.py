"""A SISO transfer function as two numpy polynomials (:class:`Rational`), without the control toolbox.

A designed controller's channels are kept so (:class:`~twomass.design.controller.Controller`), and the
paper's printed systems are written with it (:mod:`twomass.paper`): what uses a stored design -- the
plans, the report's figures -- evaluates them with numpy alone and never imports python-control (1.4 s)
or slycot.  Where the toolbox is wanted, :meth:`Rational.to_tf` builds the ``control.TransferFunction``
with the same coefficients.  The arithmetic (``+ - * / **``) is python-control's for SISO systems:
polynomials multiplied and added, nothing cancelled.

Like python-control, ``num`` and ``den`` are nested ``[[coefficients]]`` (highest power first), so
:func:`~twomass.design.margins.frequency_response`, the margins, the stability test and the exports
read either kind alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Rational", "zpk_of"]


@dataclass(frozen=True, eq=False)
class Rational:
    """``numerator(s) / denominator(s)``, polynomials in ``s`` with real coefficients, highest power first.

    Attributes
    ----------
    numerator, denominator : numpy.ndarray
        The coefficients (read-only).
    """

    numerator: np.ndarray
    denominator: np.ndarray

    def __post_init__(self) -> None:
        for name in ("numerator", "denominator"):
            a = np.array(getattr(self, name), dtype=float).reshape(-1)
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    @classmethod
    def of(cls, sys: Any) -> Rational:
        """``sys`` as a Rational: itself, or a SISO ``control.TransferFunction`` (its coefficients, real part)."""
        if isinstance(sys, Rational):
            return sys
        return cls(np.real(np.asarray(sys.num[0][0])), np.real(np.asarray(sys.den[0][0])))

    @property
    def num(self) -> list[list[np.ndarray]]:
        """``[[numerator]]``, as python-control nests it."""
        return [[self.numerator]]

    @property
    def den(self) -> list[list[np.ndarray]]:
        """``[[denominator]]``, as python-control nests it."""
        return [[self.denominator]]

    def __call__(self, s: complex | np.ndarray) -> np.ndarray:
        """The value at ``s`` (e.g. ``1j * w``)."""
        s = np.asarray(s)
        return np.polyval(self.numerator, s) / np.polyval(self.denominator, s)

    def __neg__(self) -> Rational:
        return Rational(-self.numerator, self.denominator)

    def __mul__(self, other: Any) -> Rational:
        """The product with a number, a Rational or a SISO transfer function (polynomials multiplied, nothing cancelled,
        as python-control's product does)."""
        if isinstance(other, int | float | np.number):
            return Rational(self.numerator * other, self.denominator)
        o = Rational.of(other)
        return Rational(np.polymul(self.numerator, o.numerator), np.polymul(self.denominator, o.denominator))

    def __rmul__(self, other: Any) -> Rational:
        return self * other

    def __add__(self, other: Any) -> Rational:
        o = Rational._coerce(other)
        return Rational(np.polyadd(np.polymul(self.numerator, o.denominator), np.polymul(o.numerator, self.denominator)),
                        np.polymul(self.denominator, o.denominator))

    def __radd__(self, other: Any) -> Rational:
        return Rational._coerce(other) + self

    def __sub__(self, other: Any) -> Rational:
        return self + (-Rational._coerce(other))

    def __rsub__(self, other: Any) -> Rational:
        return Rational._coerce(other) + (-self)

    def __truediv__(self, other: Any) -> Rational:
        o = Rational._coerce(other)
        return Rational(np.polymul(self.numerator, o.denominator), np.polymul(self.denominator, o.numerator))

    def __rtruediv__(self, other: Any) -> Rational:
        return Rational._coerce(other) / self

    def __pow__(self, n: int) -> Rational:
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"a transfer function's power must be a whole number >= 0, got {n!r}")
        out = Rational(np.ones(1), np.ones(1))
        for _ in range(n):
            out = out * self
        return out

    @staticmethod
    def _coerce(x: Any) -> Rational:
        if isinstance(x, int | float | np.number):
            return Rational(np.array([float(x)]), np.ones(1))
        return Rational.of(x)

    @classmethod
    def s(cls) -> Rational:
        """The Laplace variable ``s``."""
        return cls(np.array([1.0, 0.0]), np.ones(1))

    def poles(self) -> np.ndarray:
        """Roots of the denominator [rad/s]."""
        return np.roots(self.denominator)

    def zeros(self) -> np.ndarray:
        """Roots of the numerator [rad/s]."""
        return np.roots(self.numerator)

    def to_tf(self, **kwargs: Any) -> Any:
        """The ``control.TransferFunction`` with these coefficients (imports the control toolbox)."""
        import control as ct

        return ct.tf(self.numerator, self.denominator, **kwargs)

    def to_dict(self) -> dict[str, list[float]]:
        """``{"num": [...], "den": [...]}``, JSON-ready (exact: floats round-trip)."""
        return {"num": self.numerator.tolist(), "den": self.denominator.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Rational:
        return cls(np.asarray(d["num"], dtype=float), np.asarray(d["den"], dtype=float))


def zpk_of(G: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """Zeros, poles and the gain ``k`` of ``k prod (s - z_i) / prod (s - p_i)`` of a SISO ``G`` (Rational or TF)."""
    num = np.asarray(G.num[0][0], dtype=float)
    den = np.asarray(G.den[0][0], dtype=float)
    num = num[np.argmax(np.abs(num) > 1e-14 * np.max(np.abs(num))):]
    return np.roots(num), np.roots(den), float(num[0] / den[0])

