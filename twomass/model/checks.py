"""Checks of a configuration that need the model: what the schema alone cannot decide."""

from __future__ import annotations

import math

import numpy as np

from ..config.schema import Config, PlantParams, run_lengths_s
from ..errors import ConfigError
from .plant import nominal_delay

__all__ = ["check_delays"]


def _nominal_delay_or_none(plant: PlantParams) -> float | None:
    """``tau_n`` of the plant, or None if it cannot be computed (the design stage reports that)."""
    try:
        with np.errstate(all="ignore"):
            tau = float(nominal_delay(plant))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None
    return tau if math.isfinite(tau) and tau > 0 else None


def check_delays(cfg: Config) -> Config:
    """Check every protocol delay ``delay_factor * tau_n`` against the shorter run; return ``cfg``.

    Raises
    ------
    ConfigError
        If a delay is not shorter than the shorter run (``start_s + horizon_s``).
    """
    tau_n = _nominal_delay_or_none(cfg.plant)
    if tau_n is None:
        return cfg
    runs = run_lengths_s(cfg.protocol)
    shortest = min(runs, key=lambda k: sum(runs[k]))
    duration = sum(runs[shortest])
    for i, f in enumerate(cfg.protocol.delay_factors):
        if not f * tau_n < duration:
            raise ConfigError(f"config: 'protocol.delay_factors[{i}]' = {f:g} gives tau = {f * tau_n:.4g} s, not shorter than "
                              f"the {duration:g} s {shortest} run (protocol.{shortest}.start_s + horizon_s; tau_n = {tau_n:.4g} s)")
    return cfg
