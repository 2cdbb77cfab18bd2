"""``identify gain``: the closed-loop input-gain factor ``k_m`` (paper Sec. 4, ``k_m = 1.3``).

Experiment (closed loop, protocol ``identify-gain``)
----------------------------------------------------
With the controller designed for the current model (``C_FO`` by default, with
its flatness feedforward; on the identification loop of
:func:`twomass.identify.common.identification_loop_plan`, i.e. without the
protocol's added delay unless ``[identify] loop_delay_factor`` says otherwise),
hold ``r = x1_mid - step/2`` for ``[identify] gain_hold_s``, then move by
``gain_step_m`` along the transition polynomial of ``gain_transition_s`` and
record ``gain_record_s``.  Pre-compensation and jitter are part of the command
as in every run.

Fit
---
The same plan is re-simulated on the **model-side twin**
(:func:`twomass.identify.common.model_twin`: ``[plant]``, ``[actuator]
u_ss_coeffs``, no noise, no friction) for a candidate ``k_m``, and

    J(k_m) = sum_k (y_meas[k] - y_sim[k; k_m])^2     over t >= gain_hold_s

is minimised: a log-spaced scan of ``[0.2, 5]`` finds the basin, a bounded
scalar minimisation (``scipy.optimize.minimize_scalar``, method ``bounded``)
refines it.  The standard deviation follows from the Gauss-Newton
approximation ``var = s^2 / sum (dy_sim/dk_m)^2``.

What ``k_m`` absorbs: everything that scales the loop's low-frequency gain.
At low frequency the plant is ``Psi / (R eta s)`` (the active mass is
dominated by its damper), so the closed-loop data identify ``k_m / eta``: a
twin whose ``eta`` differs from the model's yields ``k_m eta_model / eta_twin``,
which is exactly the adjustment the model needs.  A wrong ``u_ss`` (``k_u``)
would be absorbed too, so identify ``k_u`` first and pass it with ``--config``.
With the plant calibrated by ``identify eigen`` (``[plant] k, eta``), the
data identify ``k_m`` itself (SPEC §6); ``identify all`` runs them in that order.

Refused rather than written: a fit at its bounds, a relative standard deviation
above ``[identify] fit_max_rel_std`` or an NRMSE above ``fit_max_nrmse_pct``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from .. import model
from ..config import Config, PlantParams
from ..design import check_controller
from ..design.controller import Controller
from ..engine import RunContext
from ..errors import InputError
from ..experiments.plan import ExperimentPlan
from ..outputs import ensure_out_dir, ensure_out_file
from .common import (
    IdentificationError,
    Record,
    controller_for,
    identification_loop_plan,
    jitter_mean,
    model_twin,
    nrmse_pct,
    run_and_fetch,
    simulate,
    utc_stamp,
    write_identified,
)

__all__ = [
    "K_M_BOUNDS",
    "GainFit",
    "GainResult",
    "equivalent_k_m",
    "fit_km",
    "gain_plan",
    "identify_gain",
    "low_frequency_gain",
]

K_M_BOUNDS = (0.2, 5.0)


def low_frequency_gain(p: PlantParams) -> float:
    """``u_d lim_{s->0} s G_yu(s)`` [m/s]: the load speed per unit relative voltage ``v / u_ss - 1`` at ``k_m = 1``.

    The twin's incremental input is ``k_m u_d (v / u_ss(x1) - 1)``; at low
    frequency ``G_yu ~ (lim s G_yu) / s ~ Psi / (R eta s)``.
    """
    sm = model.state_matrices(p)
    s = 1e-7
    G = (sm.C @ np.linalg.solve(s * np.eye(4) - sm.A, sm.B)).item()
    return float(model.gravity_feedforward(p) * s * G)


def equivalent_k_m(cfg: Config) -> float:
    """The ``k_m`` the model needs to match the twin at low frequency: ``k_m,twin`` times the ratio of
    :func:`low_frequency_gain` (twin over model); equals ``k_m,twin`` when ``m, M, g, eta`` agree."""
    return float(cfg.sim.k_m * low_frequency_gain(cfg.sim_plant) / low_frequency_gain(cfg.plant))


def gain_plan(cfg: Config, ctrl: Controller, repetition: int = 1) -> ExperimentPlan:
    """The closed-loop step around mid-stroke (see the module docstring)."""
    idp = cfg.identify
    mid = cfg.rig.stroke_mid_m
    lo, hi = mid - 0.5 * idp.gain_step_m, mid + 0.5 * idp.gain_step_m
    if lo <= cfg.rig.x1_min_m or hi >= cfg.rig.x1_max_m:
        raise InputError(f"identify.gain_step_m = {idp.gain_step_m:g} m does not fit inside the stroke")
    duration = idp.gain_hold_s + idp.gain_transition_s + idp.gain_record_s
    info = {"step_m": idp.gain_step_m, "fit_start_s": idp.gain_hold_s}
    return identification_loop_plan(cfg, ctrl, hi, (lo, 0.0, lo, 0.0), duration, "identify-gain", repetition=repetition,
                                    seed=cfg.protocol.seed + repetition, transition_s=idp.gain_transition_s,
                                    start_s=idp.gain_hold_s, info=info)


@dataclass(frozen=True)
class GainFit:
    """Least-squares ``k_m`` and its quality.

    Attributes
    ----------
    k_m, k_m_std : float
        Estimate [-] and Gauss-Newton standard deviation.
    nrmse_y_pct : float
        ``100 ||y - y_sim|| / ||y - mean y||`` over the fit window at the estimate [%].
    residual_rms_m : float
    y_sim_m : ndarray
        The simulated response at the estimate (whole record).
    scan : list of (k_m, J)
        The coarse scan.
    """

    k_m: float
    k_m_std: float
    nrmse_y_pct: float
    residual_rms_m: float
    y_sim_m: np.ndarray
    scan: list[tuple[float, float]]


def fit_km(cfg: Config, plan: ExperimentPlan, y_meas_m: np.ndarray, fit_start_s: float = 0.0,
           bounds: tuple[float, float] = K_M_BOUNDS) -> GainFit:
    """Fit ``k_m`` so that the model-side twin reproduces the measured response of ``plan``.

    Parameters
    ----------
    cfg : Config
        Model side: ``[plant]``, ``[actuator] u_ss_coeffs``.
    plan : ExperimentPlan
        The plan that produced ``y_meas_m`` (its pre-compensation is kept as run).
    y_meas_m : ndarray
        Measured load position [m], one value per recorded sample.
    fit_start_s : float
        Samples before this time are not fitted [s].
    """
    y = np.asarray(y_meas_m, dtype=float)
    n = y.size
    k0 = int(round(fit_start_s / plan.Ts_s))
    sl = slice(k0, n)

    def sim(km: float) -> np.ndarray:
        return simulate(plan, model_twin(cfg, k_m=km), n)[0]

    def cost(km: float) -> float:
        r = y[sl] - sim(km)[sl]
        return float(r @ r) if np.all(np.isfinite(r)) else float("inf")

    grid = np.geomspace(bounds[0], bounds[1], 25)
    J = np.array([cost(k) for k in grid])
    if not np.isfinite(J).any():
        raise IdentificationError("no k_m in [{:g}, {:g}] keeps the simulated loop inside the limits".format(*bounds))
    i = int(np.nanargmin(np.where(np.isfinite(J), J, np.nan)))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-5})
    km = float(res.x)
    if km <= bounds[0] * 1.0001 or km >= bounds[1] * 0.9999:
        raise IdentificationError(f"the k_m fit ran into its bound ({km:.4g}); the response does not match the model")
    ys = sim(km)
    h = 1e-3 * km
    dy = (sim(km + h)[sl] - sim(km - h)[sl]) / (2 * h)
    r = y[sl] - ys[sl]
    s2 = float(r @ r) / max(1, r.size - 1)
    std = float(np.sqrt(s2 / float(dy @ dy))) if float(dy @ dy) > 0 else float("nan")
    nrmse = nrmse_pct(y[sl], ys[sl])
    idp = cfg.identify
    if not (np.isfinite(std) and std <= idp.fit_max_rel_std * km):
        raise IdentificationError(f"k_m = {km:.4g} is too uncertain (standard deviation {std:.3g} > "
                                  f"identify.fit_max_rel_std = {idp.fit_max_rel_std:.2%} of it)")
    if not nrmse <= idp.fit_max_nrmse_pct:
        raise IdentificationError(f"the model with k_m = {km:.4g} does not reproduce the step (NRMSE {nrmse:.3g} % > "
                                  f"identify.fit_max_nrmse_pct = {idp.fit_max_nrmse_pct:g} %)")
    return GainFit(k_m=km, k_m_std=std, nrmse_y_pct=nrmse, residual_rms_m=float(np.sqrt(np.mean(r**2))),
                   y_sim_m=ys, scan=[(float(k), float(j)) for k, j in zip(grid, J, strict=False)])


@dataclass(frozen=True)
class GainResult:
    """``identify gain`` (see :meth:`to_dict`)."""

    fit: GainFit
    model_k_m: float
    twin_k_m: float | None
    twin_k_m_equivalent: float | None
    run_id: str
    driver: str
    controller: str
    out: Path | None
    figures: list[Path]

    def to_dict(self) -> dict[str, Any]:
        d = {
            "k_m": self.fit.k_m,
            "k_m_std": self.fit.k_m_std,
            "nrmse_y_pct": self.fit.nrmse_y_pct,
            "fit_y_pct": 100 - self.fit.nrmse_y_pct,
            "residual_rms_m": self.fit.residual_rms_m,
            "model_k_m": self.model_k_m,
            "run_id": self.run_id,
            "driver": self.driver,
            "controller": self.controller,
            "out": None if self.out is None else str(self.out),
            "figures": [str(p) for p in self.figures],
        }
        if self.twin_k_m is not None:
            d["twin_k_m"] = self.twin_k_m
            d["twin_k_m_equivalent"] = self.twin_k_m_equivalent
        return d


def identify_gain(cfg: Config, ctx: RunContext, *, out: str | Path | None = None, plots: str | Path | None = None,
                  controller: str = "fo", on_run: Callable[[Record], None] | None = None) -> GainResult:
    """Run the closed-loop step and fit ``k_m``; optionally write ``[actuator] k_m`` to ``out``.

    ``ctx`` says where and how the run goes (with ``allow_unstable`` a loop the model predicts unstable may
    reach the rig).

    Raises
    ------
    InputError
        A loop the model predicts unstable, on the rig.
    DriverError
        The driver is unreachable or the run did not complete.
    IdentificationError
        The fit runs into its bounds.
    """
    check_controller(controller)
    if plots is not None:
        ensure_out_dir(plots, "--plots")
    if out is not None:
        ensure_out_file(out, "--out")
    ctrl = controller_for(cfg, controller)
    plan = gain_plan(cfg, ctrl)
    (rec,) = run_and_fetch(cfg, [plan], ctx, ctrls={controller: ctrl}, on_run=on_run)
    driver, target = ctx.driver.name, ctx.driver.target
    fit = fit_km(cfg, plan, rec.y_m, float(plan.info["fit_start_s"]))
    written = None
    if out is not None:
        notes = [f"{utc_stamp()} driver {driver}{'' if target is None else ' ' + target}, controller {controller}, "
                 f"step {cfg.identify.gain_step_m * 1e3:g} mm: k_m = {fit.k_m:.5g} +- {fit.k_m_std:.2g}, "
                 f"NRMSE(y) {fit.nrmse_y_pct:.3g} %, run {rec.run_id}"]
        written = write_identified(out, {"actuator": {"k_m": fit.k_m}}, "gain", notes)
    figs: list[Path] = []
    if plots is not None:
        from ..report.figures import overlay

        _, u_sim, _ = simulate(plan, model_twin(cfg, k_m=fit.k_m), rec.y_m.size)
        figs = overlay(rec.t_s, {"y_m": rec.y_m, "u_V": jitter_mean(rec.u_V, plan), "r_m": rec.r_m},
                       {"y_m": fit.y_sim_m, "u_V": jitter_mean(u_sim, plan)}, Path(plots), "gain_fit",
                       f"k_m fit: k_m = {fit.k_m:.4f} (model {cfg.actuator.k_m:g}); S. = model with this k_m\n"
                       "u = command averaged over one jitter period")
    on_sim = driver == "sim"
    return GainResult(fit=fit, model_k_m=cfg.actuator.k_m, twin_k_m=cfg.sim.k_m if on_sim else None,
                      twin_k_m_equivalent=equivalent_k_m(cfg) if on_sim else None,
                      run_id=rec.run_id, driver=driver, controller=controller, out=written, figures=figs)
