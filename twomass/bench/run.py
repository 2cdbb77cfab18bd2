"""``twomass bench``: every number of it, and those of one run, the campaign and the archive.

* one 20 s run end to end (plan, simulation, archive), and its parts:
  archiving one run (MCAP + parquet) and reading its samples back;
* the 36-run campaign as a cold ``twomass campaign`` process (runs, evaluation and
  report; ``campaign_cold_s``) and the stored bytes per sample of its runs, MCAP and
  parquet together (``bytes_per_sample``); the same campaign in this process;
* ``archive list`` and ``report`` over an archive of 1000 runs, in this process and as
  ``twomass`` processes: ``report_1000_cli_s`` into a new directory with the figure store
  holding this configuration's figures (a user's second report), ``report_1000_cold_s`` with an
  empty store (the first report ever drawn of a configuration);
* peak memory.

:func:`run_bench` adds the kernel's (:mod:`.kernel`), the live view's (:mod:`.live`), the
rig link's (:mod:`.link`) and the C reference target's numbers (:mod:`.ctarget`; with ``quick``
only its stream rate, not its paced 21 s run).  The bench keeps its own figure store (``TWOMASS_CACHE_DIR``
in its temporary directory): it neither reads nor fills the user's.
"""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..archive import open_archive
from ..config import Config
from ..design import build_controller
from ..drivers.sim import SimDriver
from ..engine import execute
from ..experiments import tracking_plan
from ..processes import child_env
from .ctarget import c_target_numbers
from .kernel import best_time, c_reference_ns_per_step, kernel_ns_per_step
from .link import rig_numbers
from .live import measure_overhead
from .scale import reps_numbers

__all__ = ["run_bench"]


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0  # Linux: kB


def _many_runs(root: Path, n: int, samples: int = 50) -> float:
    """Fill an archive with ``n`` small complete runs (both protocols, controllers, delays) and their metrics."""
    from ..evaluate.evaluation import evaluate_archive

    a = open_archive(root, create=True)
    ks = np.arange(samples)
    t0 = time.perf_counter()
    protos, ctrls, delays = ("tracking", "disturbance"), ("fo", "hinf"), (0.9, 1.0, 1.1)
    for i in range(n):
        meta = {"protocol": protos[i % 2], "controller": ctrls[(i // 2) % 2], "delay_factor": delays[(i // 4) % 3],
                "repetition": i // 12 + 1, "seed": i, "driver": "sim", "Ts_s": 2e-4, "eval_start_s": 0.0,
                "eval_stop_s": samples * 2e-4, "config_digest": "bench"}
        with a.begin_run(meta) as w:
            w.append({"k": ks, "t_s": ks * 2e-4, "r_m": np.full(samples, 0.01), "y_m": 0.01 + 1e-4 * np.sin(ks + i),
                      "u_V": np.full(samples, 4.2), "u_ff_V": np.zeros(samples), "d_V": np.zeros(samples)})
    evaluate_archive(a)
    return time.perf_counter() - t0


def _bytes_per_sample(archive, run_ids: Sequence[str] | None = None) -> float | None:
    """Stored bytes per sample of the archive's runs (or of ``run_ids``): MCAP and samples parquet together."""
    idx = archive.index()
    if run_ids is not None:
        idx = idx[idx["run_id"].isin(list(run_ids))]
    n = int(idx["samples"].sum())
    size = sum((archive.root / str(r["mcap"])).stat().st_size + (archive.root / str(r["samples_file"])).stat().st_size for _, r in idx.iterrows())
    return size / n if n else None


def _cli_s(args: Sequence[str], repeat: int = 1, cache_dir: Path | None = None) -> float | None:
    """Best wall time of ``repeat`` ``twomass ARGS`` processes [s] (stdout discarded); None if one failed.
    ``cache_dir``: their ``TWOMASS_CACHE_DIR`` (default: this process's)."""
    from ..cachestore import CACHE_ENV as STORE_ENV

    env = child_env() if cache_dir is None else child_env({**os.environ, STORE_ENV: str(cache_dir)})  # ends with the bench
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "twomass", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           env=env, check=False)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            return None
        best = wall if best is None else min(best, wall)
    return best


def _designs_only(cache: Path, fresh: Path) -> Path:
    """A cache root at ``fresh`` holding the designs of ``cache`` and no figure: a first report of a configuration
    whose designs are stored (after a ``twomass design`` or a campaign), figures drawn anew."""
    import shutil

    if (cache / "designs").is_dir() and not (fresh / "designs").exists():
        shutil.copytree(cache / "designs", fresh / "designs")
    return fresh


@contextlib.contextmanager
def _own_store(root: Path):
    """The bench's figure store under ``root`` for the duration (this process and the processes it starts)."""
    from ..cachestore import CACHE_ENV as STORE_ENV

    old = os.environ.get(STORE_ENV)
    os.environ[STORE_ENV] = str(root / "cache")
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(STORE_ENV, None)
        else:
            os.environ[STORE_ENV] = old


def _campaign_cold(cfg: Config, root: Path, cache: Path) -> dict:
    """``twomass campaign`` as a new process (imports, 36 runs on 2 workers, evaluation, report) with this
    configuration and the cache root ``cache``: its wall time and the stored bytes per sample of its runs.

    First with ``cache`` empty (nothing stored: the designs are made, ``campaign_first_s``), then again into a
    new archive with the designs that run stored and an empty figure store (``campaign_cold_s``: a user's
    campaign after ``twomass design``, or of a configuration run before)."""
    cfg_file = root.with_suffix(".toml")
    cfg_file.write_text(cfg.to_toml())
    from ..cachestore import CACHE_ENV as STORE_ENV

    out: dict = {}
    for key, archive, cache_root in (("campaign_first_s", root.with_name(root.name + "-first"), cache),
                                     ("campaign_cold_s", root, _designs_only(cache, cache.with_name(cache.name + "-designs")))):
        env = child_env({**os.environ, STORE_ENV: str(cache_root)})
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "twomass", "--config", str(cfg_file), "campaign", "--archive", str(archive),
                            "--json"], capture_output=True, check=False, env=env)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            return {"campaign_cold_error": r.stderr.decode(errors="replace").strip().splitlines()[-1:]}
        out[key] = wall
    return {**out, "bytes_per_sample": _bytes_per_sample(open_archive(root))}


RUN_REPEATS = 5
"""``run_end_to_end_s`` is the median of this many runs (after one that loads the kernel and predicts the loop)."""


def run_bench(cfg: Config, quick: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Run the benchmarks; returns the numbers (see the module docstring)."""
    say = progress or (lambda _msg: None)
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="twomass-bench-") as td, _own_store(Path(td)):
        root = Path(td)
        ctrl = build_controller(cfg, "fo")
        plan = tracking_plan(cfg, ctrl, 1.0, 1, 1)
        say("kernel")
        out["kernel_ns_per_step"] = kernel_ns_per_step(cfg, plan)
        c_ns, c_diff = c_reference_ns_per_step(cfg, plan)
        out["c_reference_ns_per_step"] = c_ns
        out["kernel_vs_c"] = out["kernel_ns_per_step"] / c_ns if c_ns else None
        out["c_reference_max_abs_diff_y_m"] = c_diff
        out["steps_per_run"] = plan.n_samples
        say("one run")
        a = open_archive(root / "one", create=True)
        hinf = build_controller(cfg, "hinf")  # designing is a stage of its own: a campaign designs once
        driver = SimDriver(cfg)
        times = []
        for rep in range(1, RUN_REPEATS + 2):
            t0 = time.perf_counter()
            s = execute(tracking_plan(cfg, hinf, 1.0, rep, rep), driver, a, cfg)
            times.append(time.perf_counter() - t0)
        out["run_end_to_end_s"] = out["run_s"] = float(np.median(times[1:]))
        out["run_first_s"] = times[0]
        # archiving alone: the same samples once more through the writer
        df = a.samples(s.run_id)
        cols = {c: df[c].to_numpy() for c in df.columns}
        t0 = time.perf_counter()
        with a.begin_run({"protocol": "tracking", "controller": "hinf", "delay_factor": 1.0, "repetition": 99}) as w:
            w.append(cols)
        out["archive_write_s"] = time.perf_counter() - t0
        out["archive_write_samples"] = len(df)
        out["samples_read_s"] = best_time(lambda: a.samples(s.run_id), 5)
        out["run_bytes_per_sample"] = _bytes_per_sample(a, [s.run_id])
        if not quick:
            say("campaign (a cold `twomass campaign` process, without and with stored designs)")
            out.update(_campaign_cold(cfg, root / "campaign", root / "campaign-cache"))
            from ..campaign import run_campaign
            from ..engine import RunContext
            from ..report.build import build_report

            say("campaign (in this process)")
            t0 = time.perf_counter()
            res = run_campaign(cfg, RunContext(open_archive(root / "campaign-lib", create=True), workers=2))
            out["campaign_s"] = time.perf_counter() - t0
            out["campaign_runs"] = len(res)
            t0 = time.perf_counter()
            build_report(cfg, open_archive(root / "campaign-lib"), root / "campaign-report")
            out["campaign_report_s"] = time.perf_counter() - t0
            say("1000 runs")
            out["fill_1000_runs_s"] = _many_runs(root / "many", 1000)
            big = open_archive(root / "many")
            out["list_1000_s"] = best_time(big.runs, 3)
            out["list_1000_cli_s"] = _cli_s(["archive", "list", "--archive", str(big.root), "--json"], repeat=3)
            t0 = time.perf_counter()
            build_report(cfg, big, root / "many-report", any_config=True)
            out["report_1000_s"] = time.perf_counter() - t0
            cfg_file = root / "bench.toml"
            cfg_file.write_text(cfg.to_toml())
            report = ["--config", str(cfg_file), "report", "--archive", str(big.root), "--any-config", "--json"]
            out["report_1000_cli_s"] = min((t for t in (_cli_s([*report, "--out", str(root / f"many-report-{i}")])
                                                       for i in range(3)) if t is not None), default=None)
            out["report_1000_cold_s"] = _cli_s([*report, "--out", str(root / "many-report-cold")],
                                               cache_dir=_designs_only(root / "cache", root / "cache-empty"))
            say("many repetitions (run --reps 10, 100, 300 as processes)")
            out.update(reps_numbers(root / "reps"))
        else:
            out["campaign_s"] = None
        say("live view")
        out["live_overhead"] = measure_overhead(cfg)["live_overhead"]  # best of 3, one subscribed client
        say("rig link")
        out.update(rig_numbers(cfg, realtime=False))
        if not quick:
            say("rig realtime (20 s)")
            out.update(rig_numbers(cfg, realtime=True))
        say("C target" if quick else "C target (and a paced 20 s run)")
        out.update(c_target_numbers(cfg, quick=quick))
    out["peak_rss_MB"] = _peak_rss_mb()
    return out
