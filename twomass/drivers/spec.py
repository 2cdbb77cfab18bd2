"""How to reach a driver, as one frozen, picklable value (:class:`DriverSpec`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import Config
from ..errors import DriverError, InputError
from .base import Driver

__all__ = ["DRIVERS", "HARDWARE_DRIVERS", "DriverSpec"]

DRIVERS = ("sim", "rig")
HARDWARE_DRIVERS = frozenset({"rig"})
"""The drivers that move real hardware: a plan whose loop the model predicts unstable is refused on them."""


@dataclass(frozen=True)
class DriverSpec:
    """Which driver runs the plans and how to reach it; checked when made.

    Attributes
    ----------
    name : str
        ``"sim"`` (the nonlinear twin of ``[sim]``/``[sim.plant]``) or ``"rig"`` (a real-time target).
    target : str or None
        ``HOST:PORT`` of the target (driver ``rig``, required there).
    realtime : bool
        Pace driver ``sim`` at ``Ts`` (a 21 s run takes 21 s); the rig always runs in real time.

    Raises
    ------
    InputError
        An unknown driver, or ``rig`` without a target.
    """

    name: str = "sim"
    target: str | None = None
    realtime: bool = False
    _reached: dict[str, Any] | None = field(default=None, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.name not in DRIVERS:
            raise InputError(f"unknown driver '{self.name}' (choose from {', '.join(DRIVERS)})")
        if self.name == "rig" and not self.target:
            raise InputError("driver 'rig' needs --target HOST:PORT")

    @property
    def hardware(self) -> bool:
        """It moves real hardware (:data:`HARDWARE_DRIVERS`)."""
        return self.name in HARDWARE_DRIVERS

    @property
    def parallel(self) -> bool:
        """Several of its runs may go at once (the twin; a target runs one plan at a time)."""
        return self.name == "sim"

    def preflight(self, cfg: Config) -> dict[str, Any] | None:
        """Check that the driver can run before any run is archived: for ``rig``, reach the target (once: a
        second call returns the first answer).

        Raises
        ------
        DriverError
            A target that does not answer protocol v1, or a driver missing from this installation.
        """
        if self.name == "rig" and self.target:
            if self._reached is None:  # once per command: the CLI reaches it before creating the archive, the engine again
                from .rig.client import ping

                object.__setattr__(self, "_reached", ping(self.target, cfg, count=1))
            return self._reached
        return None

    def make(self, cfg: Config) -> Driver:
        """A new driver for ``cfg``.

        Raises
        ------
        DriverError
            The driver is not available in this installation.
        """
        try:
            if self.name == "sim":
                from .sim import SimDriver

                return SimDriver(cfg, realtime=self.realtime)
            from .rig.client import RigDriver

            return RigDriver(cfg, str(self.target))  # the target paces itself
        except ImportError as exc:
            raise DriverError(f"driver '{self.name}' is not available in this installation ({exc})") from None
