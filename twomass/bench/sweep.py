"""``twomass sweep --bench``: what a sweep costs, measured on the real default tracking protocol.

* per run: the lean path (lanes of the numba kernel, metrics and verdict from
  accumulators) against the ordinary path (``SimSession`` + ``run_metrics``);
* a tracking sweep of about ``points`` runs (both controllers, 41 delay factors
  0.5..2.5, draws of ``k`` (normal 5 %) and ``eta`` (uniform 20 %)) on an
  embedded cluster of 2 workers: wall time, the scheduling overhead;
* the same sweep at 2 000 points with 1 and with 2 workers: throughput;
* peak memory (resident set of the client and of each worker) at 2 000 and at ``points``;
* storage per point (``points.parquet``, and the sweep's directory without the report).
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

import numpy as np

from ..config import Config
from ..sweep.spec import SweepSpec, parse_spec

__all__ = ["LABELS", "bench_spec", "sweep_bench"]

LABELS = [
    ("design_s", "designing both controllers (once per sweep, on the client)", "s"),
    ("lean_ms_per_run", "one 20 s tracking run, lean path (64 lanes), wall", "ms"),
    ("lean_cpu_ms_per_run", "  the same, CPU time of this process", "ms"),
    ("ordinary_ms_per_run", "one 20 s tracking run, SimSession + run_metrics, wall", "ms"),
    ("sweep_points", "large sweep: points", ""),
    ("sweep_wall_s", "  wall time, 2 workers (cluster start to report, design excluded)", "s"),
    ("sweep_wall_with_design_s", "  wall time including the design", "s"),
    ("sweep_exec_s", "  of which running the points", "s"),
    ("sweep_ms_per_point_per_worker", "  per point and worker", "ms"),
    ("sweep_overhead_fraction", "  scheduling overhead (1 - task time / (workers x exec))", ""),
    ("throughput_1_worker", "2 000 points, 1 worker: throughput", "points/s"),
    ("throughput_2_workers", "2 000 points, 2 workers: throughput", "points/s"),
    ("speedup_2_vs_1", "  2 workers / 1 worker", "x"),
    ("peak_rss_small_MB", "peak memory at 2 000 points (client + workers)", "MB"),
    ("peak_rss_large_MB", "peak memory at the large sweep (client + workers)", "MB"),
    ("peak_rss_large_vs_small", "  large / small", "x"),
    ("peak_client_small_MB", "  client at 2 000 points", "MB"),
    ("peak_client_large_MB", "  client at the large sweep", "MB"),
    ("peak_worker_small_MB", "  largest worker at 2 000 points", "MB"),
    ("peak_worker_large_MB", "  largest worker at the large sweep", "MB"),
    ("bytes_per_point", "storage per point (points.parquet)", "B"),
    ("bytes_per_point_dir", "storage per point (sweep directory without the report)", "B"),
]


def bench_spec(name: str, points: int) -> SweepSpec:
    """The benchmark's tracking sweep with about ``points`` runs (82 grid cells)."""
    draws = max(1, math.ceil(points / 82))
    return parse_spec({"sweep": {"name": name, "controllers": ["fo", "hinf"], "protocols": ["tracking"],
                                 "delay_factors": {"start": 0.5, "stop": 2.5, "num": 41}, "draws": draws, "seed": 0,
                                 "uncertainty": {"k": {"dist": "normal", "rel_std": 0.05},
                                                 "eta": {"dist": "uniform", "rel": 0.20}}}})


class _MemorySampler:
    """Samples the resident set of this process and of its descendants (the embedded cluster) every 50 ms."""

    def __init__(self) -> None:
        import psutil

        self._proc = psutil.Process()
        self.client_mb = 0.0
        self.worker_mb = 0.0
        self.total_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        import psutil

        while not self._stop.is_set():
            try:
                own = self._proc.memory_info().rss / 2**20
                kids = []
                for c in self._proc.children(recursive=True):
                    with contextlib.suppress(psutil.Error):
                        kids.append(c.memory_info().rss / 2**20)
            except psutil.Error:
                continue
            self.client_mb = max(self.client_mb, own)
            self.worker_mb = max(self.worker_mb, max(kids, default=0.0))
            self.total_mb = max(self.total_mb, own + sum(kids))
            self._stop.wait(0.05)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _dir_bytes(path: Path, skip: str = "report") -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and skip not in p.relative_to(path).parts)


def _per_run(cfg: Config, ctrls: dict[str, Any]) -> dict[str, float]:
    from ..drivers.lanes import run_lanes
    from ..drivers.sim import SimSession, twin_from_config
    from ..evaluate.metrics import run_metrics
    from ..experiments import tracking_plan

    plan = tracking_plan(cfg, ctrls["hinf"], 1.0, 1, 1)
    tw = twin_from_config(cfg)
    n = plan.n_samples
    w = round(4.0 / plan.Ts_s)
    run_lanes(plan, [tw], [1], (n - 2 * w, n - w, n))  # load the compiled kernel
    B = 64
    t0, c0 = time.perf_counter(), time.process_time()
    run_lanes(plan, [tw] * B, list(range(1, B + 1)), (n - 2 * w, n - w, n))
    lean, lean_cpu = (time.perf_counter() - t0) / B, (time.process_time() - c0) / B
    SimSession(plan, tw).step(100)
    reps = 5
    t0 = time.perf_counter()
    for _ in range(reps):
        s = SimSession(plan, tw)
        s.step(n)
        run_metrics(plan.t_s, plan.r_m, s.y, s.u, plan.eval_start_s, plan.eval_stop_s)
    ordinary = (time.perf_counter() - t0) / reps
    return {"lean_ms_per_run": lean * 1e3, "lean_cpu_ms_per_run": lean_cpu * 1e3, "ordinary_ms_per_run": ordinary * 1e3}


def _sweep(cfg: Config, ctrls: dict[str, Any], root: Path, name: str, points: int, workers: int) -> dict[str, Any]:
    from ..sweep.run import run_sweep

    spec = bench_spec(name, points)
    t0 = time.perf_counter()
    with _MemorySampler() as mem:
        res = run_sweep(spec, cfg, archive=root, workers=workers, controllers=ctrls)
    wall = time.perf_counter() - t0
    pq_bytes = (res.directory / "points.parquet").stat().st_size
    return {"points": res.points, "wall_s": wall, "exec_s": res.run.exec_s, "overhead": res.run.overhead_fraction,
            "throughput": res.run.ran / res.run.exec_s if res.run.exec_s > 0 else None,
            "client_mb": mem.client_mb, "worker_mb": mem.worker_mb, "total_mb": mem.total_mb,
            "bytes_per_point": pq_bytes / res.points, "bytes_per_point_dir": _dir_bytes(res.directory) / res.points,
            "boundary": res.to_dict()["boundary"]}


def sweep_bench(cfg: Config, points: int = 10_000, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the numbers of :data:`LABELS` (and a few more)."""
    from ..sweep.execute import design_controllers

    say = progress or (lambda _m: None)
    out: dict[str, Any] = {}
    say("design")
    t0 = time.perf_counter()
    ctrls = design_controllers(cfg, ("fo", "hinf"))
    out["design_s"] = time.perf_counter() - t0
    say("per run")
    out.update(_per_run(cfg, ctrls))
    with tempfile.TemporaryDirectory(prefix="twomass-sweep-bench-") as td:
        root = Path(td)
        say("2 000 points, 1 worker")
        one = _sweep(cfg, ctrls, root / "one", "bench-small", 2000, 1)
        say("2 000 points, 2 workers")
        small = _sweep(cfg, ctrls, root / "small", "bench-small", 2000, 2)
        say(f"{points} points, 2 workers")
        large = _sweep(cfg, ctrls, root / "large", "bench-large", points, 2)
    out.update({
        "sweep_points": large["points"], "sweep_wall_s": large["wall_s"], "sweep_wall_with_design_s": large["wall_s"] + out["design_s"],
        "sweep_exec_s": large["exec_s"], "sweep_ms_per_point_per_worker": large["exec_s"] * 2 / large["points"] * 1e3,
        "sweep_overhead_fraction": large["overhead"], "sweep_boundary": large["boundary"],
        "throughput_1_worker": one["throughput"], "throughput_2_workers": small["throughput"],
        "speedup_2_vs_1": (small["throughput"] / one["throughput"]) if one["throughput"] and small["throughput"] else None,
        "peak_rss_small_MB": small["total_mb"], "peak_rss_large_MB": large["total_mb"],
        "peak_rss_large_vs_small": large["total_mb"] / small["total_mb"] if small["total_mb"] else None,
        "peak_client_small_MB": small["client_mb"], "peak_client_large_MB": large["client_mb"],
        "peak_worker_small_MB": small["worker_mb"], "peak_worker_large_MB": large["worker_mb"],
        "bytes_per_point": large["bytes_per_point"], "bytes_per_point_dir": large["bytes_per_point_dir"],
        "small_points": small["points"], "load_average": list(np.round(_loadavg(), 2)),
    })
    return out


def _loadavg() -> tuple[float, float, float]:
    import os

    try:
        return os.getloadavg()
    except OSError:  # pragma: no cover
        return (float("nan"),) * 3
