"""twomass: experiment manager and data archive for the non-collocated two-mass oscillator.

Stages, in the order data flows through them::

    params -> model -> design -> experiments (plans) -> drivers -> archive
           -> evaluate (metrics) -> report

``identify`` closes the loop from measured runs back to parameters.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # twomass itself imports nothing: `import twomass` stays instant
    from pathlib import Path

    from .catalog import Catalog
    from .config import Config

__version__ = "0.1.0"
"""The package's version; pyproject.toml reads it from here (importlib.metadata would cost 45 ms per command)."""


def open(path: str | Path | None = None, config: Config | str | Path | None = None) -> Catalog:  # the analyst's entry point
    """The archive at ``path`` for analysis (:func:`twomass.catalog.open`): runs, samples, metadata, Table 2."""
    from .catalog import open as _open

    return _open(path, config)

