"""The configuration's schema: every table of the TOML as a frozen dataclass, with its checks and units.

Each field carries its checks and a docstring with its unit (:func:`_f`); a
table's ``__post_init__`` holds the checks across its own fields, and
:class:`Config` those across tables that need no model.  The checks that need
the model (a delay against the run length) live in :mod:`.load`, so the model
depends on this module only.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from ..errors import ConfigError
from .toml import dumps_toml

__all__ = [
    "CROSSOVER_FROM_HINF",
    "MAX_REPETITIONS",
    "MAX_RUN_SAMPLES",
    "MAX_SEED",
    "TWIN_FROM_MODEL",
    "ActuatorParams",
    "Config",
    "DesignParams",
    "DisturbanceParams",
    "FODesignParams",
    "HinfDesignParams",
    "IdentifyParams",
    "LinkParams",
    "PlantParams",
    "ProtocolParams",
    "RigParams",
    "SimParams",
    "TrackingParams",
]

# Request limits: sanity bounds that keep one command from exhausting memory or
# running for days by a typo; they are not physics.
MAX_SEED = 2**63 - 1          # seeds are stored as int64 in the archive
MAX_REPETITIONS = 1000        # repetitions per (protocol, controller, delay)
MAX_RUN_SAMPLES = 20_000_000  # samples in one run: 4000 s at Ts = 2e-4 s (about 1 GB of signals)


# --------------------------------------------------------------------------
# constraints attached to fields


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _nonneg(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _at_least(n: int) -> Callable[[Any], str | None]:
    return lambda v: None if v >= n else f"must be >= {n}"


def _length(n: int) -> Callable[[Any], str | None]:
    return lambda v: None if len(v) == n else f"must have {n} entries"


def _all_positive(v: Iterable[float]) -> str | None:
    return None if all(x > 0 for x in v) else "entries must be > 0"


def _in_range(lo: float, hi: float) -> Callable[[Any], str | None]:
    return lambda v: None if lo <= v <= hi else f"must lie in {lo:g}..{hi:g}"


def _at_most(hi: float) -> Callable[[Any], str | None]:
    return lambda v: None if v <= hi else f"must be <= {hi:g}"


def _nonempty(v: Iterable[Any]) -> str | None:
    return None if len(tuple(v)) else "must not be empty"


# Sanity bounds of the design (numerics, not physics).
MAX_PADE_ORDER = 10      # Pade orders above ~10 are ill-conditioned and make hinfsyn take minutes
MAX_OUSTALOUP_N = 20     # 2N+1 = 41 pole/zero pairs is far beyond any useful accuracy
HINF_EXTRA_STATES = 6    # generalized plant: 4 plant states + W1 + W2 (+ the Pade states)
TS_RANGE_S = (1e-6, 1e-2)  # real-time sample time: 1 MHz .. 100 Hz (the loops cross over at ~1.5 rad/s)


def _f(*checks: Callable[[Any], str | None], doc: str = "", optional: bool = False,
       coerce: Callable[[Any, str], Any] | None = None) -> Any:
    """A dataclass field with validation checks and a docstring (units).

    ``optional``: the key may be absent (the field is then None, and :meth:`Config.to_dict` leaves it out).
    ``coerce``: ``coerce(value, key)`` converts (and checks) the TOML value instead of the type hint.
    """
    return field(metadata={"checks": checks, "doc": doc, "optional": optional, "coerce": coerce})


CROSSOVER_RANGE_RAD_S = (1e-3, 1e3)
"""Where a crossover can be: the band the margins are searched in (:func:`twomass.design.margins.default_grid`)."""
CROSSOVER_FROM_HINF = "hinf"
"""``[design.fo] crossover_rad_s`` naming the re-synthesised ``C_inf``'s crossover instead of a frequency."""


def _crossover(value: Any, where: str) -> float | str:
    """``[design.fo] crossover_rad_s``: a frequency > 0 [rad/s] or :data:`CROSSOVER_FROM_HINF`."""
    if value == CROSSOVER_FROM_HINF:
        return CROSSOVER_FROM_HINF
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"config: '{where}' must be a crossover frequency > 0 [rad/s] or \"{CROSSOVER_FROM_HINF}\", got {value!r}")
    return float(value)


@dataclass(frozen=True)
class PlantParams:
    """Table 1 of the paper (SI units)."""

    k: float = _f(_positive, doc="spring constant [N/m]")
    m: float = _f(_positive, doc="active mass [kg]")
    M: float = _f(_positive, doc="passive mass (load) [kg]")
    eta: float = _f(_nonneg, doc="viscous damping of the active mass [kg/s]")
    zeta: float = _f(_positive, doc="viscous damping of the connecting spring [kg/s]")
    Psi: float = _f(_positive, doc="actuator EMF constant [V s/m]")
    R: float = _f(_positive, doc="actuator resistance [V/A]")
    g: float = _f(_positive, doc="gravitational acceleration [m/s^2]")


@dataclass(frozen=True)
class RigParams:
    """The lab setup as the controllers see it."""

    Ts_s: float = _f(_in_range(*TS_RANGE_S), doc="sample time [s]")
    u_min_V: float = _f(doc="lower input limit [V]")
    u_max_V: float = _f(doc="upper input limit [V]")
    x1_min_m: float = _f(doc="lower end stop of the active mass [m]")
    x1_max_m: float = _f(doc="upper end stop of the active mass [m]")
    y_min_m: float = _f(doc="stroke watchdog, lower bound on y [m]")
    y_max_m: float = _f(doc="stroke watchdog, upper bound on y [m]")
    jitter_amplitude_V: float = _f(_nonneg, doc="square-wave jitter amplitude [V]")
    jitter_freq_rad_s: float = _f(_positive, doc="square-wave jitter frequency [rad/s]")
    safe_output_V: float = _f(doc="output applied when the target stops or loses the host [V]")

    def __post_init__(self) -> None:
        if not self.u_min_V < self.u_max_V:
            raise ConfigError("config: rig.u_min_V must be < rig.u_max_V")
        if not self.x1_min_m < self.x1_max_m:
            raise ConfigError("config: rig.x1_min_m must be < rig.x1_max_m")
        if not self.y_min_m < self.y_max_m:
            raise ConfigError("config: rig.y_min_m must be < rig.y_max_m")
        if not self.u_min_V <= self.safe_output_V <= self.u_max_V:
            raise ConfigError("config: rig.safe_output_V must lie in [u_min_V, u_max_V]")
        nyquist = math.pi / self.Ts_s
        if not self.jitter_freq_rad_s < nyquist:
            raise ConfigError(f"config: rig.jitter_freq_rad_s must be below the Nyquist frequency pi/rig.Ts_s = {nyquist:.4g} rad/s, "
                              f"got {self.jitter_freq_rad_s:g}")

    @property
    def stroke_mid_m(self) -> float:
        """Middle of the active mass' stroke [m]."""
        return 0.5 * (self.x1_min_m + self.x1_max_m)


@dataclass(frozen=True)
class ActuatorParams:
    """Model-side knowledge of the actuator (identified), used for pre-compensation."""

    u_ss_coeffs: tuple[float, ...] = _f(_length(3), doc="u_ss(x1) = c0 + c1 x1 + c2 x1^2 [V, V/m, V/m^2]")
    k_m: float = _f(_positive, doc="closed-loop input-gain adjustment [-]")


@dataclass(frozen=True)
class FODesignParams:
    """Ingredients of C_FO = K_PIL * F_pp * Q~^-1."""

    pade_order: int = _f(_in_range(1, MAX_PADE_ORDER), doc="Pade order of the delay whose NMP zero is compensated [-]")
    nu: float = _f(_positive, doc="order nu of the partial compensator [-]")
    oustaloup_low_rad_s: float = _f(_positive, doc="Oustaloup band, lower edge [rad/s]")
    oustaloup_high_rad_s: float = _f(_positive, doc="Oustaloup band, upper edge [rad/s]")
    oustaloup_N: int = _f(_in_range(1, MAX_OUSTALOUP_N), doc="Oustaloup order: 2N+1 zero/pole pairs [-]")
    fpp_gain: float = _f(_positive, doc="F_pp gain [s]")
    fpp_pole_rad_s: float = _f(_positive, doc="F_pp pole [rad/s]")
    crossover_rad_s: float | str | None = _f(optional=True, coerce=_crossover,
                                             doc="K_PIL's gain is solved for this open-loop crossover [rad/s]; \"hinf\": C_inf's")
    kpil_gain: float | None = _f(_positive, optional=True, doc="K_PIL gain as a literal, instead of the crossover rule [V/m]")
    kpil_zeros_rad_s: tuple[float, ...] = _f(_length(2), _all_positive, doc="K_PIL zeros z1, z2 [rad/s]")
    kpil_pole_rad_s: float = _f(_positive, doc="K_PIL lead pole [rad/s]")

    def __post_init__(self) -> None:
        if not self.oustaloup_low_rad_s < self.oustaloup_high_rad_s:
            raise ConfigError("config: design.fo.oustaloup_low_rad_s must be < oustaloup_high_rad_s")
        lo, hi = CROSSOVER_RANGE_RAD_S
        if isinstance(self.crossover_rad_s, float) and not lo < self.crossover_rad_s < hi:
            raise ConfigError(f"config: 'design.fo.crossover_rad_s' must lie in {lo:g}..{hi:g} rad/s (the design's analysis band), "
                              f"got {self.crossover_rad_s:g}")
        if (self.kpil_gain is None) == (self.crossover_rad_s is None):  # the loader resolves the defaults' rule
            raise ConfigError("config: set exactly one of design.fo.kpil_gain (a literal gain) and design.fo.crossover_rad_s "
                              "(the rule that solves for it)")


@dataclass(frozen=True)
class HinfDesignParams:
    """Weights and steps of the 2DOF H-infinity design."""

    pade_order: int = _f(_in_range(1, MAX_PADE_ORDER), doc="Pade order of the delay in P [-]")
    w1_gain: float = _f(_positive, doc="W1 gain [-]")
    w1_zero_rad_s: float = _f(_positive, doc="W1 zero [rad/s]")
    w1_pole_rad_s: float = _f(_positive, doc="W1 pole, the near-integrator -eps [rad/s]")
    w2_gain: float = _f(_positive, doc="W2 gain [-]")
    w2_zero_rad_s: float = _f(_positive, doc="W2 zero [rad/s]")
    w2_pole_rad_s: float = _f(_positive, doc="W2 pole [rad/s]")
    measurement_noise_weight: float = _f(_positive, doc="regularising noise on y in D21 [m]")
    reduced_order: int = _f(_at_least(1), doc="controller order after balanced truncation [-]")

    def __post_init__(self) -> None:
        full = self.pade_order + HINF_EXTRA_STATES
        if self.reduced_order > full:
            raise ConfigError(f"config: design.hinf.reduced_order must be <= design.hinf.pade_order + {HINF_EXTRA_STATES} = {full} "
                              f"(the order of the full controller), got {self.reduced_order}")


@dataclass(frozen=True)
class DesignParams:
    """The controllers' ingredients and the paper's specification (Sec. 3) every design is checked against."""

    fo: FODesignParams
    hinf: HinfDesignParams
    min_phase_margin_deg: float = _f(_in_range(0.0, 90.0), doc="smallest phase margin at every gain crossover, delay tau_n [deg]")
    min_gain_margin: float | None = _f(_at_least(1), optional=True, doc="smallest gain margin, delay tau_n [-] (absent: not checked)")


@dataclass(frozen=True)
class TrackingParams:
    r0_m: float = _f(doc="set point before the change [m]")
    r1_m: float = _f(doc="set point after the change [m]")
    transition_s: float = _f(_positive, doc="transition time T_t [s]")
    start_s: float = _f(_nonneg, doc="start of the change [s]")
    horizon_s: float = _f(_positive, doc="evaluation horizon [s]")


@dataclass(frozen=True)
class DisturbanceParams:
    amplitude_V: float = _f(_positive, doc="peak of the disturbance [V]")
    band_low_rad_s: float = _f(_positive, doc="lower band edge [rad/s]")
    band_high_rad_s: float = _f(_positive, doc="upper band edge [rad/s]")
    start_s: float = _f(_nonneg, doc="start of the injection [s]")
    horizon_s: float = _f(_positive, doc="evaluation horizon [s]")
    x0: tuple[float, ...] = _f(_length(4), doc="initial state [m, m/s, m, m/s]")

    def __post_init__(self) -> None:
        if not self.band_low_rad_s < self.band_high_rad_s:
            raise ConfigError("config: protocol.disturbance.band_low_rad_s must be < band_high_rad_s")


@dataclass(frozen=True)
class ProtocolParams:
    delay_factors: tuple[float, ...] = _f(_nonempty, _all_positive, doc="tau / tau_n [-]")
    repetitions: int = _f(_in_range(1, MAX_REPETITIONS), doc="repetitions per delay [-]")
    seed: int = _f(_in_range(0, MAX_SEED), doc="base seed [-]")
    tracking: TrackingParams = _f(doc="the set-point change (paper Sec. 5.1)")  # noqa: RUF009  # _f is field(metadata=...), no default
    disturbance: DisturbanceParams = _f(doc="the input disturbance (paper Sec. 5.2)")  # noqa: RUF009

    def __post_init__(self) -> None:
        if self.seed + self.repetitions > MAX_SEED:  # repetition i uses seed + i
            raise ConfigError(f"config: protocol.seed must be <= {MAX_SEED} - protocol.repetitions = {MAX_SEED - self.repetitions}, "
                              f"got {self.seed}")


TWIN_FROM_MODEL = {"u_ss_coeffs": "actuator", "k_m": "actuator"}
"""Keys of ``[sim]`` that default to the model: not given, the twin's actuator is ``[actuator]``'s."""


@dataclass(frozen=True)
class SimParams:
    """The twin's truth: what the simulated rig really is.

    Given nothing but the defaults, the twin *is* the model: ``[sim.plant]``
    is empty (the twin's mechanics are ``[plant]``) and ``u_ss_coeffs``,
    ``k_m`` default to ``[actuator]``'s (:data:`TWIN_FROM_MODEL`).  So a
    calibrated ``--config`` (``[plant]``, ``[actuator]``) makes the twin the
    calibrated prediction of the rig.
    """

    u_ss_coeffs: tuple[float, ...] = _f(_length(3), doc="true u_ss polynomial [V, V/m, V/m^2] (default: [actuator])")
    k_m: float = _f(_positive, doc="incremental/secant actuator gain ratio [-] (default: [actuator])")
    sensor_noise_std_m: float = _f(_nonneg, doc="white noise on y [m]")
    static_friction_N: float = _f(_nonneg, doc="stiction on the active mass [N]")
    coulomb_friction_N: float = _f(_nonneg, doc="sliding friction on the active mass [N]")
    stick_velocity_m_s: float = _f(_positive, doc="sticking speed threshold [m/s]")
    plant: Mapping[str, float] = field(default_factory=dict, metadata={"partial": PlantParams})


@dataclass(frozen=True)
class IdentifyParams:
    """Identification experiments (``twomass identify``, paper Sec. 2 and 4)."""

    ku_grid_mm: tuple[float, ...] = _f(_length(3), doc="start, stop, step [mm]")
    ku_transition_s: float = _f(_positive, doc="duration of the move to each grid point [s]")
    settle_window_s: float = _f(_positive, doc="steady-state window, rounded to whole jitter periods [s]")
    settle_tolerance_m: float = _f(_positive, doc="steady-state tolerance on |r - y| and on the spread of y [m]")
    settle_tolerance_V: float = _f(_positive, doc="steady-state tolerance on the drift of the mean command [V]")
    settle_max_s: float = _f(_positive, doc="time allowed to settle per grid point after the move [s]")
    eigen_pulse_V: float = _f(_positive, doc="doublet amplitude [V]")
    eigen_record_s: float = _f(_positive, doc="free oscillation recorded [s]")
    gain_step_m: float = _f(_positive, doc="closed-loop step for k_m [m]")
    gain_transition_s: float = _f(_positive, doc="duration of the k_m step (transition polynomial) [s]")
    gain_hold_s: float = _f(_nonneg, doc="hold before the k_m step [s]")
    gain_record_s: float = _f(_positive, doc="response recorded after the k_m step [s]")
    fit_max_rel_std: float = _f(_in_range(1e-6, 1.0), doc="refuse a fitted k, eta or k_m less certain than this (relative std) [-]")
    fit_max_nrmse_pct: float = _f(_in_range(1e-6, 100.0), doc="refuse a calibration whose model misses the record by more (NRMSE) [%]")
    loop_delay_factor: float = _f(_in_range(0.0, 2.0), doc="added delay tau / tau_n of the closed-loop identification runs [-]")
    ku_span_fraction: float = _f(_in_range(0.0, 0.5), doc="settled points must reach this fraction of the stroke from each end [-]")
    validate_from_m: float = _f(doc="start of the validation move [m]")
    validate_to_m: float = _f(doc="end of the validation move [m]")
    validate_transition_s: float = _f(_positive, doc="duration of the validation move [s]")
    validate_record_s: float = _f(_positive, doc="recorded after the validation move [s]")


@dataclass(frozen=True)
class LinkParams:
    connect_timeout_s: float = _f(_positive, doc="TCP connect timeout [s]")
    reply_timeout_s: float = _f(_positive, doc="any single wait for the target [s]")
    heartbeat_s: float = _f(_positive, doc="host heartbeat period [s]")
    silence_timeout_s: float = _f(_positive, doc="target's host-silence timeout [s]")


@dataclass(frozen=True)
class Config:
    """Everything the pipeline needs, validated."""

    plant: PlantParams
    rig: RigParams
    actuator: ActuatorParams
    design: DesignParams
    protocol: ProtocolParams
    sim: SimParams
    identify: IdentifyParams
    link: LinkParams
    sources: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        _check_protocol_against_rig(self)
        _check_plausible(self)

    @property
    def sim_plant(self) -> PlantParams:
        """Table 1 as the twin really is: ``[plant]`` with ``[sim.plant]`` on top."""
        return dataclasses.replace(self.plant, **dict(self.sim.plant))

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (lists for tuples), as the TOML would hold it."""
        d = _asdict(self)
        d.pop("sources", None)
        return d

    def digest(self) -> str:
        """Short sha256 of every parameter that shapes a run (identifies a configuration).

        Left out: what only selects or names runs (the delay factors, the number
        of repetitions and the base seed, which the plan key holds), what only
        judges a design (``[design]``'s specification), and the settings of
        identification and of the host-target link.
        """
        memo = self.__dict__.get("_digest")  # frozen: computed once per configuration (a plan asks for it often)
        if memo is not None:
            return memo
        d = self.to_dict()
        proto = {k: v for k, v in d["protocol"].items() if k not in ("delay_factors", "repetitions", "seed")}
        design = {k: v for k, v in d["design"].items() if k in ("fo", "hinf")}
        shaping = {k: d[k] for k in ("plant", "rig", "actuator", "sim")} | {"design": design, "protocol": proto}
        blob = json.dumps(shaping, sort_keys=True, separators=(",", ":"))
        digest = hashlib.sha256(blob.encode()).hexdigest()[:16]
        object.__setattr__(self, "_digest", digest)
        return digest

    def to_toml(self) -> str:
        """The full configuration as TOML text (round-trips through :func:`load_config`; computed once)."""
        memo = self.__dict__.get("_toml")
        if memo is None:
            memo = dumps_toml(self.to_dict())
            object.__setattr__(self, "_toml", memo)
        return memo


@functools.cache
def optional_keys() -> frozenset[str]:
    """Dotted keys (``design.fo.kpil_gain``) of the optional fields: a TOML may give them, the defaults need not."""

    def walk(cls: type, path: str) -> Iterable[str]:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.metadata.get("optional"):
                yield path + f.name
            elif isinstance(hints.get(f.name), type) and dataclasses.is_dataclass(hints[f.name]):
                yield from walk(hints[f.name], path + f.name + ".")

    return frozenset(walk(Config, ""))


def _check_protocol_against_rig(cfg: Config) -> None:
    """Cross-table checks: run lengths vs ``rig.Ts_s``, references vs the stroke."""
    rig, proto = cfg.rig, cfg.protocol
    for name, (start, horizon) in run_lengths_s(proto).items():
        n = round((start + horizon) / rig.Ts_s)
        if not 1 <= n <= MAX_RUN_SAMPLES:
            raise ConfigError(f"config: (protocol.{name}.start_s + protocol.{name}.horizon_s) / rig.Ts_s must be in "
                              f"1..{MAX_RUN_SAMPLES} samples, got {start + horizon:g} s / {rig.Ts_s:g} s = {n}")
    tr = proto.tracking
    if not tr.transition_s <= tr.horizon_s:
        raise ConfigError(f"config: 'protocol.tracking.transition_s' = {tr.transition_s:g} s must be <= protocol.tracking.horizon_s "
                          f"= {tr.horizon_s:g} s: the move must end inside the evaluated run")
    dist, nyquist = proto.disturbance, math.pi / rig.Ts_s
    if not dist.band_high_rad_s < nyquist:
        raise ConfigError(f"config: 'protocol.disturbance.band_high_rad_s' = {dist.band_high_rad_s:g} rad/s must be below the "
                          f"Nyquist frequency pi/rig.Ts_s = {nyquist:.4g} rad/s")
    if not dist.amplitude_V <= rig.u_max_V - rig.u_min_V:
        raise ConfigError(f"config: 'protocol.disturbance.amplitude_V' = {dist.amplitude_V:g} V must be <= the input range "
                          f"rig.u_max_V - rig.u_min_V = {rig.u_max_V - rig.u_min_V:g} V")
    lo, hi = rig.y_min_m, rig.y_max_m
    refs = {
        "protocol.tracking.r0_m": proto.tracking.r0_m,
        "protocol.tracking.r1_m": proto.tracking.r1_m,
        "protocol.disturbance.x0[2]": proto.disturbance.x0[2],
    }
    for key, v in refs.items():
        if not lo <= v <= hi:
            raise ConfigError(f"config: '{key}' must lie inside the stroke rig.y_min_m..rig.y_max_m = {lo:g}..{hi:g} m, got {v:g}")
    x1 = proto.disturbance.x0[0]
    if not rig.x1_min_m <= x1 <= rig.x1_max_m:
        raise ConfigError(f"config: 'protocol.disturbance.x0[0]' must lie inside the active mass' stroke rig.x1_min_m..rig.x1_max_m "
                          f"= {rig.x1_min_m:g}..{rig.x1_max_m:g} m, got {x1:g}")


# Physical plausibility: bounds of a lab-scale two-mass oscillator, generous by orders of magnitude.
# A value outside them validates as a number but is no rig (a typo, a unit slip) and makes the numerics
# blow up later (a NaN run archived as complete); it is refused before anything runs.
PLANT_RANGES: dict[str, tuple[float, float]] = {
    "k": (1e-2, 1e7), "m": (1e-3, 1e3), "M": (1e-3, 1e3), "eta": (1e-2, 1e6), "zeta": (1e-6, 1e6),
    "Psi": (1e-3, 1e4), "R": (1e-3, 1e4), "g": (0.1, 100.0),
}
"""Plausible ranges of the ``[plant]`` (and ``[sim.plant]``) fields, in their SI units.  ``eta`` has a
floor: a voice-coil actuator without damping is no rig (``eta = 0`` drives the load into the watchdog)."""
GAIN_RATIO_RANGE = (0.1, 10.0)
"""Plausible ``k_m`` ([actuator] and [sim]): the incremental/secant gain ratio is about 1 (1.3 on Table 1's rig)."""
SIM_RANGES: dict[str, tuple[float, float]] = {
    "sensor_noise_std_m": (0.0, 1e-3), "static_friction_N": (0.0, 1e3), "coulomb_friction_N": (0.0, 1e3),
    "stick_velocity_m_s": (1e-9, 1.0),
}
"""Plausible ranges of the twin's ``[sim]`` noise and friction, in their SI units."""
RIG_RANGES: dict[str, tuple[float, float]] = {
    "u_min_V": (-1e3, 1e3), "u_max_V": (-1e3, 1e3), "safe_output_V": (-1e3, 1e3),
    "x1_min_m": (-10.0, 10.0), "x1_max_m": (-10.0, 10.0), "y_min_m": (-10.0, 10.0), "y_max_m": (-10.0, 10.0),
}
"""Plausible ranges of the ``[rig]`` limits: a lab amplifier's volts, a lab stroke's metres."""
MAX_RATE_TS = 0.5
"""The mechanics' spring frequencies (``sqrt(k/m)``, ``sqrt(k/M)``) times ``Ts`` must stay below this
(12 or more samples per period): an oscillation the sample time does not resolve is no model of the rig the
loop runs on.  Fast real poles (the damping rates) need no such bound: the twin's ZOH is exact for them."""


def _plant_rates(p: PlantParams) -> dict[str, float]:
    """The mechanics' spring frequencies [rad/s], by formula."""
    return {"sqrt(k/m)": math.sqrt(p.k / p.m), "sqrt(k/M)": math.sqrt(p.k / p.M)}


def _check_plausible(cfg: Config) -> None:
    """Both plants (the model's and the twin's) lie in :data:`PLANT_RANGES` and are resolved by
    ``rig.Ts_s`` (:data:`MAX_RATE_TS`); the rig, the twin and both ``k_m`` lie in :data:`RIG_RANGES`,
    :data:`SIM_RANGES`, :data:`GAIN_RATIO_RANGE`; both ``u_ss`` polynomials hold the load with a voltage in
    ``(0, u_max_V]`` over the stroke."""
    for table, plant in (("plant", cfg.plant), ("sim.plant", cfg.sim_plant)):
        for key, (lo, hi) in PLANT_RANGES.items():
            v = getattr(plant, key)
            if not lo <= v <= hi:
                raise ConfigError(f"config: '{table}.{key}' = {v:g} is not a plausible rig (expected {lo:g}..{hi:g})")
        for name, rate in _plant_rates(plant).items():
            if not rate * cfg.rig.Ts_s <= MAX_RATE_TS:
                raise ConfigError(f"config: [{table}] gives {name} = {rate:.4g} rad/s, too fast for rig.Ts_s = {cfg.rig.Ts_s:g} s "
                                  f"(rate * Ts must be <= {MAX_RATE_TS:g}): not a plausible rig")
    rig = cfg.rig
    checks = [(f"rig.{key}", getattr(rig, key), rng) for key, rng in RIG_RANGES.items()]
    checks += [(f"sim.{key}", getattr(cfg.sim, key), rng) for key, rng in SIM_RANGES.items()]
    checks += [("actuator.k_m", cfg.actuator.k_m, GAIN_RATIO_RANGE), ("sim.k_m", cfg.sim.k_m, GAIN_RATIO_RANGE)]
    for key, v, (lo, hi) in checks:
        if not lo <= v <= hi:
            raise ConfigError(f"config: '{key}' = {v:g} is not a plausible rig (expected {lo:g}..{hi:g})")
    if cfg.sim.static_friction_N and cfg.sim.coulomb_friction_N > cfg.sim.static_friction_N:
        raise ConfigError(f"config: 'sim.coulomb_friction_N' = {cfg.sim.coulomb_friction_N:g} N must be <= "
                          f"sim.static_friction_N = {cfg.sim.static_friction_N:g} N (Karnopp: sliding friction does not exceed "
                          f"stiction; static_friction_N = 0 gives Coulomb friction alone)")
    span_V = rig.u_max_V - rig.u_min_V
    if not rig.jitter_amplitude_V < span_V:
        raise ConfigError(f"config: 'rig.jitter_amplitude_V' = {rig.jitter_amplitude_V:g} V must be smaller than the input range "
                          f"rig.u_max_V - rig.u_min_V = {span_V:g} V")
    lo, hi = rig.x1_min_m, rig.x1_max_m
    for table, (c0, c1, c2) in (("actuator", cfg.actuator.u_ss_coeffs), ("sim", cfg.sim.u_ss_coeffs)):
        xs = [lo, hi] + ([-c1 / (2 * c2)] if c2 and lo < -c1 / (2 * c2) < hi else [])
        u_ss = [c0 + c1 * x + c2 * x * x for x in xs]
        if not min(u_ss) > 0:
            raise ConfigError(f"config: '{table}.u_ss_coeffs' gives u_ss(x1) = {min(u_ss):.4g} V inside the stroke "
                              f"rig.x1_min_m..rig.x1_max_m = {lo:g}..{hi:g} m; the holding voltage must stay > 0")
        if not max(u_ss) <= rig.u_max_V:
            raise ConfigError(f"config: '{table}.u_ss_coeffs' gives u_ss(x1) = {max(u_ss):.4g} V inside the stroke "
                              f"rig.x1_min_m..rig.x1_max_m = {lo:g}..{hi:g} m, above rig.u_max_V = {rig.u_max_V:g} V: "
                              f"the amplifier cannot hold the load there")


def run_lengths_s(proto: ProtocolParams) -> dict[str, tuple[float, float]]:
    """``(start_s, horizon_s)`` of each protocol's run [s]."""
    return {
        "tracking": (proto.tracking.start_s, proto.tracking.horizon_s),
        "disturbance": (proto.disturbance.start_s, proto.disturbance.horizon_s),
    }


def _asdict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):  # an optional field that is None is absent, as in the TOML
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if getattr(obj, f.name) is not None}
    if isinstance(obj, tuple):
        return [_asdict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: _asdict(v) for k, v in obj.items()}
    return obj
