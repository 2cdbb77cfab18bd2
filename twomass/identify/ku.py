"""``identify ku``: the steady-state voltage ``u_ss(x1)`` and the input gain ``k_u(x1)`` (paper Sec. 2).

Experiment
----------
Each reference position ``r_i`` of the grid is targeted in closed loop, once
from ``x0 = [x1_min, 0, x1_min, 0]`` (``"low"``, the paper's ``x_{0,1} = 0``)
and once from ``x0 = [x1_max, 0, x1_max, 0]`` (``"high"``, the paper's
``x_{0,2} = [0.02, 0, 0.02, 0]``), by a controller with integral action
(``C_FO`` by default: its ``K_PIL`` has the integrator; ``C_inf`` has one as
well), feedback only.  The **holding loop** runs without the protocol's added
communication delay (``[identify] loop_delay_factor``, default 0: the paper
adds the delay to the plant model to emulate one): the rig is not yet known,
and without the delay C_FO keeps PM >= 63 deg and GM >= 5 on rigs with ``k``
in 170..260 N/m, ``eta`` in 110..280 kg/s and ``k_m`` 12 % off, where with
``tau_n`` it is down to PM 0.7 deg at ``eta = 110`` (docs/design.md).  The move
is the 7th-order transition polynomial of duration ``[identify]
ku_transition_s`` from the start of the record.  The pre-compensation and the
jitter of Sec. 4 are part of the command as in every run.  **One archived run
per grid point and side** (protocol ``identify-ku``; ``repetition`` numbers the
runs, ``info`` holds ``target_m`` and ``side``), each ``ku_transition_s +
settle_max_s`` long.

Steady state
------------
Detected on the recorded data by the criterion of :mod:`twomass.identify.steady`
(not after a fixed wait).  In steady state the spring is relaxed, so
``x1,ss = x3,ss = mean(y)``, and the *command* ``u`` that the target outputs
(the recorded ``u_V``, after pre-compensation and jitter) is the voltage that
holds the load: ``u_ss = mean(u)`` over the window.

Fit
---
Ordinary least squares of ``u_ss = c0 + c1 x1 + c2 x1^2`` through the points
of both sides (static friction makes the sides differ; the fit averages the
hysteresis, as in the paper), with the parameter covariance
``s^2 (X^T X)^-1``, ``s^2 = RSS / (n - 3)``, and 95 % confidence intervals
from Student's t with ``n - 3`` degrees of freedom.  Then
``k_u(x1) = (m + M) g R / (Psi u_ss(x1))`` and the mean of ``k_u^-1`` over the
stroke, the static pre-compensation of the controllers.

Honest fits only (:func:`check_fit_support`): the fit is refused, and nothing
is written, when fewer settled points than twice the number of coefficients
remain, when a confidence interval is not finite, or when the settled points
do not reach into the lowest and the highest ``ku_span_fraction`` of the stroke.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from .. import model
from ..archive import Archive
from ..config import Config
from ..design import check_controller
from ..design.controller import Controller
from ..engine import RunContext
from ..errors import InputError
from ..experiments.plan import ExperimentPlan
from ..outputs import ensure_out_dir, ensure_out_file
from ..parse import parse_float
from .common import (
    IdentificationError,
    Record,
    controller_for,
    identification_loop_plan,
    run_and_fetch,
    utc_stamp,
    write_identified,
)
from .steady import SettleCriterion, SteadyState, find_steady_state

__all__ = [
    "N_USS_COEFFS",
    "SIDES",
    "KuResult",
    "UssFit",
    "check_fit_support",
    "fit_uss",
    "grid_points",
    "identify_ku",
    "ku_plans",
    "parse_grid",
    "settle_criterion",
    "steady_point",
]

SIDES = ("low", "high")
N_USS_COEFFS = 3  # u_ss(x1) = c0 + c1 x1 + c2 x1^2


def parse_grid(text: str) -> tuple[float, float, float]:
    """``"START:STOP:STEP"`` in mm -> ``(start, stop, step)`` [mm]."""
    parts = str(text).split(":")
    if len(parts) != 3:
        raise InputError(f"--grid takes START:STOP:STEP in mm, got '{text}'")
    start, stop, step = (parse_float(p, "--grid (START:STOP:STEP in mm)") for p in parts)
    return start, stop, step


MAX_KU_POINTS = 200  # grid points of one ku identification (each is two closed-loop runs)


def grid_points(cfg: Config, grid_mm: Sequence[float] | None = None) -> np.ndarray:
    """The reference positions [m] of the grid ``start:stop:step`` [mm] (stop included).

    Raises
    ------
    InputError
        For a non-finite value, a step that is not > 0, ``stop < start``, fewer
        than 3 points (a quadratic needs 3) or a point not strictly inside the
        stroke (at an end stop the stop carries the load, not the actuator).
    """
    start, stop, step = (float(v) for v in (cfg.identify.ku_grid_mm if grid_mm is None else grid_mm))
    if not all(np.isfinite(v) for v in (start, stop, step)):
        raise InputError(f"ku grid must be finite numbers, got {start:g}:{stop:g}:{step:g} mm")
    if step <= 0:
        raise InputError(f"ku grid step must be > 0 mm, got {step:g}")
    if stop < start:
        raise InputError(f"ku grid stop {stop:g} mm is below its start {start:g} mm")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    if n > MAX_KU_POINTS:
        raise InputError(f"ku grid {start:g}:{stop:g}:{step:g} mm has {n} points (at most {MAX_KU_POINTS}: two runs each)")
    pts_mm = start + step * np.arange(n)
    lo, hi = cfg.rig.x1_min_m * 1e3, cfg.rig.x1_max_m * 1e3
    bad = pts_mm[(pts_mm <= lo) | (pts_mm >= hi)]
    if bad.size:
        raise InputError(f"ku grid point {bad[0]:g} mm is outside the stroke: points must lie strictly inside "
                         f"({lo:g}, {hi:g}) mm")
    if 2 * n < 2 * N_USS_COEFFS:  # each point is run from both sides
        raise InputError(f"ku grid {start:g}:{stop:g}:{step:g} mm has {n} point(s); the 2nd-order fit needs at least "
                         f"{N_USS_COEFFS} (each run from both ends: {2 * N_USS_COEFFS} steady states)")
    return pts_mm * 1e-3


def settle_criterion(cfg: Config) -> SettleCriterion:
    """The settling criterion of ``[identify]`` at the rig's jitter and sample time."""
    idp = cfg.identify
    return SettleCriterion(window_s=idp.settle_window_s, tolerance_m=idp.settle_tolerance_m,
                           tolerance_V=idp.settle_tolerance_V, jitter_freq_rad_s=cfg.rig.jitter_freq_rad_s,
                           Ts_s=cfg.rig.Ts_s)


def _side_x0(cfg: Config, side: str) -> tuple[float, float, float, float]:
    x = cfg.rig.x1_min_m if side == "low" else cfg.rig.x1_max_m
    return (x, 0.0, x, 0.0)


def ku_plans(cfg: Config, ctrl: Controller, points_m: Sequence[float] | np.ndarray) -> list[ExperimentPlan]:
    """One closed-loop plan per grid point and side (low side first), see the module docstring."""
    idp = cfg.identify
    T = idp.ku_transition_s
    disc = ctrl.discretize(cfg.rig.Ts_s)
    duration = T + idp.settle_max_s
    plans = []
    rep = 0
    for side in SIDES:
        x0 = _side_x0(cfg, side)
        for i, target in enumerate(points_m):
            rep += 1
            info = {"side": side, "grid_index": i, "arrival_s": T}
            plans.append(identification_loop_plan(cfg, ctrl, float(target), x0, duration, "identify-ku", repetition=rep,
                                                  seed=cfg.protocol.seed + rep, transition_s=T, start_s=0.0, disc=disc,
                                                  info=info))
    return plans


def steady_point(rec: Record, crit: SettleCriterion) -> SteadyState:
    """The steady state of one ``identify-ku`` run (windows start once the reference has arrived)."""
    return find_steady_state(rec.t_s, rec.r_m, rec.y_m, rec.u_V, crit, t_from_s=float(rec.plan.info["arrival_s"]),
                             x1_m=rec.x1_m)


@dataclass(frozen=True)
class UssFit:
    """Least-squares fit ``u_ss(x1) = c0 + c1 x1 + c2 x1^2``.

    Attributes
    ----------
    coeffs : tuple
        ``(c0, c1, c2)`` [V, V/m, V/m^2].
    std : tuple
        Standard errors of the coefficients (NaN with no degree of freedom left).
    ci95 : tuple of (low, high)
        95 % confidence intervals (Student's t, ``n - 3`` degrees of freedom).
    residuals_V : ndarray
        ``u_ss,i - u_ss(x1_i)`` [V].
    residual_rms_V : float
        RMS of the residuals [V].
    dof : int
        ``n - 3``.
    """

    coeffs: tuple[float, ...]
    std: tuple[float, ...]
    ci95: tuple[tuple[float, float], ...]
    residuals_V: np.ndarray
    residual_rms_V: float
    dof: int


def fit_uss(x1_m: Sequence[float] | np.ndarray, u_V: Sequence[float] | np.ndarray, scale_m: float = 0.02) -> UssFit:
    """Ordinary least squares of the 2nd-order polynomial through ``(x1_i, u_ss,i)``.

    Parameters
    ----------
    x1_m, u_V : sequence of float
        Steady-state positions [m] and voltages [V]; at least 3 distinct positions.
    scale_m : float
        Positions are scaled by this length for conditioning (the result is in SI).
    """
    x = np.asarray(x1_m, dtype=float)
    u = np.asarray(u_V, dtype=float)
    if np.unique(np.round(x / scale_m, 9)).size < 3:
        raise IdentificationError("the 2nd-order fit of u_ss needs steady states at 3 or more distinct positions")
    z = x / scale_m
    X = np.vander(z, 3, increasing=True)
    b, *_ = np.linalg.lstsq(X, u, rcond=None)
    res = u - X @ b
    dof = x.size - 3
    S = np.diag([1.0, 1.0 / scale_m, 1.0 / scale_m**2])
    coeffs = S @ b
    if dof > 0:
        s2 = float(res @ res) / dof
        cov = S @ (s2 * np.linalg.inv(X.T @ X)) @ S
        std = np.sqrt(np.diag(cov))
        tq = float(stats.t.ppf(0.975, dof))
    else:
        std = np.full(3, np.nan)
        tq = np.nan
    ci = tuple((float(c - tq * s), float(c + tq * s)) for c, s in zip(coeffs, std, strict=False))
    return UssFit(coeffs=tuple(float(c) for c in coeffs), std=tuple(float(s) for s in std), ci95=ci,
                  residuals_V=res, residual_rms_V=float(np.sqrt(np.mean(res**2))), dof=dof)


def check_fit_support(cfg: Config, x1_m: Sequence[float] | np.ndarray, fit: UssFit | None = None) -> None:
    """Refuse a ``u_ss`` fit that the settled points cannot carry (see the module docstring).

    Raises
    ------
    IdentificationError
        Fewer than ``2 * 3`` settled points, settled points that do not reach into
        the lowest and the highest ``[identify] ku_span_fraction`` of the stroke,
        or (given ``fit``) a non-finite confidence interval.
    """
    x = np.asarray(x1_m, dtype=float)
    need = 2 * N_USS_COEFFS
    if x.size < need:
        raise IdentificationError(f"only {x.size} grid run(s) settled; the {N_USS_COEFFS}-coefficient u_ss fit needs at "
                                  f"least {need} (raise identify.settle_max_s or widen identify.ku_grid_mm)")
    lo, hi = cfg.rig.x1_min_m, cfg.rig.x1_max_m
    reach = cfg.identify.ku_span_fraction * (hi - lo)
    if not (x.min() <= lo + reach and x.max() >= hi - reach):
        raise IdentificationError(
            f"the settled points span {x.min() * 1e3:.2f}..{x.max() * 1e3:.2f} mm; the u_ss fit needs points at or below "
            f"{(lo + reach) * 1e3:.2f} mm and at or above {(hi - reach) * 1e3:.2f} mm (identify.ku_span_fraction)")
    if fit is not None and not all(np.isfinite(v) for ci in fit.ci95 for v in ci):
        raise IdentificationError("the u_ss fit has a non-finite confidence interval (collinear or too few distinct points)")


@dataclass(frozen=True)
class KuResult:
    """What ``identify ku`` found (see :meth:`to_dict` for the JSON)."""

    fit: UssFit
    ku_inv_mean: float
    points: list[dict[str, Any]]
    unsettled: list[dict[str, Any]]
    grid_mm: tuple[float, ...]
    driver: str
    controller: str
    criterion: dict[str, Any]
    precompensation: dict[str, float]
    out: Path | None = None
    figures: list[Path] = field(default_factory=list)
    twin_u_ss_coeffs: tuple[float, ...] | None = None
    twin_max_rel_error: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {
            "u_ss_coeffs": list(self.fit.coeffs),
            "u_ss_std": list(self.fit.std),
            "u_ss_ci95": [list(c) for c in self.fit.ci95],
            "ku_inv_mean": self.ku_inv_mean,
            "residual_rms_V": self.fit.residual_rms_V,
            "dof": self.fit.dof,
            "points": self.points,
            "unsettled": self.unsettled,
            "grid_mm": list(self.grid_mm),
            "driver": self.driver,
            "controller": self.controller,
            "settling_criterion": self.criterion,
            "precompensation": self.precompensation,
            "run_ids": [p["run_id"] for p in self.points] + [p["run_id"] for p in self.unsettled],
            "out": None if self.out is None else str(self.out),
            "figures": [str(p) for p in self.figures],
        }
        if self.twin_u_ss_coeffs is not None:
            d["twin_u_ss_coeffs"] = list(self.twin_u_ss_coeffs)
            d["twin_max_rel_error"] = self.twin_max_rel_error
        return d


def _max_rel_error(coeffs: Sequence[float], truth: Sequence[float], lo: float, hi: float) -> float:
    x = np.linspace(lo, hi, 401)
    u_true = model.u_ss(truth, x)
    return float(np.max(np.abs(model.u_ss(coeffs, x) - u_true) / np.abs(u_true)))


RESULT_TABLE = "identify-ku"
"""Archive table with one row per identification (the report draws the u_ss figure from the newest)."""


def _store_result(archive: Archive, fit: UssFit, mu: float, points: list[dict], driver: str, controller: str) -> None:
    import json

    import pandas as pd

    stamp = utc_stamp()
    row = {"identification_id": f"{stamp}-{driver}-{controller}", "identified_utc": stamp, "driver": driver,
           "controller": controller, "u_ss_coeffs": json.dumps([float(c) for c in fit.coeffs]),
           "ku_inv_mean": float(mu), "residual_rms_V": float(fit.residual_rms_V),
           "points": json.dumps([{"x1_m": p["x1_m"], "u_ss_V": p["u_ss_V"], "from": p["from"], "run_id": p["run_id"]} for p in points])}
    archive.upsert_table(RESULT_TABLE, pd.DataFrame([row]), key="identification_id")


def identify_ku(cfg: Config, ctx: RunContext, *, grid_mm: Sequence[float] | None = None, out: str | Path | None = None,
                plots: str | Path | None = None, controller: str = "fo",
                on_run: Callable[[Record], None] | None = None) -> KuResult:
    """Run the ``k_u`` identification and fit ``u_ss(x1)``.

    Parameters
    ----------
    cfg : Config
        Parameters; ``[identify]`` gives the grid default and the settling criterion.
    ctx : RunContext
        Where and how the runs go (protocol ``identify-ku``; ``workers`` of them at once on the twin);
        with ``allow_unstable`` a holding loop the model predicts unstable may reach the rig.
    grid_mm : (start, stop, step), optional
        Reference grid [mm] (default ``[identify] ku_grid_mm``).
    out : path, optional
        Identified-parameters TOML to write (``[actuator] u_ss_coeffs``); not written if None.
    plots : path, optional
        Directory for the ``u_ss`` figure (PNG and PDF).
    controller : str
        ``"fo"`` or ``"hinf"`` (both have integral action).
    on_run : callable, optional
        Progress: called with each run's record.

    Raises
    ------
    InputError
        A bad grid or controller; a holding loop the model predicts unstable, on the rig.
    DriverError
        The driver is unreachable or a run did not complete.
    IdentificationError
        Fewer than 3 distinct positions settled, or a fit that is not a positive voltage over the stroke.
    """
    check_controller(controller)
    grid = tuple(float(v) for v in (cfg.identify.ku_grid_mm if grid_mm is None else grid_mm))
    pts = grid_points(cfg, grid)
    if plots is not None:
        ensure_out_dir(plots, "--plots")
    if out is not None:
        ensure_out_file(out, "--out")
    idp = cfg.identify
    window_s = settle_criterion(cfg).window_samples * cfg.rig.Ts_s  # whole jitter periods
    if idp.settle_max_s < window_s:
        raise InputError(f"identify.settle_max_s = {idp.settle_max_s:g} s must be at least the settling window "
                         f"({window_s:.4g} s: identify.settle_window_s rounded to whole jitter periods)")
    ctrl = controller_for(cfg, controller)
    plans = ku_plans(cfg, ctrl, pts)
    records = run_and_fetch(cfg, plans, ctx, ctrls={controller: ctrl}, on_run=on_run)
    driver, target = ctx.driver.name, ctx.driver.target
    crit = settle_criterion(cfg)
    points: list[dict[str, Any]] = []
    unsettled: list[dict[str, Any]] = []
    for rec in records:
        ss = steady_point(rec, crit)
        row = {
            "x1_m": ss.y_ss_m,
            "u_ss_V": ss.u_ss_V,
            "from": rec.plan.info["side"],
            "r_m": float(rec.plan.info["target_m"]),
            "t_settle_s": ss.t_settle_s,
            "y_spread_m": ss.y_spread_m,
            "error_max_m": ss.error_max_m,
            "u_drift_V": ss.u_drift_V,
            "x1_true_m": ss.x1_ss_m if np.isfinite(ss.x1_ss_m) else None,
            "run_id": rec.run_id,
        }
        (points if ss.settled else unsettled).append(row)
    if not points:
        raise IdentificationError(
            f"no grid point settled within identify.settle_max_s = {idp.settle_max_s:g} s (criterion: "
            f"{crit.window_samples * crit.Ts_s:.3f} s window, {idp.settle_tolerance_m:g} m, {idp.settle_tolerance_V:g} V)")
    x1 = np.array([p["x1_m"] for p in points])
    check_fit_support(cfg, x1)
    fit = fit_uss(x1, [p["u_ss_V"] for p in points], scale_m=cfg.rig.x1_max_m - cfg.rig.x1_min_m)
    check_fit_support(cfg, x1, fit)
    for p, r in zip(points, fit.residuals_V, strict=False):
        p["residual_V"] = float(r)
    lo, hi = cfg.rig.x1_min_m, cfg.rig.x1_max_m
    xs = np.linspace(lo, hi, 401)
    if np.min(model.u_ss(fit.coeffs, xs)) <= 0:
        raise IdentificationError(f"the fitted u_ss {list(fit.coeffs)} is not positive over the stroke")
    mu = model.mean_inverse_gain(cfg.plant, fit.coeffs, lo, hi)
    new_cfg = dataclasses.replace(cfg, actuator=dataclasses.replace(cfg.actuator, u_ss_coeffs=fit.coeffs))
    pre = model.precompensation(new_cfg)
    precomp = {"u_bias_V": pre.bias_V, "u_gain": pre.gain, "k_m": pre.k_m,
               "k_u_min": float(np.min(model.k_u(cfg.plant, fit.coeffs, xs))),
               "k_u_max": float(np.max(model.k_u(cfg.plant, fit.coeffs, xs)))}
    truth = tuple(cfg.sim.u_ss_coeffs) if driver == "sim" else None
    written = None
    if out is not None:
        ci = ", ".join(f"c{i} in [{a:.6g}, {b:.6g}]" for i, (a, b) in enumerate(fit.ci95))
        notes = [
            f"{utc_stamp()} driver {driver}{'' if target is None else ' ' + target}, controller {controller}, "
            f"grid {grid[0]:g}:{grid[1]:g}:{grid[2]:g} mm, {len(points)} steady states ({len(unsettled)} unsettled)",
            f"u_ss(x1) = c0 + c1 x1 + c2 x1^2 [V, x1 in m]; residual RMS {fit.residual_rms_V:.3g} V; 95 % CI: {ci}",
            f"mean(k_u^-1) over the stroke = {mu:.6g}",
        ]
        written = write_identified(out, {"actuator": {"u_ss_coeffs": list(fit.coeffs)}}, "ku", notes)
    _store_result(ctx.archive, fit, mu, points, driver, controller)
    figs: list[Path] = []
    if plots is not None:
        from ..report.figures import uss_fit

        figs = uss_fit(points, fit.coeffs, (lo, hi), Path(plots), true_coeffs=truth)
    return KuResult(fit=fit, ku_inv_mean=mu, points=points, unsettled=unsettled, grid_mm=grid, driver=driver,
                    controller=controller, criterion=crit.describe(), precompensation=precomp, out=written,
                    figures=figs, twin_u_ss_coeffs=truth,
                    twin_max_rel_error=None if truth is None else _max_rel_error(fit.coeffs, truth, lo, hi))
