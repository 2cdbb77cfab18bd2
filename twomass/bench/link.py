"""The rig link's numbers: a tracking run over protocol v1, timed from the host.

:func:`measure_stream` times one run against a target (an emulator in this process unless
one is given); :func:`rig_numbers` is what ``twomass bench`` reports of it: the throughput of
an unpaced emulator, and the deadline misses, block lateness and host load of a
``twomass rig serve --realtime`` (the C target's: :mod:`.ctarget`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from ..config import Config, load_config
from ..design import build_controller
from ..drivers.rig.client import RigDriver
from ..drivers.rig.emulator import serve_process, start_emulator
from ..errors import DriverError
from ..experiments import tracking_plan
from ..status import RunStatus

__all__ = ["measure_stream", "rig_numbers"]


def measure_stream(cfg: Config | None = None, target: str | None = None, realtime: bool = False,
                   horizon_s: float = 20.0, controller: str = "fo") -> dict[str, Any]:
    """Time one tracking run over the link (an emulator in this process unless ``target`` is given).

    Parameters
    ----------
    cfg : Config, optional
        Host configuration (and the emulator's, when one is started here).
    target : str, optional
        ``HOST:PORT`` of a running target; default: a background emulator on 127.0.0.1.
    realtime : bool
        Pace the background emulator at Ts (ignored with ``target``).
    horizon_s : float
        Tracking horizon [s] (the run lasts ``start_s + horizon_s``).
    controller : str
        ``"fo"`` or ``"hinf"``.

    Returns
    -------
    dict
        ``n_samples``, ``plan_s`` (plan duration), ``load_s`` (connect + upload), ``run_s`` (START to DONE),
        ``samples_per_s``, ``speedup`` (plan duration / run time), the target's ``deadline_misses``,
        ``max_lateness_s`` and ``blocks``, DONE's statistics ``p99_lateness_s``, ``late_samples`` and
        ``lateness_count`` (None from a target that does not send them, docs/protocol.md 8.1), what the
        target's HELLO says of itself (``target_info``), the host's ``host_busy_fraction`` and ``host_max_gap_s``.
    """
    base = cfg or load_config()
    tp = dataclasses.replace(base.protocol.tracking, horizon_s=float(horizon_s),  # the move fits inside a short run
                             transition_s=min(base.protocol.tracking.transition_s, float(horizon_s)))
    run_cfg = dataclasses.replace(base, protocol=dataclasses.replace(base.protocol, tracking=tp))
    plan = tracking_plan(run_cfg, build_controller(run_cfg, controller), 1.0, 1, 1)
    handle = None if target else start_emulator(run_cfg, realtime=realtime)
    where = target or handle.target  # type: ignore[union-attr]
    try:
        drv = RigDriver(run_cfg, where)
        t0 = time.monotonic()
        drv.load(plan)
        t1 = time.monotonic()
        n = sum(len(b) for b in drv.run())
        t2 = time.monotonic()
        end = drv.end
        info = end.info if end else {}
        out = {
            "target": where, "realtime": bool(info.get("realtime")), "n_samples": n, "plan_s": plan.duration_s,
            "load_s": t1 - t0, "run_s": t2 - t1, "total_s": t2 - t0, "samples_per_s": n / (t2 - t1),
            "speedup": plan.duration_s / (t2 - t1), "status": end.status if end else RunStatus.FAILED,
            "deadline_misses": info.get("deadline_misses"), "max_lateness_s": info.get("max_lateness_s"),
            "p99_lateness_s": info.get("p99_lateness_s"), "late_samples": info.get("late_samples"),
            "lateness_count": info.get("lateness_count"), "target_info": info.get("target_info"),
            "blocks": info.get("blocks"), "host_busy_fraction": info.get("host_busy_fraction"),
            "host_max_gap_s": info.get("host_max_gap_s"),
        }
        return out
    finally:
        if handle is not None:
            handle.stop()


def rig_numbers(cfg: Config, realtime: bool) -> dict:
    """A 20 s tracking run over the link: in-process emulator (throughput) or, for ``realtime``, a
    separate ``twomass rig serve --realtime`` process (deadline misses, host load)."""
    if not realtime:
        m = measure_stream(cfg, realtime=False, horizon_s=20.0)
        return {"rig_stream_samples_per_s": m["samples_per_s"], "rig_load_s": m["load_s"], "rig_run_s": m["run_s"]}
    try:
        with serve_process(realtime=True) as target:
            m = measure_stream(cfg, target=target, horizon_s=20.0)
    except DriverError as exc:
        return {"rig_realtime_error": str(exc)}
    return {"rig_realtime_deadline_misses": m["deadline_misses"], "rig_realtime_blocks": m["blocks"],
            "rig_realtime_max_lateness_s": m["max_lateness_s"], "rig_realtime_run_s": m["run_s"],
            "rig_host_busy_fraction": m["host_busy_fraction"],
            # beside the C target's per-sample lateness (twomass.bench.ctarget): the emulator's is per 10 ms block
            "emulator_lateness_p99_us": m["p99_lateness_s"] * 1e6, "emulator_lateness_max_us": m["max_lateness_s"] * 1e6}
