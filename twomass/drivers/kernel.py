"""The stepping kernel of the simulated rig, compiled with numba.

One call advances the closed loop by a block of samples; all state lives in
arrays owned by the caller, so a run can be stepped in one block (the ``sim``
driver) or in many (the target emulator streaming to a host) with bit-identical
results.  The arithmetic per sample is fixed (see :mod:`twomass.experiments.plan`
for the signal chain) and written as plain loops over the small matrices.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numba
import numpy as np
from numba import njit


def _cache_dir() -> None:
    """Compiled code is cached beside this file; where that is not writable (a system-wide
    install) use the user's cache directory, else a temporary one."""
    if os.environ.get("NUMBA_CACHE_DIR") or os.access(Path(__file__).parent, os.W_OK):
        return
    for base in (os.environ.get("XDG_CACHE_HOME"), str(Path.home() / ".cache"), tempfile.gettempdir()):
        if not base:
            continue
        d = Path(base) / "twomass-numba"
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(d, os.W_OK):
            numba.config.CACHE_DIR = str(d)  # type: ignore[attr-defined]  # set at run time, not declared
            return


_cache_dir()

__all__ = ["PARAM_NAMES", "STATUS_NONFINITE", "STATUS_RUNNING", "STATUS_WATCHDOG", "pack_params", "step_block"]

STATUS_RUNNING = 0
STATUS_WATCHDOG = 1
STATUS_NONFINITE = 2
"""The command (before the limits) or the measurement of the last recorded sample is NaN or infinite:
the loop diverged.  That sample is recorded as computed, its command is never applied."""

# scalar parameters, packed into one float64 array (order matters)
PARAM_NAMES = (
    "u_bias_V", "u_gain", "jit_amp_V", "jit_w_rad_s", "jit_phase_rad", "Ts_s",
    "u_min_V", "u_max_V", "y_min_m", "y_max_m", "x1_min_m", "x1_max_m",
    "c0", "c1", "c2", "km_ud_V",
    "F_static_N", "F_coulomb_N", "v_stick_m_s", "mass_m_kg",
    "a10", "a11", "a12", "a13", "b1",
)


def pack_params(**kw: float) -> np.ndarray:
    """Pack the named scalars of :data:`PARAM_NAMES` into the kernel's parameter array."""
    missing = set(PARAM_NAMES) - set(kw)
    if missing:
        raise KeyError(f"missing kernel parameters: {sorted(missing)}")
    return np.array([float(kw[n]) for n in PARAM_NAMES], dtype=np.float64)


@njit(cache=True, nogil=True)
def step_block(k0, k1, xp, xc, dbuf, nd, Ap, Bp, Ep, Ac, Bc, Cc, Dc,
               r, uff, d, noise, par, out_y, out_u, out_x1):  # pragma: no cover - compiled
    """Advance samples ``k0 .. k1-1``; returns ``(status, k_next)``.

    ``status`` is :data:`STATUS_RUNNING` (``k_next = k1``), or :data:`STATUS_WATCHDOG`
    (the measurement left ``[y_min, y_max]``) or :data:`STATUS_NONFINITE` (the raw
    command or the measurement is not finite: the clamp would let a NaN through) at
    sample ``k``, which is recorded and never applied, with ``k_next = k + 1``.

    Parameters (arrays are modified in place)
    ----------
    xp : (4,) plant state [m, m/s, m, m/s]
    xc : (nc,) controller state
    dbuf : (nd+1,) ring buffer of past commands [V], pre-filled with u_hold
    Ap, Bp, Ep : ZOH discretisation of the plant for the effective input (model volts) and a force on m
    Ac, Bc, Cc, Dc : discrete controller, inputs [r, y]
    r, uff, d, noise : per-sample reference [m], feedforward [V], disturbance [V], sensor noise [m]
    par : packed scalars, see PARAM_NAMES
    out_y, out_u, out_x1 : recorded y [m], command u [V], x1 [m]
    """
    u_bias = par[0]
    u_gain = par[1]
    jit_amp = par[2]
    jit_w = par[3]
    jit_ph = par[4]
    Ts = par[5]
    u_lo = par[6]
    u_hi = par[7]
    y_lo = par[8]
    y_hi = par[9]
    x1_lo = par[10]
    x1_hi = par[11]
    c0 = par[12]
    c1 = par[13]
    c2 = par[14]
    km_ud = par[15]
    F_s = par[16]
    F_c = par[17]
    v_stick = par[18]
    mass = par[19]
    a10 = par[20]
    a11 = par[21]
    a12 = par[22]
    a13 = par[23]
    b1 = par[24]
    friction = F_s > 0.0 or F_c > 0.0
    nc = xc.shape[0]
    L = nd + 1
    two_pi = 2.0 * np.pi
    tmp = np.empty(nc)
    x = np.empty(4)
    for k in range(k0, k1):
        # --- measurement
        y = xp[2] + noise[k]
        rk = r[k]
        # --- controller: u_c = C xc + D [r, y]; xc <- A xc + B [r, y]
        uc = Dc[0, 0] * rk + Dc[0, 1] * y
        for i in range(nc):
            uc += Cc[0, i] * xc[i]
        for i in range(nc):
            acc = Bc[i, 0] * rk + Bc[i, 1] * y
            for j in range(nc):
                acc += Ac[i, j] * xc[j]
            tmp[i] = acc
        for i in range(nc):
            xc[i] = tmp[i]
        # --- command: pre-compensation, feedforward, jitter, limits
        u = u_bias + u_gain * (uc + uff[k])
        if jit_amp != 0.0:
            ph = (jit_w * (k * Ts) + jit_ph) % two_pi
            if ph < np.pi:
                u += jit_amp
            else:
                u -= jit_amp
        if not np.isfinite(u + y):  # one test for both: the sum is finite iff both are (|u|, |y| << 1e308)
            out_y[k] = y
            out_u[k] = u
            out_x1[k] = xp[0]
            return STATUS_NONFINITE, k + 1
        if u < u_lo:
            u = u_lo
        elif u > u_hi:
            u = u_hi
        out_y[k] = y
        out_u[k] = u
        out_x1[k] = xp[0]
        # --- stroke watchdog on the measurement
        if y < y_lo or y > y_hi:
            return STATUS_WATCHDOG, k + 1
        # --- input delay (to the sample) and the disturbance at the plant input;
        #     the ring holds the last nd+1 commands: slot k % L now, slot (k+1) % L is k - nd
        w = k % L
        dbuf[w] = u
        v = dbuf[w + 1 if w + 1 < L else 0] + d[k]
        if v < u_lo:
            v = u_lo
        elif v > u_hi:
            v = u_hi
        # --- actuator: static balance at u_ss(x1), incremental gain k_m k_u(x1)
        x1 = xp[0]
        us = c0 + x1 * (c1 + c2 * x1)
        ueff = km_ud * (v / us - 1.0)
        # --- optional Karnopp friction on the active mass
        ff = 0.0
        if friction:
            fnet = mass * (a10 * xp[0] + a11 * xp[1] + a12 * xp[2] + a13 * xp[3] + b1 * ueff)
            if abs(xp[1]) < v_stick:
                if abs(fnet) <= F_s:
                    ff = -fnet
                    xp[1] = 0.0
                else:
                    ff = -F_c if fnet > 0.0 else F_c
            else:
                ff = -F_c if xp[1] > 0.0 else F_c
        # --- plant (exact ZOH)
        for i in range(4):
            acc = Bp[i] * ueff + Ep[i] * ff
            for j in range(4):
                acc += Ap[i, j] * xp[j]
            x[i] = acc
        # --- end stops of the active mass (inelastic)
        if x[0] < x1_lo:
            x[0] = x1_lo
            if x[1] < 0.0:
                x[1] = 0.0
        elif x[0] > x1_hi:
            x[0] = x1_hi
            if x[1] > 0.0:
                x[1] = 0.0
        for i in range(4):
            xp[i] = x[i]
    return STATUS_RUNNING, k1
