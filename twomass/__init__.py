"""twomass: experiment manager and data archive for the non-collocated two-mass oscillator.

Stages, in the order data flows through them::

    params -> model -> design -> experiments (plans) -> drivers -> archive
           -> evaluate (metrics) -> report

``identify`` closes the loop from measured runs back to parameters.
"""

__version__ = "0.1.0"
"""The package's version; pyproject.toml reads it from here (importlib.metadata would cost 45 ms per command)."""
