"""Grey-box calibration of the plant: ``k`` and ``eta`` from the free-oscillation record (SPEC §6).

With the masses weighed (``m``, ``M``) and ``Psi``, ``R`` from the data
sheet, the low-damped pole pair ``-sigma +- j w_d`` of the 4-state model
depends on ``k`` and ``eta`` almost separately (``w_d ~ sqrt(k)``,
``sigma ~ k / eta``; relative sensitivity matrix of condition number ~4.3), so
the free oscillation fixes both.  The spring's own damping ``zeta`` is barely
visible and is held, as are ``m, M, Psi, R, g``.

Output-error fit
----------------
The plan that was run (the open-loop doublet of :mod:`twomass.identify.eigen`)
is re-simulated on the **model-side twin**
(:func:`twomass.identify.common.model_twin`: the nonlinear kernel with the
model's ``u_ss(x1)``, jitter, end stops, no noise) for candidate parameters
``theta = (k, eta, k_m, du)`` and

    J(theta) = sum_k (y_meas[k] - y_sim[k; theta] - a0)^2     over the whole record,

is minimised by ``scipy.optimize.least_squares`` (``k, eta, k_m`` on a log
scale), with the offset ``a0`` of the position sensor solved in closed form.
``k_m`` (the actuator's incremental gain) and ``du`` (the error of the model's
holding voltage ``u_ss(x1_mid)``, which makes the free integrator drift) are
nuisance parameters of this experiment: ``k_m`` is reported as an open-loop
cross-check and identified by ``identify gain``.  The start comes from the
pole: the damped-oscillation fit of the window (:func:`fit_free_oscillation`)
gives ``-sigma + j w_d``, and :func:`plant_from_pole` solves the model's pole
formula for ``(k, eta)``.  Standard deviations from ``s^2 (J^T J)^-1``.

Refused (:class:`IdentificationError`) rather than written: a fit that does not
converge, a parameter at its bound, a non-finite covariance, a relative
standard deviation of ``k`` or ``eta`` above ``[identify] fit_max_rel_std`` or
an NRMSE above ``[identify] fit_max_nrmse_pct``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from .. import model
from ..config import Config, PlantParams
from ..experiments.plan import ExperimentPlan
from .common import IdentificationError, model_twin, nrmse_pct, simulate

__all__ = ["FITTED", "HELD", "PlantFit", "fit_plant", "plant_from_pole"]

FITTED = ("k", "eta")
"""``[plant]`` keys the free oscillation identifies."""
HELD = ("m", "M", "zeta", "Psi", "R", "g")
"""``[plant]`` keys held: weighed (m, M), data sheet (Psi, R), barely visible (zeta), g."""

BOUND_FACTOR = 5.0  # each of k, eta, k_m may move by at most this factor from its start (the search box)
MAX_NFEV = 80  # a good start converges in < 40 evaluations (each a simulation of the record plus its Jacobian)


def plant_from_pole(p: PlantParams, pole: complex) -> PlantParams:
    """The plant with ``k`` and ``eta`` changed so that its low-damped pole is ``pole`` (others held).

    Solves the model's pole formula (eigenvalues of ``A``) for ``(ln k, ln eta)``
    by least squares, starting from ``p``.

    Raises
    ------
    IdentificationError
        If no ``(k, eta)`` reproduces the pole to 1e-6 relative.
    """
    target = np.array([pole.real, abs(pole.imag)])

    def res(q: np.ndarray) -> np.ndarray:
        cand = dataclasses.replace(p, k=float(np.exp(q[0])), eta=float(np.exp(q[1])))
        z = model.low_damped_pole(cand)
        return (np.array([z.real, z.imag]) - target) / abs(pole)

    q0 = np.log([p.k, max(p.eta, 1e-6)])
    with np.errstate(all="ignore"):
        r = least_squares(res, q0, bounds=(q0 - np.log(100.0), q0 + np.log(100.0)), xtol=1e-14, ftol=1e-14)
    if not (r.success and np.max(np.abs(r.fun)) < 1e-6):
        raise IdentificationError(f"no spring constant and damper reproduce the measured pole {pole:.4g} with the "
                                  f"held masses (m = {p.m:g} kg, M = {p.M:g} kg)")
    return dataclasses.replace(p, k=float(np.exp(r.x[0])), eta=float(np.exp(r.x[1])))


@dataclass(frozen=True)
class PlantFit:
    """The calibrated plant from the output-error fit (see the module docstring).

    Attributes
    ----------
    plant : PlantParams
        ``[plant]`` with the fitted ``k`` [N/m] and ``eta`` [kg/s].
    k_std_N_m, eta_std_kg_s : float
        Standard deviations [N/m], [kg/s].
    k_m_open_loop, k_m_std : float
        The actuator's incremental gain factor seen by the open-loop record [-] (a cross-check).
    u_hold_error_V : float
        Fitted error of the model's holding voltage ``u_ss(x1_mid)`` [V] (positive: the model's is too high).
    y_offset_m : float
        Sensor offset solved in closed form [m].
    start : PlantParams
        Where the fit started (from the pole).
    nrmse_pct, residual_rms_m : float
        Fit quality over the record.
    y_sim_m : ndarray
        The simulated response at the estimate (plus the offset).
    nfev : int
        Simulations used.
    """

    plant: PlantParams
    k_std_N_m: float
    eta_std_kg_s: float
    k_m_open_loop: float
    k_m_std: float
    u_hold_error_V: float
    y_offset_m: float
    start: PlantParams
    nrmse_pct: float
    residual_rms_m: float
    y_sim_m: np.ndarray
    nfev: int

    def to_dict(self) -> dict[str, Any]:
        pole = model.low_damped_pole(self.plant)
        return {
            "k_N_m": self.plant.k,
            "k_std_N_m": self.k_std_N_m,
            "eta_kg_s": self.plant.eta,
            "eta_std_kg_s": self.eta_std_kg_s,
            "fitted": list(FITTED),
            "held": {key: getattr(self.plant, key) for key in HELD},
            "omega0_rad_s": pole.imag,
            "zeta": -pole.real / abs(pole),
            "k_m_open_loop": self.k_m_open_loop,
            "k_m_open_loop_std": self.k_m_std,
            "u_hold_error_V": self.u_hold_error_V,
            "y_offset_m": self.y_offset_m,
            "start_k_N_m": self.start.k,
            "start_eta_kg_s": self.start.eta,
            "nrmse_pct": self.nrmse_pct,
            "fit_pct": 100.0 - self.nrmse_pct,
            "residual_rms_m": self.residual_rms_m,
            "simulations": self.nfev,
        }


def fit_plant(cfg: Config, plan: ExperimentPlan, y_meas_m: np.ndarray, start: PlantParams | None = None) -> PlantFit:
    """Fit ``k`` and ``eta`` so that the model-side twin reproduces ``y_meas_m`` for ``plan``.

    Parameters
    ----------
    cfg : Config
        The model: ``[plant]`` (held keys), ``[actuator] u_ss_coeffs`` and ``k_m`` (start), ``[identify]`` thresholds.
    plan : ExperimentPlan
        The plan that was run.
    y_meas_m : ndarray
        Measured load position [m], one value per sample.
    start : PlantParams, optional
        Starting plant (default ``cfg.plant``); e.g. :func:`plant_from_pole` of the oscillation fit.

    Raises
    ------
    IdentificationError
        See the module docstring.
    """
    y = np.asarray(y_meas_m, dtype=float)
    if y.size != plan.n_samples or not np.all(np.isfinite(y)):
        raise IdentificationError(f"the record has {np.count_nonzero(~np.isfinite(y))} non-finite sample(s) or "
                                  f"{y.size} of {plan.n_samples} samples: the plant fit needs the whole record")
    p0 = cfg.plant if start is None else start
    c = tuple(float(v) for v in cfg.actuator.u_ss_coeffs)
    noise = max(float(np.std(np.diff(y))) / np.sqrt(2.0), 1e-9)  # residual scale: the sample-to-sample noise
    q0 = np.array([np.log(p0.k), np.log(max(p0.eta, 1e-6)), np.log(cfg.actuator.k_m), 0.0])
    du_max = 0.5 * float(plan.u_hold_V) if plan.u_hold_V > 0 else 1.0
    lo = np.array([q0[0] - np.log(BOUND_FACTOR), q0[1] - np.log(BOUND_FACTOR), q0[2] - np.log(BOUND_FACTOR), -du_max])
    hi = np.array([q0[0] + np.log(BOUND_FACTOR), q0[1] + np.log(BOUND_FACTOR), q0[2] + np.log(BOUND_FACTOR), du_max])

    def plant_of(q: np.ndarray) -> PlantParams:
        return dataclasses.replace(cfg.plant, k=float(np.exp(q[0])), eta=float(np.exp(q[1])))

    def sim(q: np.ndarray) -> np.ndarray:
        twin_cfg = dataclasses.replace(cfg, plant=plant_of(q))
        twin = model_twin(twin_cfg, k_m=float(np.exp(q[2])), u_ss_coeffs=(c[0] - q[3], c[1], c[2]))
        with np.errstate(all="ignore"):
            return simulate(plan, twin, y.size)[0]

    def residual(q: np.ndarray) -> np.ndarray:
        r = sim(q) - y
        ok = np.isfinite(r)
        if not ok.all():  # the candidate ran into an end stop / the watchdog: a large, smooth penalty
            return np.where(ok, r - np.mean(r[ok]) if ok.any() else 0.0, 1e3 * noise) / noise
        return (r - np.mean(r)) / noise

    res = least_squares(residual, q0, bounds=(lo, hi), x_scale=np.array([0.05, 0.05, 0.05, 0.01]),
                        diff_step=np.array([1e-5, 1e-5, 1e-5, 1e-4]), xtol=1e-10, ftol=1e-12, max_nfev=MAX_NFEV)
    q = res.x
    if res.status <= 0:
        raise IdentificationError(f"the plant fit did not converge ({res.message})")
    near = np.isclose(q, lo, rtol=0, atol=1e-6) | np.isclose(q, hi, rtol=0, atol=1e-6)
    if near.any():
        names = np.array(["k", "eta", "k_m", "holding voltage"])[near]
        raise IdentificationError(f"the plant fit ran into its bound for {', '.join(names)}: the record does not match "
                                  "the model (check the holding voltage, i.e. identify ku first)")
    ys = sim(q)
    off = float(np.mean(y - ys))
    r = y - ys - off
    dof = max(1, y.size - q.size - 1)
    s2 = float(r @ r) / dof
    J = res.jac * noise  # d r / d q in metres
    with np.errstate(all="ignore"):
        try:
            cov = s2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = np.full((q.size, q.size), np.nan)
    std_q = np.sqrt(np.diag(cov))
    fitted = plant_of(q)
    nrmse = nrmse_pct(y, ys + off)
    idp = cfg.identify
    if not np.all(np.isfinite(std_q)):
        raise IdentificationError("the plant fit has a non-finite covariance: the record does not determine k and eta")
    if max(std_q[0], std_q[1]) > idp.fit_max_rel_std:
        raise IdentificationError(f"k and eta are too uncertain (relative standard deviations {std_q[0]:.2%}, "
                                  f"{std_q[1]:.2%} > identify.fit_max_rel_std = {idp.fit_max_rel_std:.2%})")
    if not nrmse <= idp.fit_max_nrmse_pct:
        raise IdentificationError(f"the calibrated model does not reproduce the free oscillation (NRMSE {nrmse:.3g} % > "
                                  f"identify.fit_max_nrmse_pct = {idp.fit_max_nrmse_pct:g} %)")
    return PlantFit(plant=fitted, k_std_N_m=float(std_q[0] * fitted.k), eta_std_kg_s=float(std_q[1] * fitted.eta),
                    k_m_open_loop=float(np.exp(q[2])), k_m_std=float(std_q[2] * np.exp(q[2])),
                    u_hold_error_V=float(q[3]), y_offset_m=off, start=p0, nrmse_pct=nrmse,
                    residual_rms_m=float(np.sqrt(np.mean(r**2))), y_sim_m=ys + off, nfev=int(res.nfev))
