"""twomass: experiment manager and data archive for the non-collocated two-mass oscillator.

Stages, in the order data flows through them::

    params -> model -> design -> experiments (plans) -> drivers -> archive
           -> evaluate (metrics) -> report

``identify`` closes the loop from measured runs back to parameters.
"""

import os as _os

# One BLAS thread: every matrix here is small, and a second thread contending with the other core (a pool
# worker, a second command) made the H-infinity synthesis take 2-4 s instead of 0.15 s.  Set before numpy loads;
# a user's own setting wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
"""The package's version; pyproject.toml reads it from here (importlib.metadata would cost 45 ms per command)."""
