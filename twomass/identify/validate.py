"""``identify validate RUN_ID``: re-simulate an archived run on the model and compare.

The plan is rebuilt from the archive alone — the metadata ``"plan"`` (the
plan's scalar description: delay, pre-compensation, jitter, limits, initial
plant and controller state, ...), the recorded per-sample ``r``, ``u_ff`` and
``d``, and the ``controller.json`` attachment (a discrete controller, or a
design document whose ``"discrete"`` entry is one; none for open-loop runs) —
and run on the model-side twin (:func:`twomass.identify.common.model_twin`:
``[plant]``, ``[actuator]`` of the *current* configuration, no noise, no
friction).  So ``--config identified.toml`` shows how much the identified
parameters improve the model.

Fit measure per signal ``s`` (``y`` and ``u``): ``NRMSE = 100 ||s_meas -
s_sim|| / ||s_meas - mean(s_meas)||`` [%] over the recorded samples, and the
fit ``100 - NRMSE`` (MATLAB's ``compare``).  The command ``u`` contains the
jitter, identical in both, which counts in the normalisation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..archive import Archive, open_archive
from ..config import Config
from ..design.controller import Controller, DiscreteController
from ..errors import ArchiveError, InputError
from ..experiments.plan import ExperimentPlan
from ..outputs import ensure_out_dir
from .common import (
    identification_loop_plan,
    jitter_mean,
    model_twin,
    nrmse_pct,
    simulate,
)

__all__ = ["VALIDATION_PROTOCOL", "ValidationResult", "plan_from_run", "validate_run", "validation_plan"]

VALIDATION_PROTOCOL = "identify-validate"


def validation_plan(cfg: Config, ctrl: Controller, repetition: int = 1) -> ExperimentPlan:
    """A fresh closed-loop move that no fit has seen: ``[identify] validate_from_m -> validate_to_m``.

    It runs on the identification loop (:func:`~twomass.identify.common.identification_loop_plan`)
    with the controller designed for the calibrated model, crosses most of the
    stroke (so ``k_u(x1)`` varies along it) and holds for ``validate_record_s``.
    """
    idp = cfg.identify
    lo, hi = cfg.rig.x1_min_m, cfg.rig.x1_max_m
    for key, v in (("validate_from_m", idp.validate_from_m), ("validate_to_m", idp.validate_to_m)):
        if not lo < v < hi:
            raise InputError(f"identify.{key} = {v:g} m must lie strictly inside the stroke ({lo:g}, {hi:g}) m")
    a = idp.validate_from_m
    duration = idp.validate_transition_s + idp.validate_record_s
    return identification_loop_plan(cfg, ctrl, idp.validate_to_m, (a, 0.0, a, 0.0), duration, VALIDATION_PROTOCOL,
                                    repetition=repetition, seed=cfg.protocol.seed + repetition,
                                    transition_s=idp.validate_transition_s, start_s=0.0,
                                    info={"from_m": a, "to_m": idp.validate_to_m})


def _controller(att: dict[str, bytes], run_id: str) -> DiscreteController | None:
    blob = att.get("controller.json")
    if blob is None:
        return None
    try:
        doc = json.loads(blob)
        return DiscreteController.from_dict(doc.get("discrete", doc))
    except (ValueError, KeyError, TypeError) as exc:
        raise ArchiveError(f"run {run_id}: controller.json is not a discrete controller ({exc})") from None


def plan_from_run(archive: Archive, run_id: str) -> tuple[ExperimentPlan, dict[str, np.ndarray]]:
    """Rebuild the plan of an archived run and return it with the recorded samples.

    Returns
    -------
    plan : ExperimentPlan
        Arrays ``r_m, u_ff_V, d_V`` from the recorded samples (as long as the record).
    measured : dict
        ``t_s, r_m, y_m, u_V, x1_m`` as recorded.

    Raises
    ------
    ArchiveError
        Unknown run, or metadata without a plan description.
    """
    meta = archive.metadata(run_id)
    d = meta.get("plan")
    if not isinstance(d, dict):
        raise ArchiveError(f"run {run_id} has no plan description in its metadata")
    s = archive.samples(run_id).sort_values("k")
    if s.empty:
        raise ArchiveError(f"run {run_id} has no samples")
    ctrl = _controller(archive.attachments(run_id), run_id)
    try:
        plan = ExperimentPlan.from_description(d, s["r_m"].to_numpy(float), s["u_ff_V"].to_numpy(float),
                                               s["d_V"].to_numpy(float), ctrl)
    except (KeyError, TypeError, ValueError) as exc:
        raise ArchiveError(f"run {run_id}: incomplete plan description ({exc})") from None
    if ctrl is not None and plan.controller_x0.size != ctrl.order:
        raise ArchiveError(f"run {run_id}: controller state of size {plan.controller_x0.size} for a controller of order {ctrl.order}")
    measured = {c: s[c].to_numpy(float) for c in ("t_s", "r_m", "y_m", "u_V", "x1_m")}
    return plan, measured


@dataclass(frozen=True)
class ValidationResult:
    """Measured against re-simulated (see :meth:`to_dict`)."""

    run_id: str
    protocol: str
    controller: str
    n_samples: int
    nrmse_y_pct: float
    nrmse_u_pct: float
    rms_error_y_m: float
    rms_error_u_V: float
    sim_status: str
    model: dict[str, Any]
    figures: list[Path]

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "protocol": self.protocol,
            "controller": self.controller,
            "n_samples": self.n_samples,
            "nrmse_y_pct": self.nrmse_y_pct,
            "nrmse_u_pct": self.nrmse_u_pct,
            "fit_y_pct": 100 - self.nrmse_y_pct,
            "fit_u_pct": 100 - self.nrmse_u_pct,
            "rms_error_y_m": self.rms_error_y_m,
            "rms_error_u_V": self.rms_error_u_V,
            "sim_status": self.sim_status,
            "nrmse_definition": "100 ||measured - simulated|| / ||measured - mean(measured)||",
            "model": self.model,
            "figures": [str(p) for p in self.figures],
        }


def validate_run(cfg: Config, run_id: str, archive: Archive | str | Path | None = None,
                 plots: str | Path | None = None) -> ValidationResult:
    """Re-simulate run ``run_id`` on the model of ``cfg`` and report the fit of ``y`` and ``u``.

    Parameters
    ----------
    cfg : Config
        The model: ``[plant]``, ``[actuator] u_ss_coeffs, k_m``.
    run_id : str
        An archived run (any protocol; also partial ones: the recorded samples are compared).
    archive : Archive or path, optional
        Must exist.
    plots : path, optional
        Directory for the overlay figure ``validate_<run_id>`` (PNG and PDF).
    """
    if plots is not None:
        ensure_out_dir(plots, "--plots")
    arch = archive if isinstance(archive, Archive) else open_archive(archive, create=False)
    plan, meas = plan_from_run(arch, run_id)
    y_sim, u_sim, status = simulate(plan, model_twin(cfg))
    n = plan.n_samples
    ey = meas["y_m"] - y_sim
    eu = meas["u_V"] - u_sim
    figs: list[Path] = []
    if plots is not None:
        from ..report.figures import overlay

        figs = overlay(meas["t_s"], {**meas, "u_V": jitter_mean(meas["u_V"], plan)},
                       {"y_m": y_sim, "u_V": jitter_mean(u_sim, plan)}, Path(plots), f"validate_{run_id}",
                       f"{run_id}\n{plan.protocol} {plan.controller_name}: measured (M.) vs model (S.), "
                       f"NRMSE y {nrmse_pct(meas['y_m'], y_sim):.2f} %; u averaged over one jitter period")
    return ValidationResult(
        run_id=run_id, protocol=plan.protocol, controller=plan.controller_name, n_samples=n,
        nrmse_y_pct=nrmse_pct(meas["y_m"], y_sim), nrmse_u_pct=nrmse_pct(meas["u_V"], u_sim),
        rms_error_y_m=float(np.sqrt(np.nanmean(ey**2))), rms_error_u_V=float(np.sqrt(np.nanmean(eu**2))),
        sim_status=status,
        model={"u_ss_coeffs": list(cfg.actuator.u_ss_coeffs), "k_m": cfg.actuator.k_m, "plant": dict(vars(cfg.plant))},
        figures=figs)
