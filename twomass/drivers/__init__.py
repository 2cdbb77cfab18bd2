"""Stage 4: drivers that execute plans — ``sim`` (the nonlinear twin) and ``rig`` (a real-time target)."""

from __future__ import annotations

from typing import Any

from ..config import Config
from ..errors import InputError
from .base import (
    Describable,
    Driver,
    Loadable,
    RunEnd,
    Runnable,
    SampleBatch,
    Stoppable,
    Warmable,
)

__all__ = [
    "DRIVERS",
    "HARDWARE_DRIVERS",
    "Describable",
    "Driver",
    "Loadable",
    "RunEnd",
    "Runnable",
    "SampleBatch",
    "Stoppable",
    "Warmable",
    "check_driver",
    "make_driver",
    "preflight",
]

DRIVERS = ("sim", "rig")
HARDWARE_DRIVERS = frozenset({"rig"})
"""The drivers that move real hardware: a plan whose loop the model predicts unstable is refused on them."""


def check_driver(name: str, target: str | None = None) -> None:
    """Refuse an unknown driver, or ``rig`` without a ``HOST:PORT`` target, before anything runs."""
    if name not in DRIVERS:
        raise InputError(f"unknown driver '{name}' (choose from {', '.join(DRIVERS)})")
    if name == "rig" and not target:
        raise InputError("driver 'rig' needs --target HOST:PORT")


def preflight(name: str, cfg: Config, target: str | None = None) -> dict | None:
    """Check that the driver can run before any run is archived: for ``rig``, reach the target.

    Raises
    ------
    InputError, DriverError
        Unknown driver, missing target, or a target that does not answer protocol v1.
    """
    check_driver(name, target)
    if name == "rig" and target:  # check_driver refused rig without a target
        from .rig.client import ping

        return ping(target, cfg, count=1)
    return None


def make_driver(name: str, cfg: Config, target: str | None = None, **opts: Any) -> Driver:
    """A driver by name: ``"sim"`` or ``"rig"`` (which needs ``target="HOST:PORT"``).

    ``opts`` are the driver's options; ``realtime`` paces ``sim`` at ``Ts``
    (:class:`~twomass.drivers.sim.SimDriver`) and is dropped for ``rig``, which
    always runs in real time.
    """
    if name == "sim":
        from .sim import SimDriver

        return SimDriver(cfg, **opts)
    if name == "rig":
        if not target:
            raise InputError("driver 'rig' needs --target HOST:PORT")
        from .rig.client import RigDriver

        opts.pop("realtime", None)  # the target paces itself
        return RigDriver(cfg, target, **opts)
    raise InputError(f"unknown driver '{name}' (choose from {', '.join(DRIVERS)})")
