"""The design stage: both controllers from their ingredients, analysed beside the paper's."""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .. import model
from ..config import Config
from ..errors import DesignError, InputError
from ..paper import (
    PAPER_ANALYSIS,
    PRINTED_TAU_N_S,
    printed_c_fo,
    printed_c_inf,
    printed_g_yu,
)
from .analysis import ControllerAnalysis, _pairs, analyze
from .controller import Controller, from_error_feedback, from_two_dof
from .export import write_controller_files
from .fo import design_fo
from .hinf import design_hinf

__all__ = ["CONTROLLERS", "analyze_controller", "analyze_printed", "build_controller", "check_controller", "design_stage", "plant_summary"]

CONTROLLERS = ("fo", "hinf")


def check_controller(name: str, also: tuple[str, ...] = ()) -> str:
    """``name`` if it names a controller (or one of ``also``, e.g. ``"all"``); the one check of controller names.

    Raises
    ------
    InputError
        ``unknown controller 'pid' (choose from fo, hinf)``.
    """
    if name not in CONTROLLERS + also:
        raise InputError(f"unknown controller '{name}' (choose from {', '.join(CONTROLLERS + also)})")
    return name
LABELS = {"fo": "C_FO", "hinf": "C_inf"}

# What numerical code raises when the parameters are valid one by one but the
# design cannot be computed with them (overflow, singular or non-finite matrices,
# a loop without gain crossover, ...).
_NUMERICAL_FAILURES = (ArithmeticError, np.linalg.LinAlgError, ValueError, DesignError)


@contextmanager
def _design_numerics(what: str) -> Iterator[None]:
    """Turn a numerical failure of the design of ``what`` into one :class:`DesignError`.

    numpy's RuntimeWarnings are held back while the design runs: dropped when it
    fails (the DesignError says what went wrong), re-issued when it succeeds.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        except _NUMERICAL_FAILURES as exc:
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            if not isinstance(exc, DesignError):
                reason = f"numerical failure ({type(exc).__name__}: {reason})"
            raise DesignError(f"cannot design {what} with these parameters: {reason}") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)


def _check_finite(what: str, **arrays: object) -> None:
    for key, a in arrays.items():
        if not np.all(np.isfinite(np.asarray(a, dtype=complex))):
            raise DesignError(f"non-finite {key} in {what}")


def _nominal_delay(cfg: Config) -> float:
    """``tau_n = 2 pi / omega0``, refused when the plant has no oscillating pole pair."""
    w0 = model.omega0(cfg.plant)
    if not (np.isfinite(w0) and w0 > 0):
        raise DesignError(f"the plant has no low-damped pole pair (omega0 = {w0:g} rad/s), so tau_n = 2 pi / omega0 is undefined")
    tau = 2.0 * np.pi / w0
    if not np.isfinite(tau):
        raise DesignError(f"tau_n = 2 pi / omega0 is not finite (omega0 = {w0:g} rad/s)")
    return float(tau)


def _build(cfg: Config, name: str) -> Controller:
    _nominal_delay(cfg)
    if name == "fo":
        return from_error_feedback("fo", "C_FO", design_fo(cfg).C, flatness_feedforward=True)
    return from_two_dof("hinf", "C_inf", design_hinf(cfg).K)


def build_controller(cfg: Config, name: str) -> Controller:
    """Design controller ``name`` (``"fo"`` or ``"hinf"``) from ``cfg``.

    Raises
    ------
    DesignError
        ``cannot design C_FO with these parameters: ...`` when the design fails
        numerically (overflow, singular matrices, non-finite results).
    """
    label = LABELS[check_controller(name)]
    key = (cfg.digest(), name)
    if key in _DESIGNS:
        return _DESIGNS[key]
    with _design_numerics(label):
        ctrl = _build(cfg, name)
        ss = ctrl.ss
        _check_finite(label, A=ss.A, B=ss.B, C=ss.C, D=ss.D, numerator=ctrl.C_y.num[0][0], denominator=ctrl.C_y.den[0][0])
    if len(_DESIGNS) >= _DESIGN_CACHE_SIZE:
        _DESIGNS.pop(next(iter(_DESIGNS)))
    _DESIGNS[key] = ctrl
    return ctrl


_DESIGN_CACHE_SIZE = 16
_DESIGNS: dict[tuple[str, str], Controller] = {}
"""Designs made in this process, by (configuration digest, name): a design is a pure function of the
configuration, and the H-infinity synthesis alone takes about a second (a report, a campaign after its
runs, identify's stages would each redo it)."""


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
    names = [check_controller(n) for n in names]
    ctrls = {name: build_controller(cfg, name) for name in names}  # first, so that a failure names the controller
    with _design_numerics("the plant summary"):
        _nominal_delay(cfg)
        out: dict = {"plant": plant_summary(cfg), "controllers": {}}
    for name in names:
        ctrl = ctrls[name]
        with _design_numerics(ctrl.label):
            an = analyze_controller(cfg, ctrl).to_dict()
        entry = {**an, "label": ctrl.label, "paper": PAPER_ANALYSIS[name], "printed": analyze_printed(name).to_dict()}
        if out_dir is not None:
            with _design_numerics(f"{ctrl.label} at Ts = {cfg.rig.Ts_s:g} s"):
                disc = ctrl.discretize(cfg.rig.Ts_s)
                _check_finite(ctrl.label, A=disc.A, B=disc.B, C=disc.C, D=disc.D)
            jpath, mpath = write_controller_files(ctrl, disc, Path(out_dir), extra={"analysis": an, "config_digest": cfg.digest()})
            entry["file"] = str(jpath)
            entry["mat_file"] = str(mpath)
        else:
            entry["file"] = None
        out["controllers"][name] = entry
    return out
