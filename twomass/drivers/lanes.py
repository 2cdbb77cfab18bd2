"""Many twins on one plan in lockstep: the lean path of robustness sweeps.

A sweep runs the same plan (controller, reference, feedforward, delay) on many
truths of the twin (Monte Carlo draws of ``[sim]`` / ``[sim.plant]``).  This
module steps ``B`` such *lanes* together, sample by sample, with the lanes as
the innermost (vectorised) loop, and keeps per lane only what the metrics and
the stability verdict need -- no sample arrays.

Per lane the arithmetic is that of :func:`twomass.drivers.kernel.step_block`,
operation by operation and in the same order (no fast-math, no fused
multiply-add), with the same packed parameters (:func:`~twomass.drivers.sim.kernel_params`)
and the same noise stream (:func:`~twomass.drivers.sim.noise_generator`): a lane
reproduces :class:`~twomass.drivers.sim.SimSession` bit for bit
(``tests/test_sweep.py`` checks it).

A lane ends like :class:`~twomass.drivers.sim.SimSession`'s run: at its last sample, at the sample whose
measurement trips the stroke watchdog, or at the sample whose command (before the limits) or measurement is
not finite (the kernel's ``STATUS_NONFINITE``: the loop *diverged*, the clamp would let a NaN through; that
sample is recorded, its command never applied).  A diverged lane has no metrics (NaN): the run it stands for
ends ``aborted`` with a reason starting ``"diverged:"``, and its last recorded sample is not finite.

What is accumulated per lane (over the samples recorded until the run ends,
the watchdog sample included, as the engine's metrics see them):

* over the evaluation window ``[e_lo, e_hi)``: ``sum e^2``, ``max |e|``,
  ``max |u|`` and the count (``e = r - y`` [m], ``u`` the command [V]);
* over two windows at the end of the plan, ``prev = [p0, p1)`` and ``last =
  [p1, p2)``: ``sum e``, ``sum e^2`` and the count, and in ``last`` the number of
  samples at which the actuator is at a limit (command at ``u_min``/``u_max``
  or the active mass at an end stop).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..experiments.plan import ExperimentPlan
from .kernel import PARAM_NAMES
from .sim import Twin, controller_matrices, kernel_params, noise_generator

__all__ = ["CHUNK_SAMPLES", "MAX_LANES", "LaneStats", "run_lanes", "step_lanes"]

CHUNK_SAMPLES = 4096
"""Samples per kernel call: the per-lane noise and disturbance are handed over in chunks of this size."""

MAX_LANES = 256
"""At most this many lanes in one call (memory: a few kB of state and ``2 * CHUNK_SAMPLES * 8`` bytes per lane)."""

# plan-level scalars (gp) and lane-level scalars (lp) taken from the packed kernel parameters
_PLAN_PARAMS = PARAM_NAMES[:12]  # u_bias .. x1_max: identical for all lanes of a plan
_LANE_PARAMS = PARAM_NAMES[12:]  # c0 .. b1: the twin's truth
_NS = 11  # accumulators per lane, see LaneStats


@njit(cache=True, nogil=True)
def step_lanes(k0, k1, alive, kend, diverged, xp, xc, dbuf, nd, Ap, Bp, Ep, Ac, Bc, Cc, Dc,
               r, uff, dch, zch, gp, lp, st):  # pragma: no cover - compiled
    """Advance all lanes over samples ``k0 .. k1-1``; returns the number of lanes still alive.

    Parameters (arrays are modified in place; ``b`` is the lane)
    ----------
    alive : (B,) bool, False once the lane's stroke watchdog fired or it diverged
    kend : (B,) int, samples recorded by a lane whose watchdog fired or that diverged
    diverged : (B,) bool, set when the lane's raw command or measurement was not finite (it ended there)
    xp : (4, B) plant states; xc : (nc, B) controller states; dbuf : (nd+1, B) delay rings
    Ap : (4, 4, B), Bp, Ep : (4, B) ZOH discretisation of each lane's twin
    Ac, Bc, Cc, Dc : the plan's discrete controller (shared)
    r, uff : (n,) the plan's reference [m] and feedforward [V] (shared)
    dch, zch : (CH, B) disturbance [V] and standard normals of samples k0 .. k1-1
    gp : plan scalars: the first 12 kernel parameters, then e_lo, e_hi, p0, p1, p2, any_friction
    lp : (15, B) lane scalars: sensor noise std [m], then kernel parameters c0 .. b1
    st : (11, B) accumulators, see :class:`LaneStats`
    """
    u_bias = gp[0]
    u_gain = gp[1]
    jit_amp = gp[2]
    jit_w = gp[3]
    jit_ph = gp[4]
    Ts = gp[5]
    u_lo = gp[6]
    u_hi = gp[7]
    y_lo = gp[8]
    y_hi = gp[9]
    x1_lo = gp[10]
    x1_hi = gp[11]
    e_lo = int(gp[12])
    e_hi = int(gp[13])
    p0 = int(gp[14])
    p1 = int(gp[15])
    p2 = int(gp[16])
    any_friction = gp[17] != 0.0
    std = lp[0]
    c0 = lp[1]
    c1 = lp[2]
    c2 = lp[3]
    km_ud = lp[4]
    F_s = lp[5]
    F_c = lp[6]
    v_stick = lp[7]
    mass = lp[8]
    a10 = lp[9]
    a11 = lp[10]
    a12 = lp[11]
    a13 = lp[12]
    b1 = lp[13]
    nc = xc.shape[0]
    B = xp.shape[1]
    L = nd + 1
    two_pi = 2.0 * np.pi
    tmp = np.empty((nc, B))
    y = np.empty(B)
    u = np.empty(B)
    x1r = np.empty(B)
    ueff = np.empty(B)
    ff = np.zeros(B)
    bad = np.zeros(B, dtype=np.bool_)
    x = np.empty((4, B))
    n_alive = 0
    for b in range(B):
        if alive[b]:
            n_alive += 1
    for k in range(k0, k1):
        if n_alive == 0:
            break
        rk = r[k]
        c = k - k0
        # --- measurement
        for b in range(B):
            y[b] = xp[2, b] + std[b] * zch[c, b]
            x1r[b] = xp[0, b]
        # --- controller: u_c = C xc + D [r, y]; xc <- A xc + B [r, y]
        for b in range(B):
            u[b] = Dc[0, 0] * rk + Dc[0, 1] * y[b]
        for i in range(nc):
            ci = Cc[0, i]
            for b in range(B):
                u[b] += ci * xc[i, b]
        for i in range(nc):
            bi0 = Bc[i, 0] * rk
            bi1 = Bc[i, 1]
            for b in range(B):
                tmp[i, b] = bi0 + bi1 * y[b]
            for j in range(nc):
                aij = Ac[i, j]
                for b in range(B):
                    tmp[i, b] += aij * xc[j, b]
        for i in range(nc):
            for b in range(B):
                xc[i, b] = tmp[i, b]
        # --- command: pre-compensation, feedforward, jitter, limits
        ufk = uff[k]
        jk = 0.0
        if jit_amp != 0.0:
            ph = (jit_w * (k * Ts) + jit_ph) % two_pi
            jk = jit_amp if ph < np.pi else -jit_amp
        for b in range(B):
            v = u_bias + u_gain * (u[b] + ufk)
            if jit_amp != 0.0:
                v = v + jk
            bad[b] = not np.isfinite(v + y[b])  # as step_block: the sum is finite iff both are (|u|, |y| << 1e308)
            u[b] = u_lo if v < u_lo else (u_hi if v > u_hi else v)
        # --- what the run records at sample k, then the stroke watchdog (branch-free per lane: selects)
        if e_lo <= k < e_hi:
            for b in range(B):
                a = alive[b]
                e = rk - y[b]
                ae = abs(e)
                au = abs(u[b])
                st[0, b] += e * e if a else 0.0
                st[1, b] = ae if (a and ae > st[1, b]) else st[1, b]
                st[2, b] = au if (a and au > st[2, b]) else st[2, b]
                st[3, b] += 1.0 if a else 0.0
        if p0 <= k < p1:
            for b in range(B):
                a = alive[b]
                e = rk - y[b]
                st[4, b] += e if a else 0.0
                st[5, b] += e * e if a else 0.0
                st[6, b] += 1.0 if a else 0.0
        elif p1 <= k < p2:
            for b in range(B):
                a = alive[b]
                e = rk - y[b]
                at = u[b] <= u_lo or u[b] >= u_hi or x1r[b] <= x1_lo or x1r[b] >= x1_hi
                st[7, b] += e if a else 0.0
                st[8, b] += e * e if a else 0.0
                st[9, b] += 1.0 if a else 0.0
                st[10, b] += 1.0 if (a and at) else 0.0
        for b in range(B):
            if alive[b] and (bad[b] or y[b] < y_lo or y[b] > y_hi):  # diverged first: an infinite y is no watchdog trip
                alive[b] = False
                kend[b] = k + 1
                diverged[b] = bad[b]
                n_alive -= 1
        # --- input delay (to the sample) and the disturbance at the plant input
        w = k % L
        rd = w + 1 if w + 1 < L else 0
        for b in range(B):
            dbuf[w, b] = u[b]
        for b in range(B):
            v = dbuf[rd, b] + dch[c, b]
            v = u_lo if v < u_lo else (u_hi if v > u_hi else v)
            xa = xp[0, b]
            us = c0[b] + xa * (c1[b] + c2[b] * xa)
            ueff[b] = km_ud[b] * (v / us - 1.0)
        # --- optional Karnopp friction on the active mass
        if any_friction:
            for b in range(B):
                f = 0.0
                if F_s[b] > 0.0 or F_c[b] > 0.0:
                    fnet = mass[b] * (a10[b] * xp[0, b] + a11[b] * xp[1, b] + a12[b] * xp[2, b] + a13[b] * xp[3, b] + b1[b] * ueff[b])
                    if abs(xp[1, b]) < v_stick[b]:
                        if abs(fnet) <= F_s[b]:
                            f = -fnet
                            xp[1, b] = 0.0
                        else:
                            f = -F_c[b] if fnet > 0.0 else F_c[b]
                    else:
                        f = -F_c[b] if xp[1, b] > 0.0 else F_c[b]
                ff[b] = f
        # --- plant (exact ZOH)
        for i in range(4):
            for b in range(B):
                x[i, b] = Bp[i, b] * ueff[b] + Ep[i, b] * ff[b]
            for j in range(4):
                for b in range(B):
                    x[i, b] += Ap[i, j, b] * xp[j, b]
        # --- end stops of the active mass (inelastic)
        for b in range(B):
            xa = x[0, b]
            va = x[1, b]
            lo = xa < x1_lo
            hi = (not lo) and xa > x1_hi
            x[0, b] = x1_lo if lo else (x1_hi if hi else xa)
            x[1, b] = 0.0 if ((lo and va < 0.0) or (hi and va > 0.0)) else va
        for i in range(4):
            for b in range(B):
                xp[i, b] = x[i, b]
    return n_alive


@dataclass(frozen=True)
class LaneStats:
    """What each lane's run left behind (arrays of length ``B``).

    Attributes
    ----------
    samples : int array
        Samples recorded: the plan's length, or up to and including the sample at which the watchdog fired or
        the lane diverged.
    watchdog : bool array
        The stroke watchdog ended the run.
    diverged : bool array
        The run diverged: its command (before the limits) or measurement became NaN or infinite, which ended it
        (as ``STATUS_NONFINITE`` ends :class:`~twomass.drivers.sim.SimSession`'s run, ``aborted``, reason ``"diverged: ..."``).
        Its metrics and window statistics below are NaN.
    e_rms_mm, e_max_mm, u_max_V : float arrays
        The run's metrics over the evaluation window (as :func:`twomass.evaluate.metrics.run_metrics`).
    n_eval : int array
        Samples in the evaluation window.
    sigma_prev_mm, sigma_last_mm : float arrays
        Standard deviation of ``e`` over the windows ``prev`` and ``last`` at the end of the plan (NaN if empty).
    limit_fraction : float array
        Fraction of ``last`` with the command at ``u_min``/``u_max`` or the active mass at an end stop.
    """

    samples: np.ndarray
    watchdog: np.ndarray
    diverged: np.ndarray
    e_rms_mm: np.ndarray
    e_max_mm: np.ndarray
    u_max_V: np.ndarray
    n_eval: np.ndarray
    sigma_prev_mm: np.ndarray
    sigma_last_mm: np.ndarray
    limit_fraction: np.ndarray


def eval_range(plan: ExperimentPlan) -> tuple[int, int]:
    """Sample range ``[k_lo, k_hi)`` of the evaluation window, as :func:`~twomass.evaluate.metrics.run_metrics` selects it."""
    t = np.arange(plan.n_samples) * plan.Ts_s
    tol = 1e-9 * max(1.0, abs(plan.eval_stop_s))
    idx = np.flatnonzero((t >= plan.eval_start_s - tol) & (t < plan.eval_stop_s - tol))
    if idx.size == 0:
        return 0, 0
    return int(idx[0]), int(idx[-1]) + 1


def _sigma_mm(s: np.ndarray, s2: np.ndarray, n: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s / n
        var = np.maximum(s2 / n - mean * mean, 0.0)
        return np.where(n > 0, np.sqrt(var) * 1e3, np.nan)


def run_lanes(plan: ExperimentPlan, twins: Sequence[Twin], seeds: Sequence[int], windows: tuple[int, int, int],
              disturbances: Sequence[np.ndarray] | None = None,
              discretized: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None) -> LaneStats:
    """Run ``plan`` on each twin of ``twins`` (one lane each) and return the per-lane statistics.

    Parameters
    ----------
    plan : ExperimentPlan
        The shared plan; its own ``seed`` and ``d_V`` are replaced per lane by ``seeds`` and ``disturbances``.
    twins : sequence of Twin
        Each lane's truth; they may differ only in ``[sim]`` / ``[sim.plant]`` (not in the stroke).
    seeds : sequence of int
        Each lane's noise seed (what ``plan.seed`` is for :class:`~twomass.drivers.sim.SimSession`).
    windows : (p0, p1, p2)
        Sample indices of the verdict windows ``prev = [p0, p1)`` and ``last = [p1, p2)``.
    disturbances : sequence of arrays, optional
        Each lane's input disturbance [V] (``plan.n_samples`` values); default ``plan.d_V`` for every lane.
    discretized : sequence of (Ap, Bp, Ep), optional
        Each lane's ``twin.discretize(plan.Ts_s)``, when the caller has it already (it costs a matrix exponential).

    Returns
    -------
    LaneStats
    """
    B = len(twins)
    if not 1 <= B <= MAX_LANES:
        raise ValueError(f"run_lanes needs 1..{MAX_LANES} lanes, got {B}")
    if len(seeds) != B or (disturbances is not None and len(disturbances) != B):
        raise ValueError("one seed (and one disturbance) per lane")
    n = plan.n_samples
    pars = np.stack([kernel_params(plan, tw) for tw in twins], axis=1)  # (25, B)
    if not np.all(pars[:12] == pars[:12, :1]):
        raise ValueError("the lanes of one plan must share the plan-level parameters (limits, stroke)")
    std = np.array([tw.sim.sensor_noise_std_m for tw in twins], dtype=float)
    lp = np.ascontiguousarray(np.vstack([std[None, :], pars[12:]]))
    e_lo, e_hi = eval_range(plan)
    p0, p1, p2 = windows
    any_friction = bool(np.any((lp[6] > 0.0) | (lp[7] > 0.0)))
    gp = np.concatenate([pars[:12, 0], [e_lo, e_hi, p0, p1, p2, 1.0 if any_friction else 0.0]]).astype(np.float64)
    disc = list(discretized) if discretized is not None else [tw.discretize(plan.Ts_s) for tw in twins]
    if len(disc) != B:
        raise ValueError("one discretisation per lane")
    Ap = np.ascontiguousarray(np.stack([d[0] for d in disc], axis=2))
    Bp = np.ascontiguousarray(np.stack([d[1] for d in disc], axis=1))
    Ep = np.ascontiguousarray(np.stack([d[2] for d in disc], axis=1))
    Ac, Bc, Cc, Dc = controller_matrices(plan)
    xp = np.ascontiguousarray(np.repeat(np.asarray(plan.x0, dtype=float)[:, None], B, axis=1))
    xc = np.ascontiguousarray(np.repeat(np.asarray(plan.controller_x0, dtype=float).reshape(-1, 1), B, axis=1))
    nd = plan.delay_samples
    dbuf = np.full((nd + 1, B), plan.u_hold_V)
    alive = np.ones(B, dtype=np.bool_)
    kend = np.full(B, n, dtype=np.int64)
    diverged = np.zeros(B, dtype=np.bool_)
    st = np.zeros((_NS, B))
    rngs = [noise_generator(s) if sd > 0 else None for s, sd in zip(seeds, std, strict=True)]
    CH = min(CHUNK_SAMPLES, max(n, 1))
    zch = np.zeros((CH, B))   # sample-major for the kernel (lanes contiguous) ...
    dch = np.zeros((CH, B))
    zrow = np.zeros((B, CH))  # ... filled lane by lane through these
    drow = np.zeros((B, CH))
    shared_d = disturbances is None
    for k0 in range(0, n, CH):
        k1 = min(n, k0 + CH)
        m = k1 - k0
        for b, rng in enumerate(rngs):
            if rng is not None:
                zrow[b, :m] = rng.standard_normal(m)
            if disturbances is not None:
                drow[b, :m] = disturbances[b][k0:k1]
        zch[:m] = zrow[:, :m].T
        if disturbances is not None:
            dch[:m] = drow[:, :m].T
        if shared_d:
            dch[:m] = plan.d_V[k0:k1, None]
        if step_lanes(k0, k1, alive, kend, diverged, xp, xc, dbuf, nd, Ap, Bp, Ep, Ac, Bc, Cc, Dc,
                      plan.r_m, plan.u_ff_V, dch, zch, gp, lp, st) == 0:
            break
    n_eval = st[3].astype(np.int64)
    ok = ~diverged  # a diverged lane's accumulators hold its non-finite last sample (or ignored it, in a max): no metrics
    with np.errstate(invalid="ignore", divide="ignore"):
        e_rms = np.where(ok & (n_eval > 0), np.sqrt(st[0] / np.maximum(n_eval, 1)) * 1e3, np.nan)
        lim = np.where(ok & (st[9] > 0), st[10] / np.maximum(st[9], 1.0), np.nan)
    return LaneStats(
        samples=kend.copy(),
        watchdog=~alive & ok,
        diverged=diverged.copy(),
        e_rms_mm=e_rms,
        e_max_mm=np.where(ok & (n_eval > 0), st[1] * 1e3, np.nan),
        u_max_V=np.where(ok & (n_eval > 0), st[2], np.nan),
        n_eval=n_eval,
        sigma_prev_mm=np.where(ok, _sigma_mm(st[4], st[5], st[6]), np.nan),
        sigma_last_mm=np.where(ok, _sigma_mm(st[7], st[8], st[9]), np.nan),
        limit_fraction=lim,
    )
