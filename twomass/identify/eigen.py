"""``identify eigen``: eigenfrequency and damping of the low-damped mode (paper Sec. 2).

Experiment (open loop, protocol ``identify-eigen``)
---------------------------------------------------
The load is held at mid-stroke by the model's steady-state voltage
``u_hold = u_ss(x1_mid)`` of ``[actuator]`` (so identify ``k_u`` first: a
wrong holding voltage lets the free integrator drift), for one model period
``2 pi / omega0``; then a **symmetric doublet**: ``+A`` for half a model period
``pi / omega0``, ``-A`` for the next half (net impulse zero, so the
excitation itself adds no drift; its spectrum ``4 A sin^2(w h / 2) / w``
peaks near ``omega0``), then ``u_hold`` again while the free oscillation is
recorded for ``[identify] eigen_record_s``.  The square-wave jitter of Sec. 4
is added by the target as in every run (against sticking).

Fit
---
From the end of the doublet plus five time constants of the fast real pole,
nonlinear least squares (``scipy.optimize.least_squares``) of::

    y(t') = a0 + a1 t' + a2 t'^2 + exp(-sigma t') (b cos(w_d t') + c sin(w_d t'))

(``t'`` from the start of the window; the polynomial takes up the integrator's
drift), started from the detrended signal's spectral peak and a variable
projection on ``(sigma, w_d)``.  Parameter standard deviations from
``s^2 (J^T J)^-1``.

What is reported, like with like: the model's ``omega0 = 16.346 rad/s`` is the
**imaginary part** of the low-damped pole pair ``-sigma +- j w_d``, so
``omega0_rad_s`` is the fitted ``w_d``; ``omega_n_rad_s = |p| = sqrt(w_d^2 +
sigma^2)`` is given beside it, and ``zeta = sigma / |p|`` is the damping ratio
(the model's ``zeta0 = 0.514 / 16.354``).  Fit quality: NRMSE of the window
(``100 ||y - y_fit|| / ||y - mean y||``).

Calibration
-----------
The pole is only the start: :func:`twomass.identify.greybox.fit_plant` fits
``k`` and ``eta`` (``m, M, zeta, Psi, R, g`` held) so that the model's response
to the plan reproduces the whole record (output error), and ``--out`` writes
them to ``[plant]`` of the identified-parameters file.  ``omega0`` and
``zeta`` of the calibrated model are reported beside the oscillation fit's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.polynomial import polynomial as P
from scipy.optimize import least_squares

from .. import model
from ..config import Config
from ..engine import RunContext
from ..experiments import open_loop_plan
from ..experiments.plan import ExperimentPlan
from ..outputs import ensure_out_dir, ensure_out_file
from .common import (
    IdentificationError,
    Record,
    jitter_mean,
    run_and_fetch,
    utc_stamp,
    write_identified,
)
from .greybox import FITTED, HELD, PlantFit, fit_plant, plant_from_pole

__all__ = ["EigenResult", "OscillationFit", "eigen_plan", "fit_free_oscillation", "identify_eigen"]


def eigen_plan(cfg: Config, repetition: int = 1) -> ExperimentPlan:
    """The open-loop doublet experiment (see the module docstring).

    ``info`` records ``fit_start_s`` (doublet end plus the fast pole's settling), ``u_hold_V`` and the doublet.
    """
    idp = cfg.identify
    Ts = cfg.rig.Ts_s
    w0 = model.omega0(cfg.plant)
    half = np.pi / w0
    hold = 2.0 * half
    x1 = cfg.rig.stroke_mid_m
    u_hold = float(model.u_ss(cfg.actuator.u_ss_coeffs, x1))
    A = idp.eigen_pulse_V
    if not (cfg.rig.u_min_V <= u_hold - A - cfg.rig.jitter_amplitude_V and u_hold + A + cfg.rig.jitter_amplitude_V <= cfg.rig.u_max_V):
        raise IdentificationError(f"the doublet {u_hold:.3f} V +- {A:g} V (+ jitter) leaves the input range")
    poles = np.linalg.eigvals(model.state_matrices(cfg.plant).A)
    real = poles[np.abs(poles.imag) < 1e-9 * np.max(np.abs(poles))]
    fast = float(np.max(np.abs(real))) if real.size else 0.0
    settle = 5.0 / fast if fast > 0 else 0.0
    t_end = hold + 2 * half
    n = int(round((t_end + settle + idp.eigen_record_s) / Ts))
    t = np.arange(n) * Ts
    u = np.full(n, u_hold)
    u[(t >= hold) & (t < hold + half)] += A
    u[(t >= hold + half) & (t < t_end)] -= A
    info = {"u_hold_V": u_hold, "doublet_V": A, "doublet_start_s": hold, "doublet_half_s": half,
            "fit_start_s": t_end + settle, "x1_hold_m": x1}
    plan = open_loop_plan(cfg, u, (x1, 0.0, x1, 0.0), "identify-eigen", eval_start_s=t_end + settle,
                          repetition=repetition, seed=cfg.protocol.seed + repetition, info=info)
    # the jitter is added by the target, as for every run (open_loop_plan leaves it off)
    return replace(plan, jitter_amplitude_V=cfg.rig.jitter_amplitude_V, jitter_freq_rad_s=cfg.rig.jitter_freq_rad_s)


@dataclass(frozen=True)
class OscillationFit:
    """A damped oscillation on a drift polynomial, fitted by least squares.

    Attributes
    ----------
    omega_d_rad_s, sigma_1_s : float
        Imaginary part ``w_d`` [rad/s] and decay rate ``sigma`` [1/s] of the pole ``-sigma + j w_d``.
    omega_d_std, sigma_std : float
        Their standard deviations.
    zeta, zeta_std : float
        Damping ratio ``sigma / sqrt(sigma^2 + w_d^2)`` [-] and its standard deviation.
    omega_n_rad_s : float
        ``|p|`` [rad/s].
    amplitude_m : float
        Initial oscillation amplitude ``sqrt(b^2 + c^2)`` [m].
    nrmse_pct : float
        ``100 ||y - y_fit|| / ||y - mean(y)||`` [%].
    residual_rms_m : float
    params : ndarray
        ``[a0, a1, a2, b, c, sigma, w_d]``.
    """

    omega_d_rad_s: float
    sigma_1_s: float
    omega_d_std: float
    sigma_std: float
    zeta: float
    zeta_std: float
    omega_n_rad_s: float
    amplitude_m: float
    nrmse_pct: float
    residual_rms_m: float
    params: np.ndarray


def _basis(t: np.ndarray, sigma: float, wd: float) -> np.ndarray:
    e = np.exp(-sigma * t)
    return np.column_stack([np.ones_like(t), t, t**2, e * np.cos(wd * t), e * np.sin(wd * t)])


def _model(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return _basis(t, p[5], p[6]) @ p[:5]


def fit_free_oscillation(t_s: np.ndarray, y_m: np.ndarray, omega_guess_rad_s: float | None = None) -> OscillationFit:
    """Fit ``a0 + a1 t + a2 t^2 + exp(-sigma t)(b cos w_d t + c sin w_d t)`` to a free oscillation.

    Parameters
    ----------
    t_s, y_m : ndarray
        The window (time from its start is used) [s], [m].
    omega_guess_rad_s : float, optional
        Where to look for the spectral peak (default: the largest peak above 1 rad/s).

    Raises
    ------
    IdentificationError
        If no decaying oscillation can be fitted.
    """
    t = np.asarray(t_s, dtype=float)
    t = t - t[0]
    y = np.asarray(y_m, dtype=float)
    if t.size < 50:
        raise IdentificationError("the free-oscillation record is too short to fit")
    dt = float(np.median(np.diff(t)))
    trend = P.polyfit(t, y, 2)
    res = y - P.polyval(t, trend)
    nfft = 1 << int(np.ceil(np.log2(8 * t.size)))
    w = 2 * np.pi * np.fft.rfftfreq(nfft, dt)
    S = np.abs(np.fft.rfft(res * np.hanning(res.size), nfft))
    band = w > 1.0
    if omega_guess_rad_s is not None:
        band &= (w > 0.5 * omega_guess_rad_s) & (w < 2.0 * omega_guess_rad_s)
    if not band.any():
        raise IdentificationError("no frequency band to look for the oscillation in")
    i = int(np.flatnonzero(band)[np.argmax(S[band])])
    w_init = float(w[i])

    def projected(q: np.ndarray) -> np.ndarray:  # variable projection: linear parameters solved exactly
        X = _basis(t, q[0], q[1])
        c, *_ = np.linalg.lstsq(X, y, rcond=None)
        return X @ c - y

    scale = max(np.std(res), 1e-12)
    best = None
    for s0 in (0.1, 0.5, 2.0):
        r = least_squares(projected, [s0, w_init], bounds=([-1.0, 0.2 * w_init], [50.0, 5.0 * w_init]), x_scale=[0.5, 1.0])
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None  # three starts ran
    sigma, wd = best.x
    X = _basis(t, sigma, wd)
    lin, *_ = np.linalg.lstsq(X, y, rcond=None)
    p0 = np.concatenate([lin, [sigma, wd]])
    xs = np.concatenate([np.abs(lin) + scale, [0.1, 0.1]])
    full = least_squares(lambda p: (_model(p, t) - y) / scale, p0, x_scale=xs, method="lm")
    p = full.x
    sigma, wd = float(p[5]), float(p[6])
    r = _model(p, t) - y
    dof = max(1, y.size - p.size)
    s2 = float(r @ r) / dof
    J = full.jac * scale
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p.size, p.size), np.nan)
    amp = float(np.hypot(p[3], p[4]))
    if not (wd > 0 and sigma > -1e-9 and amp > 3 * np.sqrt(s2)):
        raise IdentificationError(f"no decaying oscillation in the record (w_d = {wd:.4g} rad/s, sigma = {sigma:.4g} 1/s, "
                                  f"amplitude {amp:.3g} m against residual {np.sqrt(s2):.3g} m)")
    wn = float(np.hypot(sigma, wd))
    zeta = sigma / wn
    # d zeta / d sigma = w_d^2 / wn^3, d zeta / d w_d = -sigma w_d / wn^3
    g = np.array([wd**2, -sigma * wd]) / wn**3
    C2 = cov[5:, 5:]
    return OscillationFit(
        omega_d_rad_s=wd, sigma_1_s=sigma, omega_d_std=float(np.sqrt(cov[6, 6])), sigma_std=float(np.sqrt(cov[5, 5])),
        zeta=float(zeta), zeta_std=float(np.sqrt(g @ C2 @ g)), omega_n_rad_s=wn, amplitude_m=amp,
        nrmse_pct=float(100 * np.linalg.norm(r) / np.linalg.norm(y - y.mean())),
        residual_rms_m=float(np.sqrt(np.mean(r**2))), params=p)


@dataclass(frozen=True)
class EigenResult:
    """``identify eigen``: the fit beside the model's (and, on ``sim``, the twin's) low-damped pole."""

    fit: OscillationFit
    model_pole: complex
    twin_pole: complex | None
    run_id: str
    driver: str
    window_s: tuple[float, float]
    figures: list[Path]
    plant_fit: PlantFit | None = None
    twin_plant: dict[str, float] | None = None
    out: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        f = self.fit
        mp = self.model_pole
        d = {
            "omega0_rad_s": f.omega_d_rad_s,
            "omega0_std_rad_s": f.omega_d_std,
            "zeta": f.zeta,
            "zeta_std": f.zeta_std,
            "sigma_1_s": f.sigma_1_s,
            "sigma_std_1_s": f.sigma_std,
            "omega_n_rad_s": f.omega_n_rad_s,
            "omega0_definition": "imaginary part w_d of the low-damped pole pair -sigma +- j w_d (as the model's omega0)",
            "model_omega0_rad_s": mp.imag,
            "model_zeta": -mp.real / abs(mp),
            "model_sigma_1_s": -mp.real,
            "model_omega_n_rad_s": abs(mp),
            "omega0_vs_model_pct": 100 * (f.omega_d_rad_s / mp.imag - 1),
            "zeta_vs_model_pct": 100 * (f.zeta / (-mp.real / abs(mp)) - 1),
            "nrmse_pct": f.nrmse_pct,
            "fit_pct": 100 - f.nrmse_pct,
            "residual_rms_m": f.residual_rms_m,
            "amplitude_m": f.amplitude_m,
            "window_s": list(self.window_s),
            "run_id": self.run_id,
            "driver": self.driver,
            "figures": [str(p) for p in self.figures],
        }
        if self.twin_pole is not None:
            tp = self.twin_pole
            d.update({"twin_omega0_rad_s": tp.imag, "twin_zeta": -tp.real / abs(tp)})
        if self.plant_fit is not None:
            d["plant"] = self.plant_fit.to_dict()
        if self.twin_plant is not None:
            d["twin_plant"] = self.twin_plant
        d["out"] = None if self.out is None else str(self.out)
        return d


def _check_inside(cfg: Config, rec: Record, k0: int) -> None:
    y = rec.y_m
    x1 = rec.x1_m
    lo, hi = cfg.rig.x1_min_m, cfg.rig.x1_max_m
    hit = np.isfinite(x1[k0:]) & ((x1[k0:] <= lo) | (x1[k0:] >= hi))
    if hit.any() or np.any(y[k0:] <= lo) or np.any(y[k0:] >= hi):
        raise IdentificationError("the load drifted to an end stop during the free oscillation: the holding voltage "
                                  "u_ss(x1_mid) of [actuator] does not hold it (identify ku first and pass the result "
                                  "with --config)")


def identify_eigen(cfg: Config, ctx: RunContext, *, plots: str | Path | None = None, out: str | Path | None = None,
                   calibrate: bool = True, on_run: Callable[[Record], None] | None = None) -> EigenResult:
    """Run the open-loop doublet, fit the low-damped mode and calibrate ``k``, ``eta``.

    Parameters
    ----------
    cfg : Config
        ``[actuator] u_ss_coeffs`` gives the holding voltage; ``[identify]`` the doublet and the record.
    ctx : RunContext
        Where and how the run goes (:func:`twomass.identify.common.run_and_fetch`).
    plots : path, optional
        Directory for the measured-vs-fitted figure.
    out : path, optional
        Identified-parameters TOML: ``[plant] k, eta`` are written (other keys kept).
    calibrate : bool
        Run the grey-box fit of ``k`` and ``eta`` (:mod:`twomass.identify.greybox`).
    on_run : callable, optional
        Progress: called with the run's record.

    Raises
    ------
    IdentificationError
        If the load reaches an end stop, no decaying oscillation is found or the
        plant fit cannot be trusted (then nothing is written).
    """
    if plots is not None:
        ensure_out_dir(plots, "--plots")
    if out is not None:
        ensure_out_file(out, "--out")
    plan = eigen_plan(cfg)
    (rec,) = run_and_fetch(cfg, [plan], ctx, on_run=on_run)
    driver, target = ctx.driver.name, ctx.driver.target
    t0 = float(plan.info["fit_start_s"])
    k0 = int(np.searchsorted(rec.t_s, t0 - 0.5 * plan.Ts_s))
    _check_inside(cfg, rec, k0)
    t, y = rec.t_s[k0:], rec.y_m[k0:]
    fit = fit_free_oscillation(t, y, omega_guess_rad_s=model.omega0(cfg.plant))
    pf = None
    if calibrate or out is not None:
        start = plant_from_pole(cfg.plant, complex(-fit.sigma_1_s, fit.omega_d_rad_s))
        pf = fit_plant(cfg, plan, rec.y_m, start=start)
    written = None
    if out is not None and pf is not None:
        p = pf.plant
        notes = [f"{utc_stamp()} driver {driver}{'' if target is None else ' ' + target}, open-loop doublet, run {rec.run_id}: "
                 f"fitted [plant] k = {p.k:.6g} +- {pf.k_std_N_m:.2g} N/m, eta = {p.eta:.6g} +- {pf.eta_std_kg_s:.2g} kg/s "
                 f"(output error, NRMSE {pf.nrmse_pct:.3g} %)",
                 "held (weighed / data sheet / barely visible): " + ", ".join(f"{key} = {getattr(p, key):g}" for key in HELD)]
        written = write_identified(out, {"plant": {key: getattr(p, key) for key in FITTED}}, "eigen", notes)
    figs: list[Path] = []
    if plots is not None:
        from ..report.figures import overlay

        yfit = np.full(rec.y_m.size, np.nan)
        yfit[k0:] = _model(fit.params, t - t[0])
        u = jitter_mean(rec.u_V, plan)
        sim = pf.y_sim_m if pf is not None else yfit
        title = (f"Free oscillation: w_d = {fit.omega_d_rad_s:.4f} rad/s, zeta = {fit.zeta:.4f} "
                 f"(model {model.omega0(cfg.plant):.4f}, {model.zeta0(cfg.plant):.4f})\n")
        title += (f"S. = calibrated model, k = {pf.plant.k:.2f} N/m, eta = {pf.plant.eta:.2f} kg/s; " if pf is not None
                  else "S. = fitted oscillation; ") + "u = command averaged over one jitter period"
        figs = overlay(rec.t_s, {"y_m": rec.y_m, "u_V": u}, {"y_m": sim, "u_V": u}, Path(plots), "eigen_fit", title)
    on_sim = driver == "sim"
    twin = model.low_damped_pole(cfg.sim_plant) if on_sim else None
    twin_plant = {key: getattr(cfg.sim_plant, key) for key in FITTED} if on_sim else None
    return EigenResult(fit=fit, model_pole=model.low_damped_pole(cfg.plant), twin_pole=twin, run_id=rec.run_id,
                       driver=driver, window_s=(float(t[0]), float(t[-1])), figures=figs, plant_fit=pf,
                       twin_plant=twin_plant, out=written)
