"""The paper's protocols as pure functions from parameters and a controller to plans (Sec. 4)."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace

import numpy as np

from .. import model
from ..config import MAX_REPETITIONS, MAX_RUN_SAMPLES, MAX_SEED, Config
from ..design.controller import Controller, DiscreteController
from ..design.sensitivity import disturbance_responses
from ..design.stage import design_verdict, fingerprint, loop_prediction
from ..errors import InputError, LimitError
from ..names import PROTOCOLS, check_protocol
from .plan import ExperimentPlan, Limits
from .planset import PlanRequest, PlanSet
from .signals import bandlimited_noise, transition

__all__ = [
    "DISTURBANCE_LIMITS",
    "PROTOCOLS",
    "at_delay",
    "campaign_plans",
    "check_delay_factor",
    "check_disturbance_limits",
    "check_repetitions",
    "check_request",
    "check_seeds",
    "disturbance_headroom",
    "disturbance_plan",
    "limits_from",
    "max_disturbance_amplitude",
    "open_loop_plan",
    "predict_disturbance_peaks",
    "setpoint_plan",
    "tracking_plan",
    "tracking_signals",
]



def check_delay_factor(f: float, cfg: Config | None = None, duration_s: float | None = None) -> float:
    """A delay factor ``tau / tau_n`` > 0 and, given the run's ``duration_s`` [s], a delay shorter than the run."""
    if not np.isfinite(f) or f <= 0:
        raise InputError(f"delay factor must be > 0, got {f:g}")
    if cfg is not None and duration_s is not None:
        tau_s = f * model.nominal_delay(cfg.plant)
        if tau_s >= duration_s:
            raise InputError(f"delay factor {f:g} gives tau = {tau_s:.4g} s, not shorter than the {duration_s:g} s run")
    return float(f)


def check_repetitions(repetitions: int, what: str = "repetitions") -> int:
    """``repetitions`` if it lies in ``1 .. MAX_REPETITIONS``; the one check of a repetition count."""
    if not 1 <= repetitions <= MAX_REPETITIONS:
        raise InputError(f"{what} must be in 1..{MAX_REPETITIONS}, got {repetitions}")
    return repetitions


def check_seeds(seed: int, repetitions: int) -> None:
    """Seeds ``seed + 1 .. seed + repetitions`` must lie in ``0 .. MAX_SEED`` (stored as int64)."""
    if seed < 0 or seed + repetitions > MAX_SEED:
        raise InputError(f"seed must be in 0..{MAX_SEED - repetitions} for {repetitions} repetition(s), got {seed}")


def run_duration_s(cfg: Config, protocol: str) -> float:
    """Length [s] of a run of ``protocol`` (``tracking`` or ``disturbance``)."""
    p = cfg.protocol.tracking if protocol == "tracking" else cfg.protocol.disturbance
    return p.start_s + p.horizon_s


def limits_from(cfg: Config) -> Limits:
    r = cfg.rig
    return Limits(u_min_V=r.u_min_V, u_max_V=r.u_max_V, y_min_m=r.y_min_m, y_max_m=r.y_max_m)


def _initial_controller_state(cfg: Config, disc: DiscreteController | None, r0_m: float, x1_0_m: float) -> tuple[np.ndarray, float]:
    """Bumpless start: the controller state at rest on ``(r0, y0 = r0)`` whose command holds the model's ``u_ss(x1_0)``.

    Returns the state and the held command ``u_hold`` [V].
    """
    pre = model.precompensation(cfg)
    u_hold = float(model.u_ss(cfg.actuator.u_ss_coeffs, x1_0_m))
    if disc is None:
        return np.zeros(0), u_hold
    u_c0 = (u_hold - pre.bias_V) / pre.gain
    return disc.steady_state(r0_m, r0_m, u_c0), u_hold


def _plan(cfg: Config, protocol: str, ctrl: Controller | None, disc: DiscreteController | None, delay_factor: float,
          r: np.ndarray, u_ff: np.ndarray, d: np.ndarray, x0: Sequence[float], eval_window: tuple[float, float],
          seed: int, repetition: int, info: dict, jitter: bool = True, precompensate: bool = True) -> ExperimentPlan:
    delay_factor = check_delay_factor(delay_factor, cfg, r.size * cfg.rig.Ts_s)
    pre = model.precompensation(cfg)
    xc0, u_hold = _initial_controller_state(cfg, disc, float(r[0]), float(x0[0]))
    tau_s = delay_factor * model.nominal_delay(cfg.plant)
    loop = loop_prediction(cfg, ctrl, tau_s) if ctrl is not None else {}
    spec = design_verdict(cfg, ctrl).to_dict() if ctrl is not None else {}
    return ExperimentPlan(
        protocol=protocol,
        controller_name=ctrl.name if ctrl is not None else "none",
        controller=disc,
        controller_x0=xc0,
        delay_factor=delay_factor,
        tau_s=tau_s,
        Ts_s=cfg.rig.Ts_s,
        r_m=np.ascontiguousarray(r, dtype=float),
        u_ff_V=np.ascontiguousarray(u_ff, dtype=float),
        d_V=np.ascontiguousarray(d, dtype=float),
        u_bias_V=pre.bias_V if precompensate else 0.0,
        u_gain=pre.gain if precompensate else 1.0,
        u_hold_V=u_hold if precompensate else 0.0,
        jitter_amplitude_V=cfg.rig.jitter_amplitude_V if jitter else 0.0,
        jitter_freq_rad_s=cfg.rig.jitter_freq_rad_s,
        jitter_phase_rad=0.0,
        x0=tuple(float(v) for v in x0),  # type: ignore[arg-type]
        limits=limits_from(cfg),
        eval_start_s=float(eval_window[0]),
        eval_stop_s=float(eval_window[1]),
        seed=int(seed),
        repetition=int(repetition),
        info=info,
        loop=loop,
        design_spec={"ok": spec["ok"], "violations": spec["violations"]} if spec else {},
    )


@functools.lru_cache(maxsize=8)
def zeros(n: int) -> np.ndarray:
    """``n`` zeros, read-only and shared: the plans' signals that are zero (a disturbance plan's ``u_ff``, a tracking
    plan's ``d``) take no memory per plan (900 plans held 760 MB of zeros)."""
    z = np.zeros(n)
    z.flags.writeable = False
    return z


def _grid(cfg: Config, duration_s: float) -> np.ndarray:
    n = int(round(duration_s / cfg.rig.Ts_s))
    if not 1 <= n <= MAX_RUN_SAMPLES:
        raise InputError(f"a run of {duration_s:g} s at Ts = {cfg.rig.Ts_s:g} s has {n} samples (allowed 1..{MAX_RUN_SAMPLES})")
    return np.arange(n) * cfg.rig.Ts_s


def tracking_signals(cfg: Config, feedforward: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time [s], reference [m] and feedforward [V] of the tracking protocol: the same for every controller with
    (or without) the feedforward, every delay and every repetition, so computed once (the arrays are shared
    by the plans, which never write them)."""
    key = (cfg.digest(), feedforward)
    if key not in _SIGNALS:
        tp = cfg.protocol.tracking
        tau_n = model.nominal_delay(cfg.plant)
        t = _grid(cfg, tp.start_s + tp.horizon_s)
        r = transition(t, tp.r0_m, tp.r1_m, tp.start_s, tp.transition_s, n_derivs=0)[0]
        if feedforward:
            u_ff = _tracking_feedforward(cfg, t, tau_n)
        else:
            u_ff = zeros(t.size)
        if len(_SIGNALS) >= 8:
            _SIGNALS.pop(next(iter(_SIGNALS)))
        arrays = (t, np.ascontiguousarray(r, dtype=float), np.ascontiguousarray(u_ff, dtype=float))
        for a in arrays:
            a.flags.writeable = False  # shared by the plans
        _SIGNALS[key] = arrays
    return _SIGNALS[key]


_SIGNALS: dict[tuple[str, bool], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _tracking_feedforward(cfg: Config, t: np.ndarray, tau_n: float) -> np.ndarray:
    """The flatness feedforward of the tracking protocol [V], issued ``tau_n`` [s] early, on the grid ``t`` [s]: from
    the design store (:mod:`twomass.design.store`) when computed before with this plant, protocol and sample time."""
    from ..design import store

    tp = cfg.protocol.tracking
    inputs = {"plant": cfg.to_dict()["plant"], "tracking": cfg.to_dict()["protocol"]["tracking"], "Ts_s": cfg.rig.Ts_s,
              "n": int(t.size), "lead_s": tau_n}
    u_ff = store.load_array("feedforward", inputs)
    if u_ff is None or u_ff.shape != t.shape:
        from ..design.feedforward import flatness_feedforward  # scipy.signal: imported only to compute it

        ahead = transition(t + tau_n, tp.r0_m, tp.r1_m, tp.start_s, tp.transition_s, n_derivs=3)
        u_ff = flatness_feedforward(cfg.plant, t + tau_n, ahead)
        store.save_array("feedforward", inputs, u_ff)
    return u_ff


def tracking_plan(cfg: Config, ctrl: Controller, delay_factor: float, repetition: int, seed: int,
                  disc: DiscreteController | None = None) -> ExperimentPlan:
    """Set-point change ``r0 -> r1`` by the 7th-order transition polynomial.

    FO: the flatness feedforward ``u*`` is issued ``tau_n`` early (reference
    evaluated at ``t + tau_n``), so that after the nominal delay ``y`` follows
    ``r``.  H-infinity: the 2DOF controller gets ``[r, y]``, no ``u*``.
    """
    tp = cfg.protocol.tracking
    tau_n = model.nominal_delay(cfg.plant)
    if ctrl.flatness_feedforward and tp.start_s < tau_n:
        raise InputError(f"protocol.tracking.start_s must be >= tau_n = {tau_n:.4f} s to issue the feedforward ahead of the delay")
    t, r, u_ff = tracking_signals(cfg, ctrl.flatness_feedforward)
    disc = disc or ctrl.discretize(cfg.rig.Ts_s)
    x0 = (tp.r0_m, 0.0, tp.r0_m, 0.0)
    info = {"r0_m": tp.r0_m, "r1_m": tp.r1_m, "transition_s": tp.transition_s, "start_s": tp.start_s,
            "feedforward_lead_s": tau_n if ctrl.flatness_feedforward else 0.0}
    return _plan(cfg, "tracking", ctrl, disc, delay_factor, r, u_ff, zeros(t.size), x0,
                 (tp.start_s, tp.start_s + tp.horizon_s), seed, repetition, info)


def at_delay(cfg: Config, plan: ExperimentPlan, delay_factor: float, ctrl: Controller | None = None) -> ExperimentPlan:
    """The same tracking or disturbance plan at another delay factor ``tau / tau_n``.

    In these plans the delay enters only as ``delay_factor`` and ``tau_s`` (the
    feedforward leads by ``tau_n``, not by ``tau``; the disturbance's limit
    check is the one other use, and it is not repeated here), so this equals
    building the plan anew at ``delay_factor`` without that check.  The loop at the
    new delay is predicted for ``ctrl`` (the plan's controller); without it,
    :attr:`~ExperimentPlan.loop` is empty (not predicted).
    """
    if plan.protocol not in PROTOCOLS:
        raise InputError(f"at_delay: only {', '.join(PROTOCOLS)} plans, got '{plan.protocol}'")
    f = check_delay_factor(delay_factor, cfg, plan.n_samples * cfg.rig.Ts_s)
    tau_s = f * model.nominal_delay(cfg.plant)
    return replace(plan, delay_factor=f, tau_s=tau_s, loop=loop_prediction(cfg, ctrl, tau_s) if ctrl is not None else {})


DISTURBANCE_LIMITS = {
    "u": "the command limits (rig.u_min_V..u_max_V)",
    "v": "the plant input limits (rig.u_min_V..u_max_V)",
    "x1": "the active mass' end stops (rig.x1_min_m..x1_max_m)",
    "y": "the stroke watchdog on y (rig.y_min_m..y_max_m)",
}
"""The limits a disturbance run must stay inside, by the signal they bound: each ends (y) or distorts (u, v, x1) a run."""


def predict_disturbance_peaks(cfg: Config, ctrl: Controller, d_segment_V: np.ndarray, tau_s: float) -> dict[str, float]:
    """Extremes of every limited signal for the disturbance ``d_segment_V`` [V], predicted on the linear model.

    The closed loop with the exact delay ``tau_s`` (:func:`~twomass.design.sensitivity.disturbance_responses`),
    driven from rest at the set point by ``d`` (zero-padded: a linear, not a periodic, response), on the
    model with its actuator linearised at the run's resting point (:func:`~twomass.model.linearized_plant`:
    ``u_ss(x1)``'s slope and ``k_m k_u``, which the paper's ``G_yu`` leaves out; the active mass crosses most
    of the stroke in a disturbance run, and without them the excursions came out about 25 % small).

    Returns
    -------
    dict
        ``u_min_V, u_max_V`` (command after pre-compensation, incl. the jitter), ``v_min_V, v_max_V``
        (plant input: the delayed command plus ``d``), ``x1_min_m, x1_max_m``, ``y_min_m, y_max_m``.
    """
    dp = cfg.protocol.disturbance
    n = d_segment_V.size
    pre = model.precompensation(cfg)
    n_fft = 2 * n  # zero-padded: a response that outlasts the segment does not wrap around into its start
    D = np.fft.rfft(np.asarray(d_segment_V, dtype=float) / pre.gain, n_fft)  # model volts
    T = _disturbance_responses(cfg, ctrl, tau_s, n_fft)
    resp = {key: np.fft.irfft(T[key] * D, n_fft)[:n] for key in ("u", "v", "x1", "y")}
    jit = cfg.rig.jitter_amplitude_V
    u_rest = float(model.u_ss(cfg.actuator.u_ss_coeffs, dp.x0[0]))  # the command holding the resting point (the plan's u_hold)
    u = u_rest + pre.gain * resp["u"]
    v = u_rest + pre.gain * resp["v"]
    x1 = dp.x0[0] + resp["x1"]
    y = dp.x0[2] + resp["y"]
    out = {"u_min_V": float(u.min() - jit), "u_max_V": float(u.max() + jit),
           "v_min_V": float(v.min() - jit), "v_max_V": float(v.max() + jit),
           "x1_min_m": float(x1.min()), "x1_max_m": float(x1.max()), "y_min_m": float(y.min()), "y_max_m": float(y.max())}
    if not all(np.isfinite(list(out.values()))):
        raise InputError(f"the disturbance's response with {ctrl.label} at tau = {tau_s:.4g} s cannot be predicted (not finite); "
                         "refusing to check its limits")
    return out


def _disturbance_responses(cfg: Config, ctrl: Controller, tau_s: float, n_fft: int) -> dict[str, np.ndarray]:
    """The loop's responses from ``d`` to ``u, v, x1, y`` at the FFT's frequencies: the same for every seed, so
    computed once per controller, delay and length (:func:`predict_disturbance_peaks`)."""
    key = (cfg.digest(), fingerprint(ctrl), float(tau_s), n_fft)
    if key not in _RESPONSES:
        w = 2 * np.pi * np.fft.rfftfreq(n_fft, cfg.rig.Ts_s)
        w[0] = 1e-9 * w[1]  # the constant part's response as its limit (with integral action the loop's at 0 is 0/0)
        lin = model.linearized_plant(cfg, cfg.protocol.disturbance.x0[0])
        T = disturbance_responses(ctrl.C_fb, lin, tau_s, w)
        T["v"] = 1.0 + np.exp(-1j * w * tau_s) * T["u"]  # plant input (model volts): d plus the delayed command
        if len(_RESPONSES) >= 8:
            _RESPONSES.pop(next(iter(_RESPONSES)))
        _RESPONSES[key] = T
    return _RESPONSES[key]


_RESPONSES: dict[tuple, dict[str, np.ndarray]] = {}


def disturbance_headroom(cfg: Config, ctrl: Controller, d_unit: np.ndarray, tau_s: float) -> dict[str, float]:
    """Largest peak [V] of the disturbance shape ``d_unit`` (peak 1) that keeps each signal of
    :data:`DISTURBANCE_LIMITS` inside its limits on the linear model (``inf``: never reached).

    Raises
    ------
    InputError
        If the response cannot be predicted (not finite): refused rather than passed.
    """
    pk = predict_disturbance_peaks(cfg, ctrl, d_unit, tau_s)
    jit = cfg.rig.jitter_amplitude_V
    rig, x0 = cfg.rig, cfg.protocol.disturbance.x0
    u_rest = float(model.u_ss(cfg.actuator.u_ss_coeffs, x0[0]))
    rest = {"u": u_rest, "v": u_rest, "x1": x0[0], "y": x0[2]}
    bounds = {"u": (rig.u_min_V + jit, rig.u_max_V - jit), "v": (rig.u_min_V + jit, rig.u_max_V - jit),
              "x1": (rig.x1_min_m, rig.x1_max_m), "y": (rig.y_min_m, rig.y_max_m)}
    unit = {"u": "V", "v": "V", "x1": "m", "y": "m"}
    out = {}
    for key, (lo, hi) in bounds.items():
        r, off = rest[key], (jit if unit[key] == "V" else 0.0)
        hi_used, lo_used = pk[f"{key}_max_{unit[key]}"] - off - r, r - (pk[f"{key}_min_{unit[key]}"] + off)
        room = [(hi - r) / hi_used if hi_used > 0 else np.inf, (r - lo) / lo_used if lo_used > 0 else np.inf]
        out[key] = float(max(0.0, min(room)))
    return out


def max_disturbance_amplitude(cfg: Config, ctrl: Controller, d_unit: np.ndarray, tau_s: float) -> float:
    """Largest peak [V] of the disturbance shape ``d_unit`` (peak 1) that stays inside every limit on the model."""
    return min(disturbance_headroom(cfg, ctrl, d_unit, tau_s).values())


def _noise_shape(cfg: Config, seed: int) -> np.ndarray:
    """The disturbance's shape from ``start_s`` on, peak 1, drawn from ``seed`` (every controller and delay of a
    repetition gets the same): band-limited white noise by inverse FFT with random phases."""
    dp = cfg.protocol.disturbance
    n = _grid(cfg, dp.start_s + dp.horizon_s).size
    k0 = int(round(dp.start_s / cfg.rig.Ts_s))
    return bandlimited_noise(n - k0, cfg.rig.Ts_s, (dp.band_low_rad_s, dp.band_high_rad_s), 1.0, np.random.default_rng(seed))


def check_disturbance_limits(cfg: Config, ctrl: Controller, delay_factor: float, seed: int, amplitude_V: float,
                             shape: np.ndarray | None = None) -> None:
    """Refuse a disturbance of peak ``amplitude_V`` [V] that the linear model predicts would reach a limit of
    :data:`DISTURBANCE_LIMITS` with ``ctrl`` at ``delay_factor`` (``shape``: the seed's :func:`_noise_shape`, if drawn).
    An unstable loop has no response to predict: the loop check (:func:`~twomass.engine.check_loops`) says so.

    Raises
    ------
    LimitError
        Naming the binding limit and the largest admissible peak.
    """
    tau = delay_factor * model.nominal_delay(cfg.plant)
    if not loop_prediction(cfg, ctrl, tau)["stable"]:
        return
    room = disturbance_headroom(cfg, ctrl, _noise_shape(cfg, seed) if shape is None else shape, tau)
    binding = min(room, key=room.__getitem__)
    if amplitude_V > room[binding]:
        raise LimitError(
            f"disturbance amplitude {amplitude_V:g} V would reach {DISTURBANCE_LIMITS[binding]} with {ctrl.label} at "
            f"{delay_factor:g} tau_n, seed {seed}, predicted on the linear model (largest admissible: {room[binding]:.3f} V)",
            DISTURBANCE_LIMITS[binding], room[binding])


def _amplitude(cfg: Config, amplitude_V: float | None) -> float:
    amp = cfg.protocol.disturbance.amplitude_V if amplitude_V is None else float(amplitude_V)
    if not np.isfinite(amp) or amp <= 0:
        raise InputError(f"disturbance amplitude must be > 0 V, got {amp:g}")
    return amp


def disturbance_plan(cfg: Config, ctrl: Controller, delay_factor: float, repetition: int, seed: int,
                     amplitude_V: float | None = None, disc: DiscreteController | None = None,
                     check_saturation: bool = True) -> ExperimentPlan:
    """Band-limited white noise at the plant input from ``start_s``; the set point is ``x0[2]``.

    The noise (inverse FFT, random phases from ``seed``) is scaled to the peak
    ``amplitude_V``; a peak that the linear model predicts would saturate the
    input or the stroke is refused with the largest admissible peak (:func:`check_disturbance_limits`).
    """
    dp = cfg.protocol.disturbance
    amp = _amplitude(cfg, amplitude_V)
    t = _grid(cfg, dp.start_s + dp.horizon_s)
    delay_factor = check_delay_factor(delay_factor, cfg, t.size * cfg.rig.Ts_s)
    k0 = int(round(dp.start_s / cfg.rig.Ts_s))
    shape = _noise_shape(cfg, seed)
    if check_saturation:
        check_disturbance_limits(cfg, ctrl, delay_factor, seed, amp, shape)
    d = np.zeros_like(t)
    d[k0:] = amp * shape
    r = np.full_like(t, dp.x0[2])
    disc = disc or ctrl.discretize(cfg.rig.Ts_s)
    info = {"amplitude_V": amp, "band_rad_s": [dp.band_low_rad_s, dp.band_high_rad_s], "start_s": dp.start_s}
    return _plan(cfg, "disturbance", ctrl, disc, delay_factor, r, zeros(t.size), d, dp.x0,
                 (dp.start_s, dp.start_s + dp.horizon_s), seed, repetition, info)


def setpoint_plan(cfg: Config, ctrl: Controller, target_m: float, x0: Sequence[float], duration_s: float,
                  protocol: str, repetition: int = 0, seed: int = 0, delay_factor: float = 1.0,
                  transition_s: float | None = None, start_s: float = 0.0, jitter: bool = True,
                  disc: DiscreteController | None = None, info: dict | None = None) -> ExperimentPlan:
    """Closed-loop move from ``x0`` to ``target`` by the transition polynomial, then hold (identification)."""
    t = _grid(cfg, duration_s)
    T = cfg.protocol.tracking.transition_s if transition_s is None else transition_s
    r = transition(t, float(x0[2]), float(target_m), start_s, T, n_derivs=0)[0]
    disc = disc or ctrl.discretize(cfg.rig.Ts_s)
    return _plan(cfg, protocol, ctrl, disc, delay_factor, r, zeros(t.size), zeros(t.size), x0,
                 (start_s, duration_s), seed, repetition, {"target_m": float(target_m), **(info or {})}, jitter=jitter)


def open_loop_plan(cfg: Config, u_V: np.ndarray, x0: Sequence[float], protocol: str, eval_start_s: float = 0.0,
                   repetition: int = 0, seed: int = 0, info: dict | None = None) -> ExperimentPlan:
    """Open loop: the command is ``u_V`` itself (no controller, no pre-compensation, no jitter, no delay)."""
    u = np.ascontiguousarray(u_V, dtype=float)
    t = np.arange(u.size) * cfg.rig.Ts_s
    plan = _plan(cfg, protocol, None, None, 1.0, np.full_like(t, float(x0[2])), u, zeros(t.size), x0,
                 (eval_start_s, t[-1] + cfg.rig.Ts_s), seed, repetition, info or {}, jitter=False, precompensate=False)
    return replace(plan, tau_s=0.0, delay_factor=0.0, u_hold_V=float(u[0]))


def check_request(cfg: Config, protocols: Iterable[str] = PROTOCOLS, delay_factors: Sequence[float] | None = None,
                  repetitions: int | None = None, seed: int | None = None) -> tuple[list[str], list[float], int, int]:
    """Check a request for plans before anything is designed or built.

    Returns
    -------
    tuple
        The protocols, the delay factors, the repetitions and the base seed, defaults filled in.

    Raises
    ------
    InputError
        An unknown protocol, no or a bad delay factor, a bad repetition count or seed.
    """
    factors = list(cfg.protocol.delay_factors if delay_factors is None else delay_factors)
    reps = cfg.protocol.repetitions if repetitions is None else int(repetitions)
    base = cfg.protocol.seed if seed is None else int(seed)
    check_repetitions(reps)
    if not factors:
        raise InputError("no delay factors given")
    check_seeds(base, reps)
    protocols = list(protocols)
    for protocol in protocols:
        check_protocol(protocol)
        for f in factors:
            check_delay_factor(f, cfg, run_duration_s(cfg, protocol))
    return protocols, factors, reps, base


def campaign_plans(cfg: Config, controllers: Mapping[str, Controller], protocols: Iterable[str] = PROTOCOLS,
                   delay_factors: Sequence[float] | None = None, repetitions: int | None = None,
                   seed: int | None = None, amplitude_V: float | None = None) -> PlanSet:
    """Every plan of the campaign: protocols x controllers x delays x repetitions, as a :class:`PlanSet` (each
    plan built when it is taken; what a plan could be refused for is checked here, for all of them).

    Repetition ``i`` uses seed ``seed + i``: the same disturbance for every
    controller and delay, so the cells of the table differ only by what they
    compare.

    Raises
    ------
    InputError
        A bad request (:func:`check_request`), or a plan that cannot be built (one per protocol, controller
        and delay is built here).
    LimitError
        Disturbance plans whose peak the linear model predicts would reach a limit: every plan is checked,
        and the error gives the amplitude they all admit.
    """
    protocols, factors, reps, base = check_request(cfg, protocols, delay_factors, repetitions, seed)
    if not controllers:
        raise InputError("no controller given")
    amp = _amplitude(cfg, amplitude_V) if "disturbance" in protocols else None
    discs = {name: ctrl.discretize(cfg.rig.Ts_s) for name, ctrl in controllers.items()}
    requests = [PlanRequest(protocol, name, float(f), i, base + i)
                for protocol in protocols for name in controllers for f in factors for i in range(1, reps + 1)]

    def build(req: PlanRequest) -> ExperimentPlan:
        ctrl, disc = controllers[req.controller], discs[req.controller]
        if req.protocol == "tracking":
            return tracking_plan(cfg, ctrl, req.delay_factor, req.repetition, req.seed, disc=disc)
        return disturbance_plan(cfg, ctrl, req.delay_factor, req.repetition, req.seed, amplitude_V=amp, disc=disc,
                                check_saturation=False)  # checked below, for every plan

    plans = PlanSet(requests, build)
    plans.headers()  # one plan of each protocol, controller and delay: what cannot be built is refused now
    if amp is not None:
        _check_disturbance_plans(cfg, controllers, factors, [base + i for i in range(1, reps + 1)], amp)
    return plans


def _check_disturbance_plans(cfg: Config, controllers: Mapping[str, Controller], factors: Sequence[float],
                             seeds: Sequence[int], amplitude_V: float) -> None:
    """:func:`check_disturbance_limits` for every seed, controller and delay (each seed's noise drawn once);
    every refusal is gathered into one :class:`~twomass.errors.LimitError` with the amplitude they all admit."""
    refused: list[tuple[tuple[int, int, int], LimitError]] = []  # (plan order), error
    for si, seed in enumerate(seeds):
        shape = _noise_shape(cfg, seed)
        for ci, ctrl in enumerate(controllers.values()):
            for fi, f in enumerate(factors):
                try:
                    check_disturbance_limits(cfg, ctrl, float(f), seed, amplitude_V, shape)
                except LimitError as exc:
                    refused.append(((ci, fi, si), exc))
    if refused:
        n = len(seeds) * len(controllers) * len(factors)
        first = min(refused, key=lambda r: r[0])[1]  # the first plan refused, in the plans' order
        worst = min((e for _, e in refused), key=lambda e: e.admissible_V)
        others = f"; {len(refused)} of {n} disturbance plans are refused" if len(refused) > 1 else ""
        raise LimitError(f"{first}{others}; largest admissible over all of them: {worst.admissible_V:.3f} V "
                         "(--amplitude, or [protocol.disturbance] amplitude_V)", worst.limit, worst.admissible_V)
