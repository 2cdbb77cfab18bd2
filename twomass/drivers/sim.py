"""Driver ``sim``: the nonlinear twin of the lab rig, stepped at Ts.

The twin's truth comes from ``[sim]`` and ``[sim.plant]`` (which may differ
from the model the controllers were designed on):

* linear mechanics of Sec. 2 with the twin's Table 1, exact ZOH discretisation;
* actuator: holds the load at the true ``u_ss(x1)``; around it the incremental
  gain is ``k_m k_u(x1)`` with ``k_u = u_d / u_ss(x1)``, i.e. the effective
  model input is ``k_m u_d (v / u_ss(x1) - 1)`` for a plant input ``v`` [V];
* input saturation, end stops of the active mass, the input delay to the
  sample, the jitter of the plan, optional Karnopp friction and sensor noise.

The twin runs as fast as it can; with ``realtime=True`` it is paced at ``Ts``
like the rig (a 21 s run takes 21 s), so that a run can be watched live.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .. import model
from ..config import Config, PlantParams, SimParams
from ..experiments.plan import ExperimentPlan
from ..status import RunStatus
from .base import RunEnd, SampleBatch
from .kernel import STATUS_NONFINITE, STATUS_WATCHDOG, pack_params, step_block

__all__ = ["SimDriver", "SimSession", "Twin", "controller_matrices", "kernel_params", "noise_generator", "twin_from_config", "zoh"]


def zoh(A: np.ndarray, B: np.ndarray, Ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the matrix exponential."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = sla.expm(M * Ts_s)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class Twin:
    """The simulated rig's truth (plant, actuator, sensor, friction, end stops)."""

    plant: PlantParams
    sim: SimParams
    x1_min_m: float
    x1_max_m: float

    @property
    def u_d_V(self) -> float:
        return model.gravity_feedforward(self.plant)

    def discretize(self, Ts_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mechanics' exact ZOH ``(A_d, B_d, E_d)`` at ``Ts_s`` [s] (computed once per plant and Ts; read-only)."""
        return _discretize_plant(self.plant, float(Ts_s))


@functools.lru_cache(maxsize=32)
def _discretize_plant(plant: PlantParams, Ts_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sm = model.state_matrices(plant)
    Ad, BE = zoh(sm.A, np.hstack([sm.B, sm.E[:, :1]]), Ts_s)
    out = (np.ascontiguousarray(Ad), np.ascontiguousarray(BE[:, 0]), np.ascontiguousarray(BE[:, 1]))
    for a in out:
        a.flags.writeable = False  # shared by every session
    return out


def twin_from_config(cfg: Config) -> Twin:
    """The twin described by ``[sim]``, ``[sim.plant]`` (over ``[plant]``) and the rig's stroke."""
    return Twin(plant=cfg.sim_plant, sim=cfg.sim, x1_min_m=cfg.rig.x1_min_m, x1_max_m=cfg.rig.x1_max_m)



def controller_matrices(plan: ExperimentPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The plan's discrete controller ``(A, B, C, D)`` as contiguous float arrays (empty for open loop)."""
    ctrl = plan.controller
    if ctrl is None:
        return np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), np.zeros((1, 2))
    A, B, C, D = (np.ascontiguousarray(M, dtype=float) for M in (ctrl.A, ctrl.B, ctrl.C, ctrl.D))
    return A, B, C, D


def noise_generator(seed: int) -> np.random.Generator:
    """The generator of a run's sensor noise: ``noise[k] = std * z[k]`` with ``z`` its standard normals in order."""
    return np.random.default_rng([int(seed), 0x5E750])


def kernel_params(plan: ExperimentPlan, twin: Twin) -> np.ndarray:
    """The kernel's packed scalars (:data:`~twomass.drivers.kernel.PARAM_NAMES`) for ``plan`` on ``twin``."""
    sm = model.state_matrices(twin.plant)
    c = twin.sim.u_ss_coeffs
    return pack_params(
        u_bias_V=plan.u_bias_V, u_gain=plan.u_gain,
        jit_amp_V=plan.jitter_amplitude_V, jit_w_rad_s=plan.jitter_freq_rad_s, jit_phase_rad=plan.jitter_phase_rad,
        Ts_s=plan.Ts_s, u_min_V=plan.limits.u_min_V, u_max_V=plan.limits.u_max_V,
        y_min_m=plan.limits.y_min_m, y_max_m=plan.limits.y_max_m,
        x1_min_m=twin.x1_min_m, x1_max_m=twin.x1_max_m,
        c0=c[0], c1=c[1], c2=c[2], km_ud_V=twin.sim.k_m * twin.u_d_V,
        F_static_N=twin.sim.static_friction_N, F_coulomb_N=twin.sim.coulomb_friction_N,
        v_stick_m_s=twin.sim.stick_velocity_m_s, mass_m_kg=twin.plant.m,
        a10=sm.A[1, 0], a11=sm.A[1, 1], a12=sm.A[1, 2], a13=sm.A[1, 3], b1=sm.B[1, 0],
    )


class SimSession:
    """One plan on the twin, steppable in blocks; the arrays hold everything recorded so far."""

    def __init__(self, plan: ExperimentPlan, twin: Twin) -> None:
        self.plan = plan
        n = plan.n_samples
        Ts = plan.Ts_s
        self.Ap, self.Bp, self.Ep = twin.discretize(Ts)
        self.Ac, self.Bc, self.Cc, self.Dc = controller_matrices(plan)
        self.xc = np.array(plan.controller_x0, dtype=float).copy()
        self.xp = np.array(plan.x0, dtype=float)
        self.nd = plan.delay_samples
        self.dbuf = np.full(self.nd + 1, plan.u_hold_V)
        std = twin.sim.sensor_noise_std_m
        self.noise = noise_generator(plan.seed).normal(0.0, std, n) if std > 0 else np.zeros(n)
        self.par = kernel_params(plan, twin)
        self.y = np.zeros(n)
        self.u = np.zeros(n)
        self.x1 = np.zeros(n)
        self.k = 0
        self.status = RunStatus.RUNNING
        self.reason = ""

    @property
    def done(self) -> bool:
        return self.status != RunStatus.RUNNING

    def step(self, n: int) -> tuple[int, int]:
        """Advance up to ``n`` samples; returns the range ``(k0, k1)`` that was recorded."""
        if self.done:
            return self.k, self.k
        k0 = self.k
        k1 = min(self.plan.n_samples, k0 + int(n))
        p = self.plan
        status, kn = step_block(k0, k1, self.xp, self.xc, self.dbuf, self.nd, self.Ap, self.Bp, self.Ep,
                                self.Ac, self.Bc, self.Cc, self.Dc, p.r_m, p.u_ff_V, p.d_V, self.noise,
                                self.par, self.y, self.u, self.x1)
        self.k = kn
        if status == STATUS_WATCHDOG:
            self.status = RunStatus.ABORTED
            self.reason = (f"stroke watchdog: y = {self.y[kn - 1] * 1e3:.3f} mm outside "
                           f"[{p.limits.y_min_m * 1e3:g}, {p.limits.y_max_m * 1e3:g}] mm at t = {(kn - 1) * p.Ts_s:.4f} s")
        elif status == STATUS_NONFINITE:
            self.status = RunStatus.ABORTED
            self.reason = (f"diverged: non-finite command or measurement at sample {kn - 1} (t = {(kn - 1) * p.Ts_s:.4f} s): "
                           f"u = {self.u[kn - 1]:g} V, y = {self.y[kn - 1]:g} m; the command was not applied")
        elif kn >= p.n_samples:
            self.status = RunStatus.COMPLETE
        return k0, kn

    def batch(self, k0: int, k1: int, know_x1: bool = True) -> SampleBatch:
        x1 = self.x1[k0:k1].copy() if know_x1 else np.full(k1 - k0, np.nan)
        return SampleBatch(k0=k0, y_m=self.y[k0:k1].copy(), u_V=self.u[k0:k1].copy(), x1_m=x1)


class SimDriver:
    """The ``sim`` driver: runs plans in-process on the twin.

    Parameters
    ----------
    cfg : Config
        The twin's truth (``[sim]``, ``[sim.plant]``) and the rig's stroke.
    block_samples : int
        Samples stepped (and handed out) at a time.
    realtime : bool
        Pace the run at ``Ts``: samples ``k0 .. k1 - 1`` are not handed out before
        ``k1 * Ts`` after the run started, in blocks of at most :attr:`REALTIME_BLOCK_S`.
    """

    name = "sim"
    REALTIME_BLOCK_S = 0.05
    """Longest block of a paced run [s] (a viewer sees the run 20 times a second)."""

    def __init__(self, cfg: Config, block_samples: int = 20000, realtime: bool = False) -> None:
        self.twin = twin_from_config(cfg)
        self.block_samples = int(block_samples)
        self.realtime = bool(realtime)
        self._session: SimSession | None = None
        self._end: RunEnd | None = None
        self._stop = False

    def warm(self, plan: ExperimentPlan) -> None:
        """Load the compiled kernel (numba's on-disk cache, 0.4 s) by stepping a throwaway session one sample."""
        SimSession(plan, self.twin).step(1)

    def describe(self) -> dict:
        return {"driver": "sim", "realtime": self.realtime, "twin_plant": dict(vars(self.twin.plant)), "twin": {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.twin.sim).items() if k != "plant"}}

    def load(self, plan: ExperimentPlan) -> None:
        self._session = SimSession(plan, self.twin)
        self._end = None
        self._stop = False

    @property
    def end(self) -> RunEnd | None:
        return self._end

    def _block(self, Ts_s: float) -> int:
        """Samples per block: :attr:`block_samples`, and when paced at most :attr:`REALTIME_BLOCK_S` of them."""
        if not self.realtime:
            return self.block_samples
        return max(1, min(self.block_samples, round(self.REALTIME_BLOCK_S / Ts_s)))

    def run(self) -> Iterator[SampleBatch]:
        s = self._session
        if s is None:
            raise RuntimeError("load a plan first")
        Ts = s.plan.Ts_s
        block = self._block(Ts)
        t0 = time.monotonic()
        while not s.done:
            if self._stop:
                s.status, s.reason = RunStatus.ABORTED, "stopped by the host"
                break
            k0, k1 = s.step(block)
            if self.realtime:  # not before the last sample of the block is due
                wait_s = t0 + k1 * Ts - time.monotonic()
                if wait_s > 0:
                    time.sleep(wait_s)
            if k1 > k0:
                yield s.batch(k0, k1)
        self._end = RunEnd(status=s.status, reason=s.reason, n_samples=s.k)

    def stop(self, success: bool = False) -> None:
        """Ends the run after the current block (a simulation has no hardware to make safe)."""
        self._stop = True
