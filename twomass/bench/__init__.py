"""The benchmarks: numbers, not timed tests (``twomass bench``, ``twomass bench --calibration``, ``twomass sweep --bench``).

- :mod:`.run`: ``twomass bench`` (:func:`run_bench`): one run end to end, the campaign, the archive of
  1000 runs, peak memory, and the numbers of the modules below;
- :mod:`.kernel`: the stepping kernel's ns per step beside the same loop in plain C;
- :mod:`.live`: what ``--live`` costs a run, measured with a hand-written WebSocket viewer;
- :mod:`.link`: a run over the rig protocol, timed from the host (:func:`measure_stream`);
- :mod:`.ctarget`: the C reference target's stream rate and per-sample lateness (:func:`c_target_numbers`), built with make;
- :mod:`.calibration`: ``--calibration`` (:func:`calibration_bench`), the calibrated twin against the emulated test rigs;
- :mod:`.sweep`: ``twomass sweep --bench`` (:func:`~.sweep.sweep_bench`).

A module is imported when it is first used (``from twomass.bench import run_bench`` loads :mod:`.run`
and what it measures; the viewer process of :mod:`.live` loads nothing more).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .calibration import calibration_bench
    from .ctarget import c_target_numbers
    from .kernel import C_KERNEL, c_reference_ns_per_step, kernel_ns_per_step
    from .link import measure_stream
    from .live import measure_overhead
    from .run import run_bench
    from .sweep import sweep_bench

__all__ = ["C_KERNEL", "c_reference_ns_per_step", "c_target_numbers", "calibration_bench", "kernel_ns_per_step",
           "measure_overhead", "measure_stream", "run_bench", "sweep_bench"]

_HOMES = {"C_KERNEL": "kernel", "c_reference_ns_per_step": "kernel", "kernel_ns_per_step": "kernel", "run_bench": "run",
          "calibration_bench": "calibration", "measure_overhead": "live", "measure_stream": "link", "sweep_bench": "sweep",
          "c_target_numbers": "ctarget"}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
