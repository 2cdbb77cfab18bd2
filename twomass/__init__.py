"""twomass: experiment manager and data archive for the non-collocated two-mass oscillator.

Stages, in the order data flows through them::

    params -> model -> design -> experiments (plans) -> drivers -> archive
           -> evaluate (metrics) -> report

``identify`` closes the loop from measured runs back to parameters.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("twomass")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
