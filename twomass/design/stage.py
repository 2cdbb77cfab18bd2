"""The design stage: both controllers from their ingredients, analysed beside the paper's."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from .. import model
from ..errors import InputError
from ..paper import PAPER_ANALYSIS, PRINTED_TAU_N_S, printed_c_fo, printed_c_inf, printed_g_yu
from ..params import Config
from .analysis import ControllerAnalysis, _pairs, analyze
from .controller import Controller, from_error_feedback, from_two_dof
from .export import write_controller_files
from .fo import design_fo
from .hinf import design_hinf

__all__ = ["CONTROLLERS", "build_controller", "analyze_controller", "analyze_printed", "plant_summary", "design_stage"]

CONTROLLERS = ("fo", "hinf")


def build_controller(cfg: Config, name: str) -> Controller:
    """Design controller ``name`` (``"fo"`` or ``"hinf"``) from ``cfg``."""
    if name == "fo":
        return from_error_feedback("fo", "C_FO", design_fo(cfg).C, flatness_feedforward=True)
    if name == "hinf":
        return from_two_dof("hinf", "C_inf", design_hinf(cfg).K)
    raise InputError(f"unknown controller '{name}' (choose from {', '.join(CONTROLLERS)})")


def analyze_controller(cfg: Config, ctrl: Controller) -> ControllerAnalysis:
    """Margins and ``||S_yd||`` of a designed controller on the model with ``tau = tau_n``."""
    G = model.g_yu(cfg.plant)
    tau = model.nominal_delay(cfg.plant)
    printed = ctrl.C_r if ctrl.name == "fo" else ctrl.C_y
    sign = 1.0 if ctrl.name == "fo" else -1.0
    return analyze(printed, sign, G, tau, order=ctrl.order)


def analyze_printed(name: str) -> ControllerAnalysis:
    """The paper's printed controller on the printed plant with the printed ``tau_n``."""
    if name == "fo":
        return analyze(printed_c_fo(), 1.0, printed_g_yu(), PRINTED_TAU_N_S)
    if name == "hinf":
        return analyze(printed_c_inf()[1], -1.0, printed_g_yu(), PRINTED_TAU_N_S)
    raise InputError(f"unknown controller '{name}'")


def plant_summary(cfg: Config) -> dict:
    """ω0, ζ0, τn, u_d and the poles and zeros of ``G_yu``."""
    G = model.g_yu(cfg.plant)
    return {
        "omega0_rad_s": model.omega0(cfg.plant),
        "zeta0": model.zeta0(cfg.plant),
        "tau_n_s": model.nominal_delay(cfg.plant),
        "u_d_V": model.gravity_feedforward(cfg.plant),
        "pade1_zero_rad_s": model.pade_nmp_zero(model.nominal_delay(cfg.plant), 1),
        "poles": _pairs(G.poles()),
        "zeros": _pairs(G.zeros()),
    }


def design_stage(cfg: Config, names: Iterable[str] = CONTROLLERS, out_dir: Path | None = None) -> dict:
    """Design, analyse and (optionally) save the controllers.

    Returns the ``twomass design --json`` document: the plant summary and, per
    controller, the designed values (top level), ``"paper"`` (as reported) and
    ``"printed"`` (the printed controller evaluated here).
    """
    names = list(names)
    for n in names:
        if n not in CONTROLLERS:
            raise InputError(f"unknown controller '{n}' (choose from {', '.join(CONTROLLERS)})")
    out: dict = {"plant": plant_summary(cfg), "controllers": {}}
    for name in names:
        ctrl = build_controller(cfg, name)
        an = analyze_controller(cfg, ctrl).to_dict()
        entry = {**an, "label": ctrl.label, "paper": PAPER_ANALYSIS[name], "printed": analyze_printed(name).to_dict()}
        if out_dir is not None:
            disc = ctrl.discretize(cfg.rig.Ts_s)
            jpath, mpath = write_controller_files(ctrl, disc, Path(out_dir), extra={"analysis": an, "config_digest": cfg.digest()})
            entry["file"] = str(jpath)
            entry["mat_file"] = str(mpath)
        else:
            entry["file"] = None
        out["controllers"][name] = entry
    return out
