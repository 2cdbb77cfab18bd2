"""``identify all``: calibrate the model that design and the twin use (``ku -> eigen -> gain -> validate``).

Each stage runs on the model the previous ones calibrated (SPEC §6):

1. **ku** — the steady-state grid identifies ``u_ss(x1)``, hence ``k_u``
   (:mod:`.ku`); the holding loop does not depend on the rig being nominal.
2. **eigen** — with the load held by the identified ``u_ss``, the free
   oscillation calibrates ``k`` and ``eta`` (:mod:`.greybox`; ``m, M, zeta,
   Psi, R, g`` held: weighed, data sheet, barely visible).
3. **gain** — with the plant calibrated, the closed-loop step identifies ``k_m``
   itself (before, it would identify ``k_m Psi / (R eta)``) (:mod:`.gain`).
4. **validate** — a fresh closed-loop move across the stroke that no fit has
   seen, run with the controller redesigned for the calibrated model, is
   re-simulated on that model (:mod:`.validate`); an NRMSE of ``y`` above
   ``[identify] fit_max_nrmse_pct`` refuses the calibration.

Every experiment is archived as usual.  Only when every stage succeeded is one
identified-parameters file written (``[actuator] u_ss_coeffs, k_m`` and the
calibrated ``[plant]``): a refused stage leaves a previous file untouched.
With it, ``twomass --config FILE design`` designs for the calibrated plant and
``twomass --config FILE campaign`` on the twin is the calibrated prediction of
the rig (the twin is the model when ``[sim]`` says nothing else).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import model
from ..config import Config
from ..engine import RunContext
from ..outputs import ensure_out_dir, ensure_out_file
from .common import (
    IdentificationError,
    Record,
    controller_for,
    run_and_fetch,
    utc_stamp,
    with_model,
    write_identified,
)
from .eigen import EigenResult, identify_eigen
from .gain import GainResult, identify_gain
from .greybox import FITTED, HELD
from .ku import KuResult, identify_ku
from .validate import ValidationResult, validate_run, validation_plan

__all__ = ["STAGES", "CalibrationResult", "identify_all"]

STAGES = ("ku", "eigen", "gain", "validate")


@dataclass(frozen=True)
class CalibrationResult:
    """What ``identify all`` found (see :meth:`to_dict` for the JSON)."""

    cfg: Config
    ku: KuResult
    eigen: EigenResult
    gain: GainResult
    validation: ValidationResult
    driver: str
    out: Path | None
    figures: list[Path] = field(default_factory=list)

    @property
    def runs(self) -> list[str]:
        """Every archived run of this calibration, in the order they ran."""
        return [*self.ku.to_dict()["run_ids"], self.eigen.run_id, self.gain.run_id, self.validation.run_id]

    def to_dict(self) -> dict[str, Any]:
        p = self.cfg.plant
        pole = model.low_damped_pole(p)
        pf = self.eigen.plant_fit
        d: dict[str, Any] = {
            "u_ss_coeffs": list(self.cfg.actuator.u_ss_coeffs),
            "k_m": self.cfg.actuator.k_m,
            "plant": dict(vars(p)),
            "fitted": {"plant": list(FITTED), "actuator": ["u_ss_coeffs", "k_m"]},
            "held": {key: getattr(p, key) for key in HELD},
            "std": {"k": pf.k_std_N_m if pf else None, "eta": pf.eta_std_kg_s if pf else None,
                    "k_m": self.gain.fit.k_m_std, "u_ss_coeffs": list(self.ku.fit.std)},
            "omega0_rad_s": pole.imag,
            "zeta": -pole.real / abs(pole),
            "tau_n_s": model.nominal_delay(p),
            "k_m_open_loop": pf.k_m_open_loop if pf else None,
            "validate": {"run_id": self.validation.run_id, "nrmse_y_pct": self.validation.nrmse_y_pct,
                         "nrmse_u_pct": self.validation.nrmse_u_pct, "sim_status": self.validation.sim_status},
            "out": None if self.out is None else str(self.out),
            "runs": self.runs,
            "driver": self.driver,
            "stages": {"ku": self.ku.to_dict(), "eigen": self.eigen.to_dict(), "gain": self.gain.to_dict(),
                       "validate": self.validation.to_dict()},
            "figures": [str(f) for f in self.figures],
        }
        return d


def identify_all(cfg: Config, ctx: RunContext, *, out: str | Path | None = None, plots: str | Path | None = None,
                 controller: str = "fo", grid_mm: Sequence[float] | None = None,
                 on_run: Callable[[Record], None] | None = None,
                 on_stage: Callable[[str], None] | None = None) -> CalibrationResult:
    """Run ``ku -> eigen -> gain -> validate``, each on the model the previous stages calibrated.

    Parameters
    ----------
    cfg : Config
        The starting model (``[plant]`` Table 1 by default) and ``[identify]``;
        with driver ``sim`` the twin's truth is ``[sim]`` / ``[sim.plant]``.
    ctx : RunContext
        Where and how the runs go (:func:`twomass.identify.common.run_and_fetch`); with ``allow_unstable``
        closed loops the model of the stage predicts unstable may reach the rig.
    out : path, optional
        The identified-parameters TOML, written once at the end (other keys kept).
    plots : path, optional
        Directory for the figures of every stage.
    controller : str
        Controller with integral action for the closed-loop stages (``fo`` or ``hinf``).
    grid_mm : (start, stop, step), optional
        The ``ku`` grid [mm].
    on_run : callable, optional
        Progress: called with each run's record.
    on_stage : callable, optional
        Called with each stage's name as it starts.

    Raises
    ------
    InputError, DriverError
        Bad input (a loop the model predicts unstable, on the rig), an unreachable target.
    IdentificationError
        A stage cannot be trusted; nothing is written.
    """
    if plots is not None:
        ensure_out_dir(plots, "--plots")
    if out is not None:
        ensure_out_file(out, "--out")
        ctx.archive.check_output_path(out)
    arch, driver, target = ctx.archive, ctx.driver.name, ctx.driver.target

    def stage(name: str) -> None:
        if on_stage:
            on_stage(name)

    stage("ku")
    ku = identify_ku(cfg, ctx, grid_mm=grid_mm, plots=plots, controller=controller, on_run=on_run)
    cfg1 = with_model(cfg, u_ss_coeffs=ku.fit.coeffs)
    stage("eigen")
    eig = identify_eigen(cfg1, ctx, plots=plots, on_run=on_run)
    if eig.plant_fit is None:  # pragma: no cover - identify_eigen calibrates by default
        raise IdentificationError("identify eigen did not calibrate the plant")
    cfg2 = with_model(cfg1, plant={key: getattr(eig.plant_fit.plant, key) for key in FITTED})
    stage("gain")
    gain = identify_gain(cfg2, ctx, plots=plots, controller=controller, on_run=on_run)
    cfg3 = with_model(cfg2, k_m=gain.fit.k_m)
    stage("validate")
    ctrl = controller_for(cfg3, controller)
    (rec,) = run_and_fetch(cfg3, [validation_plan(cfg3, ctrl)], ctx, ctrls={controller: ctrl}, on_run=on_run)
    val = validate_run(cfg3, rec.run_id, arch, plots)
    limit = cfg.identify.fit_max_nrmse_pct
    if not val.nrmse_y_pct <= limit:
        raise IdentificationError(f"the calibrated model does not predict the validation run {rec.run_id} "
                                  f"(NRMSE of y {val.nrmse_y_pct:.3g} % > identify.fit_max_nrmse_pct = {limit:g} %)")
    written = None
    if out is not None:
        p, a = cfg3.plant, cfg3.actuator
        pf = eig.plant_fit
        notes = [
            f"{utc_stamp()} driver {driver}{'' if target is None else ' ' + target}, controller {controller}: "
            "ku -> eigen -> gain -> validate, each stage on the model the previous ones calibrated",
            f"fitted [actuator] u_ss_coeffs (ku, {len(ku.points)} steady states, residual RMS {ku.fit.residual_rms_V:.3g} V)",
            f"fitted [plant] k = {p.k:.6g} +- {pf.k_std_N_m:.2g} N/m, eta = {p.eta:.6g} +- {pf.eta_std_kg_s:.2g} kg/s "
            f"(eigen, output error, NRMSE {pf.nrmse_pct:.3g} %)",
            f"fitted [actuator] k_m = {a.k_m:.6g} +- {gain.fit.k_m_std:.2g} (gain, NRMSE {gain.fit.nrmse_y_pct:.3g} %; "
            f"open-loop cross-check {pf.k_m_open_loop:.6g})",
            "held [plant] (masses weighed, Psi and R from the data sheet, zeta barely visible): "
            + ", ".join(f"{key} = {getattr(p, key):g}" for key in HELD),
            f"calibrated model: omega0 = {model.omega0(p):.6g} rad/s, zeta = {model.zeta0(p):.5g}, "
            f"tau_n = {model.nominal_delay(p):.6g} s",
            f"validation run {val.run_id}: NRMSE y {val.nrmse_y_pct:.3g} %, u {val.nrmse_u_pct:.3g} %",
        ]
        updates = {"actuator": {"u_ss_coeffs": list(a.u_ss_coeffs), "k_m": a.k_m},
                   "plant": {key: getattr(p, key) for key in FITTED}}
        written = write_identified(out, updates, "all", notes)
    figs = [*ku.figures, *eig.figures, *gain.figures, *val.figures]
    return CalibrationResult(cfg=cfg3, ku=ku, eigen=eig, gain=gain, validation=val, driver=driver, out=written,
                             figures=figs)
