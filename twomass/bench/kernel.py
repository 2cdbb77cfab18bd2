"""The stepping kernel's ns per step (compile time excluded), beside the same loop in plain C.

The C loop (:data:`C_KERNEL`) is compiled with the machine's C compiler, if there is one, and run
on the same plan and state; ``twomass bench`` prints both and their ratio.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..config import Config
from ..drivers.sim import SimSession, twin_from_config

__all__ = ["C_KERNEL", "best_time", "c_reference_ns_per_step", "kernel_ns_per_step"]


def best_time(fn: Callable[[], object], repeat: int) -> float:
    """The shortest wall time of ``repeat`` calls of ``fn`` [s]."""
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
    return best_time(lambda: next(it).step(plan.n_samples), repeat) / plan.n_samples * 1e9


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
