"""Robustness sweeps on Dask: the nominal controllers over a delay grid and Monte Carlo draws of the twin's truth.

- :mod:`.spec`: the spec file, validated;
- :mod:`.points`: the deterministic point list (keys, seeds, drawn truths) and its tasks;
- :mod:`.execute`: the Dask part (embedded ``LocalCluster`` or a cluster by address);
- :mod:`.verdict`: the stability criterion;
- :mod:`.store`: ``sweeps/<name>/`` in the archive (atomic chunks, resume);
- :mod:`.linear`: the linear predictions of the boundary;
- :mod:`.report`: figures and tables;
- :mod:`.run`: the whole command (:func:`run_sweep`).
"""

from .criterion import VerdictCriterion
from .spec import SweepSpec, load_spec, parse_spec

__all__ = ["SweepSpec", "VerdictCriterion", "load_spec", "parse_spec", "run_sweep"]


def __getattr__(name: str) -> object:
    if name == "run_sweep":  # imports dask only when a sweep runs
        from .run import run_sweep

        return run_sweep
    raise AttributeError(name)
