"""``twomass bench``: numbers, not timed tests.

* the stepping kernel's ns per step (compile time excluded), beside the same
  loop written in plain C and compiled with the machine's C compiler (if any);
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

The bench keeps its own figure store (``TWOMASS_CACHE_DIR`` in its temporary directory): it
neither reads nor fills the user's.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .archive import open_archive
from .config import Config
from .design import build_controller
from .drivers.sim import SimDriver, SimSession, twin_from_config
from .engine import execute
from .experiments import tracking_plan

__all__ = ["C_KERNEL", "c_reference_ns_per_step", "kernel_ns_per_step", "run_bench"]


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _session(cfg: Config, plan) -> SimSession:
    return SimSession(plan, twin_from_config(cfg))


def kernel_ns_per_step(cfg: Config, plan, repeat: int = 5) -> float:
    """Best-of-``repeat`` time of one whole run in the compiled kernel, per step [ns]."""
    _session(cfg, plan).step(100)  # compile / load from cache
    sessions = [_session(cfg, plan) for _ in range(repeat)]
    it = iter(sessions)
    return _best(lambda: next(it).step(plan.n_samples), repeat) / plan.n_samples * 1e9


C_KERNEL = r"""
#include <math.h>
/* The same loop as twomass.drivers.kernel.step_block, in plain C (reference for the benchmark). */
int step_block(long k0, long k1, double *xp, double *xc, double *dbuf, long nd, long nc,
               const double *Ap, const double *Bp, const double *Ep, const double *Ac, const double *Bc,
               const double *Cc, const double *Dc, const double *r, const double *uff, const double *d,
               const double *noise, const double *par, double *out_y, double *out_u, double *out_x1) {
    double u_bias = par[0], u_gain = par[1], jit_amp = par[2], jit_w = par[3], jit_ph = par[4], Ts = par[5];
    double u_lo = par[6], u_hi = par[7], y_lo = par[8], y_hi = par[9], x1_lo = par[10], x1_hi = par[11];
    double c0 = par[12], c1 = par[13], c2 = par[14], km_ud = par[15], F_s = par[16], F_c = par[17];
    double v_stick = par[18], mass = par[19], a10 = par[20], a11 = par[21], a12 = par[22], a13 = par[23], b1 = par[24];
    int friction = F_s > 0.0 || F_c > 0.0;
    long L = nd + 1;
    double tmp[64], x[4];
    const double two_pi = 2.0 * M_PI;
    for (long k = k0; k < k1; k++) {
        double y = xp[2] + noise[k], rk = r[k];
        double uc = Dc[0] * rk + Dc[1] * y;
        for (long i = 0; i < nc; i++) uc += Cc[i] * xc[i];
        for (long i = 0; i < nc; i++) {
            double acc = Bc[2 * i] * rk + Bc[2 * i + 1] * y;
            for (long j = 0; j < nc; j++) acc += Ac[i * nc + j] * xc[j];
            tmp[i] = acc;
        }
        for (long i = 0; i < nc; i++) xc[i] = tmp[i];
        double u = u_bias + u_gain * (uc + uff[k]);
        if (jit_amp != 0.0) {
            double ph = fmod(jit_w * (k * Ts) + jit_ph, two_pi);
            if (ph < 0) ph += two_pi;
            u += (ph < M_PI) ? jit_amp : -jit_amp;
        }
        if (!isfinite(u + y)) { out_y[k] = y; out_u[k] = u; out_x1[k] = xp[0]; return (int)(k + 1); }
        if (u < u_lo) u = u_lo; else if (u > u_hi) u = u_hi;
        out_y[k] = y; out_u[k] = u; out_x1[k] = xp[0];
        if (y < y_lo || y > y_hi) return (int)(k + 1);
        dbuf[k % L] = u;
        double v = dbuf[((k - nd) % L + L) % L] + d[k];
        if (v < u_lo) v = u_lo; else if (v > u_hi) v = u_hi;
        double x1 = xp[0];
        double us = c0 + x1 * (c1 + c2 * x1);
        double ueff = km_ud * (v / us - 1.0);
        double ff = 0.0;
        if (friction) {
            double fnet = mass * (a10 * xp[0] + a11 * xp[1] + a12 * xp[2] + a13 * xp[3] + b1 * ueff);
            if (fabs(xp[1]) < v_stick) {
                if (fabs(fnet) <= F_s) { ff = -fnet; xp[1] = 0.0; } else ff = fnet > 0.0 ? -F_c : F_c;
            } else ff = xp[1] > 0.0 ? -F_c : F_c;
        }
        for (int i = 0; i < 4; i++) {
            double acc = Bp[i] * ueff + Ep[i] * ff;
            for (int j = 0; j < 4; j++) acc += Ap[i * 4 + j] * xp[j];
            x[i] = acc;
        }
        if (x[0] < x1_lo) { x[0] = x1_lo; if (x[1] < 0.0) x[1] = 0.0; }
        else if (x[0] > x1_hi) { x[0] = x1_hi; if (x[1] > 0.0) x[1] = 0.0; }
        for (int i = 0; i < 4; i++) xp[i] = x[i];
    }
    return 0;
}
"""


def _compile_c(workdir: Path) -> ctypes.CDLL | None:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    src = workdir / "kernel.c"
    lib = workdir / "kernel.so"
    src.write_text(C_KERNEL)
    res = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src), "-lm"], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        return None
    return ctypes.CDLL(str(lib))


def c_reference_ns_per_step(cfg: Config, plan, repeat: int = 5) -> tuple[float | None, float | None]:
    """The C loop's ns per step on the same plan, and the largest |y| difference to the numba kernel."""
    with tempfile.TemporaryDirectory() as td:
        lib = _compile_c(Path(td))
        if lib is None:
            return None, None
        dp = ctypes.POINTER(ctypes.c_double)

        def ptr(a: np.ndarray):
            return a.ctypes.data_as(dp)

        best = np.inf
        y_ref = np.zeros(0)
        for _ in range(repeat):
            s = _session(cfg, plan)
            p = plan
            args = [ctypes.c_long(0), ctypes.c_long(p.n_samples), ptr(s.xp), ptr(s.xc), ptr(s.dbuf), ctypes.c_long(s.nd),
                    ctypes.c_long(s.xc.size), ptr(np.ascontiguousarray(s.Ap)), ptr(s.Bp), ptr(s.Ep),
                    ptr(np.ascontiguousarray(s.Ac)), ptr(np.ascontiguousarray(s.Bc)), ptr(np.ascontiguousarray(s.Cc)),
                    ptr(np.ascontiguousarray(s.Dc)), ptr(p.r_m), ptr(p.u_ff_V), ptr(p.d_V), ptr(s.noise), ptr(s.par),
                    ptr(s.y), ptr(s.u), ptr(s.x1)]
            t0 = time.perf_counter()
            lib.step_block(*args)
            best = min(best, time.perf_counter() - t0)
            y_ref = s.y.copy()
        s = _session(cfg, plan)
        s.step(plan.n_samples)
        diff = float(np.max(np.abs(s.y - y_ref)))
        return best / plan.n_samples * 1e9, diff


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0  # Linux: kB


def _many_runs(root: Path, n: int, samples: int = 50) -> float:
    """Fill an archive with ``n`` small complete runs (both protocols, controllers, delays) and their metrics."""
    from .evaluate.evaluation import evaluate_archive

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
    from .report.figcache import STORE_ENV

    env = dict(os.environ) if cache_dir is None else {**os.environ, STORE_ENV: str(cache_dir)}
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


@contextlib.contextmanager
def _own_store(root: Path):
    """The bench's figure store under ``root`` for the duration (this process and the processes it starts)."""
    from .report.figcache import STORE_ENV

    old = os.environ.get(STORE_ENV)
    os.environ[STORE_ENV] = str(root / "cache")
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(STORE_ENV, None)
        else:
            os.environ[STORE_ENV] = old


def _campaign_cold(cfg: Config, root: Path) -> dict:
    """``twomass campaign`` as a new process (imports, designs, 36 runs on 2 workers, evaluation, report)
    with this configuration: its wall time and the stored bytes per sample of its runs."""
    cfg_file = root.with_suffix(".toml")
    cfg_file.write_text(cfg.to_toml())
    t0 = time.perf_counter()
    from .report.figcache import STORE_ENV

    env = {**os.environ, STORE_ENV: str(root.with_name(root.name + "-cache"))}  # cold: an empty figure store
    r = subprocess.run([sys.executable, "-m", "twomass", "--config", str(cfg_file), "campaign", "--archive", str(root), "--json"],
                       capture_output=True, check=False, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        return {"campaign_cold_error": r.stderr.decode(errors="replace").strip().splitlines()[-1:]}
    return {"campaign_cold_s": wall, "bytes_per_sample": _bytes_per_sample(open_archive(root))}


def _rig_numbers(cfg: Config, realtime: bool) -> dict:
    """A 20 s tracking run over the link: in-process emulator (throughput) or, for ``realtime``, a
    separate ``twomass rig serve --realtime`` process (deadline misses, host load)."""
    from .drivers.rig.client import measure_stream

    if not realtime:
        m = measure_stream(cfg, realtime=False, horizon_s=20.0)
        return {"rig_stream_samples_per_s": m["samples_per_s"], "rig_load_s": m["load_s"], "rig_run_s": m["run_s"]}
    from .drivers.rig.emulator import serve_process
    from .errors import DriverError

    try:
        with serve_process(realtime=True) as target:
            m = measure_stream(cfg, target=target, horizon_s=20.0)
    except DriverError as exc:
        return {"rig_realtime_error": str(exc)}
    return {"rig_realtime_deadline_misses": m["deadline_misses"], "rig_realtime_blocks": m["blocks"],
            "rig_realtime_max_lateness_s": m["max_lateness_s"], "rig_realtime_run_s": m["run_s"],
            "rig_host_busy_fraction": m["host_busy_fraction"]}


def run_bench(cfg: Config, quick: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Run the benchmarks; returns the numbers (see the module docstring)."""
    say = progress or (lambda _msg: None)
    out: dict = {}
    ctrl = build_controller(cfg, "fo")
    plan = tracking_plan(cfg, ctrl, 1.0, 1, 1)
    say("kernel")
    out["kernel_ns_per_step"] = kernel_ns_per_step(cfg, plan)
    c_ns, c_diff = c_reference_ns_per_step(cfg, plan)
    out["c_reference_ns_per_step"] = c_ns
    out["kernel_vs_c"] = out["kernel_ns_per_step"] / c_ns if c_ns else None
    out["c_reference_max_abs_diff_y_m"] = c_diff
    out["steps_per_run"] = plan.n_samples
    with tempfile.TemporaryDirectory(prefix="twomass-bench-") as td, _own_store(Path(td)):
        root = Path(td)
        say("one run")
        a = open_archive(root / "one", create=True)
        hinf = build_controller(cfg, "hinf")  # designing is a stage of its own: a campaign designs once
        t0 = time.perf_counter()
        p = tracking_plan(cfg, hinf, 1.0, 1, 1)
        s = execute(p, SimDriver(cfg), a, cfg)
        out["run_end_to_end_s"] = out["run_s"] = time.perf_counter() - t0
        # archiving alone: the same samples once more through the writer
        df = a.samples(s.run_id)
        cols = {c: df[c].to_numpy() for c in df.columns}
        t0 = time.perf_counter()
        with a.begin_run({"protocol": "tracking", "controller": "hinf", "delay_factor": 1.0, "repetition": 2}) as w:
            w.append(cols)
        out["archive_write_s"] = time.perf_counter() - t0
        out["archive_write_samples"] = len(df)
        out["samples_read_s"] = _best(lambda: a.samples(s.run_id), 5)
        out["run_bytes_per_sample"] = _bytes_per_sample(a, [s.run_id])
        if not quick:
            say("campaign (a cold `twomass campaign` process)")
            out.update(_campaign_cold(cfg, root / "campaign"))
            from .campaign import run_campaign
            from .engine import RunContext
            from .report.build import build_report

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
            out["list_1000_s"] = _best(big.runs, 3)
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
                                               cache_dir=root / "cache-empty")
        else:
            out["campaign_s"] = None
    say("live view")
    from .live import measure_overhead

    out["live_overhead"] = measure_overhead(cfg)["live_overhead"]  # best of 3, one subscribed client
    say("rig link")
    out.update(_rig_numbers(cfg, realtime=False))
    if not quick:
        say("rig realtime (20 s)")
        out.update(_rig_numbers(cfg, realtime=True))
    out["peak_rss_MB"] = _peak_rss_mb()
    return out


def _say_rig(say: Callable[[str], None], rig: str, message: str) -> None:
    say(f"rig {rig}: {message}")


def calibration_bench(rigs: Sequence[str] | None = None, progress: Callable[[str], None] | None = None,
                      grid_mm: Sequence[float] | None = None) -> dict:
    """The calibration workflow (:func:`twomass.prediction.predict_rig`) on the emulated test rigs.

    Returns ``{"rigs": {name: result}}``, each with the worst cell per metric and a ``status``: ``"pass"``
    (every cell within :data:`~twomass.prediction.TOLERANCES`), ``"refused"`` (a stage refused with its
    reason before the campaign ran anything: an untrustworthy fit, an unstable loop, a disturbance the
    model predicts would hit a limit) or ``"fail"`` (cells out of tolerance).
    """
    from .errors import InputError, TwomassError
    from .prediction import RIGS, predict_rig

    names = list(RIGS) if not rigs else [str(r).upper() for r in rigs]
    unknown = [n for n in names if n not in RIGS]
    if unknown:
        raise InputError(f"unknown rig '{unknown[0]}' (choose from {', '.join(RIGS)})")
    def say(message: str) -> None:
        if progress is not None:
            progress(message)

    out: dict = {"rigs": {}}
    with tempfile.TemporaryDirectory(prefix="twomass-calibration-") as td:
        for name in names:
            try:
                res = predict_rig(RIGS[name], Path(td) / name, grid_mm=grid_mm, say=functools.partial(_say_rig, say, name))
                res["status"] = "pass" if res["ok"] else "fail"
            except TwomassError as exc:  # a refused stage is a result of the benchmark, not its end
                res = {"truth": RIGS[name], "error": str(exc), "ok": False, "status": "refused"}
            out["rigs"][name] = res
    return out
