"""The design stage: both controllers from their ingredients, analysed beside the paper's."""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from .. import model
from ..config import CROSSOVER_FROM_HINF, Config
from ..errors import DesignError, DesignWarning, InputError
from ..names import CONTROLLERS, LABELS, check_controller
from ..paper import (
    PAPER_ANALYSIS,
    PRINTED_TAU_N_S,
    printed_c_fo,
    printed_c_inf,
    printed_g_yu,
)
from . import store
from .controller import Controller, from_error_feedback, from_two_dof
from .export import write_controller_files
from .spec import PlantsStability, SpecVerdict, check_spec
from .stability import loop_stability

if TYPE_CHECKING:
    from .analysis import ControllerAnalysis

__all__ = [
    "CONTROLLERS",
    "LABELS",
    "analyze_controller",
    "analyze_printed",
    "build_controller",
    "check_controller",
    "describe_loop",
    "design_stage",
    "design_verdict",
    "loop_check",
    "loop_prediction",
    "plant_summary",
    "warn_if_violating",
]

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
    from .fo import design_fo  # the designs need the control toolbox (and slycot): imported only to design
    from .hinf import design_hinf

    _nominal_delay(cfg)
    if name == "fo":
        fo_params = cfg.design.fo
        wc_inf = None
        if fo_params.kpil_gain is None and fo_params.crossover_rad_s == CROSSOVER_FROM_HINF:
            wc_inf = analyze_controller(cfg, build_controller(cfg, "hinf")).margins.crossover_rad_s
        fo = design_fo(cfg, hinf_crossover_rad_s=wc_inf)
        tuning = {"kpil_gain": fo.kpil_gain, "gain_rule": fo.gain_rule, "target_crossover_rad_s": fo.target_crossover_rad_s}
        return from_error_feedback("fo", "C_FO", fo.C, flatness_feedforward=True, tuning=tuning)
    hinf = design_hinf(cfg)
    return from_two_dof("hinf", "C_inf", hinf.K, tuning={"gamma": hinf.gamma})


def design_inputs(cfg: Config) -> dict[str, Any]:
    """What shapes a design: the plant and ``[design.fo]``, ``[design.hinf]`` (JSON-ready; computed once per configuration)."""
    return _memo(cfg, "_design_inputs", lambda: {k: v for k, v in cfg.to_dict().items() if k == "plant"}
                 | {"fo": cfg.to_dict()["design"]["fo"], "hinf": cfg.to_dict()["design"]["hinf"]})


def model_inputs(cfg: Config) -> dict[str, Any]:
    """What a loop check depends on besides the controller: the plant, the actuator and the stroke (:func:`model_plants`)."""
    return _memo(cfg, "_model_inputs", lambda: {"plant": cfg.to_dict()["plant"], "actuator": cfg.to_dict()["actuator"],
                                                 "x1_m": [cfg.rig.x1_min_m, cfg.rig.x1_max_m]})


def _memo(cfg: Config, name: str, make: Any) -> Any:
    """A value derived from the (frozen) configuration, kept on it."""
    value = cfg.__dict__.get(name)
    if value is None:
        value = make()
        object.__setattr__(cfg, name, value)
    return value


K = TypeVar("K")
V = TypeVar("V")


class _Memo(dict[K, V]):
    """What this process made or loaded, by key, holding at most ``size`` entries (the oldest goes first)."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def keep(self, key: K, value: V) -> V:
        """Hold ``value`` under ``key`` (making room first); returns it."""
        if key not in self and len(self) >= self.size:
            self.pop(next(iter(self)))
        self[key] = value
        return value


def _id(inputs: dict[str, Any]) -> str:
    """A short hash of ``inputs``, for this process's caches."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def build_controller(cfg: Config, name: str) -> Controller:
    """Design controller ``name`` (``"fo"`` or ``"hinf"``) from ``cfg``, or take it from the design store
    (:mod:`twomass.design.store`: made before, with the same plant, design parameters, code and libraries).

    Raises
    ------
    DesignError
        ``cannot design C_FO with these parameters: ...`` when the design fails
        numerically (overflow, singular matrices, non-finite results).
    """
    label = LABELS[check_controller(name)]
    inputs = {**design_inputs(cfg), "controller": name}
    key = _id(inputs)
    if key in _DESIGNS:
        return _DESIGNS[key]
    stored = store.load_json("controller", inputs)
    if stored is not None:
        ctrl = Controller.from_dict(stored)
    else:
        with _design_numerics(label):
            ctrl = _build(cfg, name)
            _check_finite(label, A=ctrl.A, B=ctrl.B, C=ctrl.C, D=ctrl.D, numerator=ctrl.C_y.numerator,
                          denominator=ctrl.C_y.denominator)
        store.save_json("controller", inputs, ctrl.to_dict())
    return _DESIGNS.keep(key, ctrl)


_DESIGN_CACHE_SIZE = 16
_DESIGNS: _Memo[str, Controller] = _Memo(_DESIGN_CACHE_SIZE)
"""Designs made (or loaded) in this process, by their inputs: a design is a pure function of them, and the
H-infinity synthesis alone takes about a second (a report, a campaign after its runs, identify's stages
would each redo it)."""


def analyze_controller(cfg: Config, ctrl: Controller) -> ControllerAnalysis:
    """Margins and ``||S_yd||`` of a designed controller on the model with ``tau = tau_n``."""
    from .analysis import analyze  # scipy.optimize: imported only where an analysis is computed

    G = model.g_yu(cfg.plant)
    tau = model.nominal_delay(cfg.plant)
    printed = ctrl.C_r if ctrl.name == "fo" else ctrl.C_y
    sign = 1.0 if ctrl.name == "fo" else -1.0
    return analyze(printed, sign, G, tau, order=ctrl.order)


def design_verdict(cfg: Config, ctrl: Controller, analysis: ControllerAnalysis | None = None) -> SpecVerdict:
    """The specification of ``[design]`` checked on ``ctrl`` with the model (:func:`~twomass.design.spec.check_spec`):
    the margins with ``tau_n``, and stability at every delay of ``[protocol] delay_factors`` on every plant of
    :func:`model_plants`."""
    d = cfg.design  # the specification is not in the digest (it judges a design, it shapes no run)
    inputs = {**model_inputs(cfg), "delay_factors": [float(f) for f in cfg.protocol.delay_factors],
              "min_phase_margin_deg": d.min_phase_margin_deg, "min_gain_margin": d.min_gain_margin,
              "controller": fingerprint(ctrl)}
    key = _id(inputs)
    if key in _VERDICTS:
        return _VERDICTS[key]
    stored = store.load_json("verdict", inputs)
    if stored is not None:
        verdict = SpecVerdict.from_record(stored)
    else:
        with _design_numerics(f"the specification of {ctrl.label}"):
            an = analysis or analyze_controller(cfg, ctrl)
            tau_n = model.nominal_delay(cfg.plant)
            stability = {float(f): loop_check(cfg, ctrl, f * tau_n) for f in cfg.protocol.delay_factors}
            verdict = check_spec(an.margins, stability, cfg.design.min_phase_margin_deg, cfg.design.min_gain_margin)
            for f in cfg.protocol.delay_factors:  # the plans at those delays record their loop: stored with the
                loop_prediction(cfg, ctrl, f * tau_n)  # verdict while the toolbox is loaded, not by a later run
        store.save_json("verdict", inputs, verdict.to_record())
    return _VERDICTS.keep(key, verdict)


_VERDICTS: _Memo[str, SpecVerdict] = _Memo(_DESIGN_CACHE_SIZE)
"""Verdicts made in this process, by configuration digest, protocol delays, specification and controller
(the delays and the specification are not in the digest)."""


def fingerprint(ctrl: Controller) -> str:
    """What identifies a designed controller: its name and state-space matrices, to the bit."""
    h = hashlib.sha256(ctrl.name.encode())
    for M in (ctrl.A, ctrl.B, ctrl.C, ctrl.D):
        h.update(np.ascontiguousarray(M, dtype=float).tobytes())
    return h.hexdigest()[:16]


def model_plants(cfg: Config) -> dict[str, Any]:
    """The plants a loop must be stable with, by name: the design model ``G_yu`` (the paper's), and the model
    with its actuator linearised (:func:`~twomass.model.linearized_plant`: the slope of ``u_ss`` and
    ``k_m k_u``) at both ends and the middle of the stroke, where a calibrated ``u_ss`` can make the
    same controller unstable."""
    plants = {"the design model": model.g_yu(cfg.plant)}
    for x1 in (cfg.rig.x1_min_m, cfg.rig.stroke_mid_m, cfg.rig.x1_max_m):
        plants[f"the actuator linearised at x1 = {x1 * 1e3:g} mm"] = model.transfer_function(model.linearized_plant(cfg, x1))
    return plants


def loop_check(cfg: Config, ctrl: Controller, tau_s: float) -> PlantsStability:
    """Closed-loop stability of ``ctrl`` with the exact delay ``tau_s`` [s] on every plant of :func:`model_plants`."""
    key = (_id(model_inputs(cfg)), fingerprint(ctrl), float(tau_s))
    if key not in _STABILITY:
        with _design_numerics(f"the loop of {ctrl.label}"):
            each = {name: loop_stability(ctrl.C_fb * G, tau_s) for name, G in model_plants(cfg).items()}
        return _STABILITY.keep(key, PlantsStability(each))
    return _STABILITY[key]


_STABILITY: _Memo[tuple[str, str, float], PlantsStability] = _Memo(4 * _DESIGN_CACHE_SIZE)
"""Stability checks made in this process, by (model, controller, delay): a plan's and the verdict's share them."""


def loop_prediction(cfg: Config, ctrl: Controller, tau_s: float) -> dict[str, Any]:
    """The closed loop of ``ctrl`` on the model with the exact delay ``tau_s`` [s], as a plan records it.

    Returns
    -------
    dict
        ``tau_s`` [s] it was predicted for, ``stable`` (on every plant of :func:`model_plants`),
        ``rhp_roots`` and ``unstable_on`` (the plant, empty if stable), and on the design model
        ``crossover_rad_s`` [rad/s], ``phase_margin_deg`` [deg] (the smallest over the gain crossovers)
        and ``gain_margin`` [-] (``inf`` when the phase never crosses -180°).
    """
    inputs = {**model_inputs(cfg), "controller": fingerprint(ctrl), "tau_s": float(tau_s)}
    key = _id(inputs)
    if key in _LOOPS:
        return dict(_LOOPS[key])
    out = store.load_json("loop", inputs)
    if out is None:
        from .margins import delay_margins

        stab = loop_check(cfg, ctrl, tau_s)
        with _design_numerics(f"the loop of {ctrl.label}"):
            m = delay_margins(ctrl.C_fb * model.g_yu(cfg.plant), tau_s)
        worst = stab.worst
        out = {"tau_s": float(tau_s), "stable": stab.stable, "rhp_roots": stab.each[worst].rhp_roots,
               "unstable_on": "" if stab.stable else worst, "crossover_rad_s": m.crossover_rad_s,
               "phase_margin_deg": m.min_phase_margin_deg, "gain_margin": m.gain_margin}
        store.save_json("loop", inputs, out)
    return dict(_LOOPS.keep(key, out))


_LOOPS: _Memo[str, dict[str, Any]] = _Memo(4 * _DESIGN_CACHE_SIZE)
"""Loop predictions made (or loaded) in this process, by model, controller and delay."""


def describe_loop(label: str, delay_factor: float, loop: dict[str, Any]) -> str:
    """``"C_FO at 1.1 tau_n: unstable (2 closed-loop roots in the right half plane), phase margin -20.3° at 3.801 rad/s"``."""
    n = int(loop.get("rhp_roots", 0))
    state = "stable" if loop.get("stable") else f"unstable ({n} closed-loop root{'' if n == 1 else 's'} in the right half plane"
    if not loop.get("stable"):
        on = loop.get("unstable_on", "")
        state += f" on {on})" if on and on != "the design model" else ")"
    return (f"{label} at {delay_factor:g} tau_n: {state}, phase margin {loop['phase_margin_deg']:.1f}° at "
            f"{loop['crossover_rad_s']:.3f} rad/s, gain margin {loop['gain_margin']:.2f}")


def warn_if_violating(ctrl: Controller, verdict: SpecVerdict) -> None:
    """One :class:`~twomass.errors.DesignWarning` if the design violates the specification of ``[design]``."""
    if not verdict.ok:
        # from here (stacklevel 1): Python's registry shows each text once, however often a design is checked
        warnings.warn(DesignWarning(f"{ctrl.label} violates the specification: " + "; ".join(verdict.violations)), stacklevel=1)


def analyze_printed(name: str) -> ControllerAnalysis:
    """The paper's printed controller on the printed plant with the printed ``tau_n``."""
    from .analysis import analyze

    if name == "fo":
        return analyze(printed_c_fo(), 1.0, printed_g_yu(), PRINTED_TAU_N_S)
    if name == "hinf":
        return analyze(printed_c_inf()[1], -1.0, printed_g_yu(), PRINTED_TAU_N_S)
    raise InputError(f"unknown controller '{name}'")


def plant_summary(cfg: Config) -> dict:
    """ω0, ζ0, τn, u_d and the poles and zeros of ``G_yu``."""
    from .analysis import _pairs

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
            analysis = analyze_controller(cfg, ctrl)
        an = analysis.to_dict()
        verdict = design_verdict(cfg, ctrl, analysis)
        warn_if_violating(ctrl, verdict)
        tau_n = model.nominal_delay(cfg.plant)
        for f in cfg.protocol.delay_factors:  # what every plan of the protocols records (and the design store keeps)
            loop_prediction(cfg, ctrl, f * tau_n)
        entry = {**an, **ctrl.tuning, "label": ctrl.label, "spec": verdict.to_dict(), "paper": PAPER_ANALYSIS[name],
                 "printed": analyze_printed(name).to_dict()}
        if out_dir is not None:
            with _design_numerics(f"{ctrl.label} at Ts = {cfg.rig.Ts_s:g} s"):
                disc = ctrl.discretize(cfg.rig.Ts_s)
                _check_finite(ctrl.label, A=disc.A, B=disc.B, C=disc.C, D=disc.D)
            jpath, mpath = write_controller_files(ctrl, disc, Path(out_dir), extra={"analysis": an, "spec": verdict.to_dict(),
                                                                                    "config_digest": cfg.digest()})
            entry["file"] = str(jpath)
            entry["mat_file"] = str(mpath)
        else:
            entry["file"] = None
        out["controllers"][name] = entry
    return out
