"""Configuration: Table 1, the design ingredients, the protocols and the twin's truth.

One object, :class:`Config`, holds every number the pipeline uses.

- :mod:`.schema`: the tables as frozen dataclasses, their fields' checks and units;
- :mod:`.load`: the defaults (``twomass/defaults.toml``) with the user's TOML files on top, validated;
- :mod:`.toml`: writing TOML.

The model depends on :mod:`.schema` only.
"""

from .load import default_config, load_config, parse_toml, read_toml
from .schema import (
    CROSSOVER_FROM_HINF,
    MAX_REPETITIONS,
    MAX_RUN_SAMPLES,
    MAX_SEED,
    TWIN_FROM_MODEL,
    ActuatorParams,
    Config,
    DesignParams,
    DisturbanceParams,
    FODesignParams,
    HinfDesignParams,
    IdentifyParams,
    LinkParams,
    PlantParams,
    ProtocolParams,
    RigParams,
    SimParams,
    TrackingParams,
)
from .toml import dumps_toml

__all__ = [
    "CROSSOVER_FROM_HINF",
    "MAX_REPETITIONS",
    "MAX_RUN_SAMPLES",
    "MAX_SEED",
    "TWIN_FROM_MODEL",
    "ActuatorParams",
    "Config",
    "DesignParams",
    "DisturbanceParams",
    "FODesignParams",
    "HinfDesignParams",
    "IdentifyParams",
    "LinkParams",
    "PlantParams",
    "ProtocolParams",
    "RigParams",
    "SimParams",
    "TrackingParams",
    "default_config",
    "dumps_toml",
    "load_config",
    "parse_toml",
    "read_toml",
]
