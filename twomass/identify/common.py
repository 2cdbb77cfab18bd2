"""What the identification experiments share: the model-side twin, running plans, the output TOML.

*Measured* data come from a driver (``sim``: the twin of ``[sim]``/``[sim.plant]``;
``rig``: a real-time target) through the run engine, so every identification
experiment is archived like any other run and read back from the archive.
*Simulated* data come from the **model-side twin**: the same nonlinear
simulation kernel, but with what the model believes — ``[plant]`` (Table 1),
``[actuator] u_ss_coeffs`` and ``k_m`` — and no sensor noise or friction.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .. import model
from ..archive import Archive
from ..config import Config, dumps_toml, load_config, parse_toml
from ..design import build_controller, loop_prediction
from ..design.controller import Controller, DiscreteController
from ..design.export import controller_documents
from ..design.feedforward import flatness_feedforward
from ..drivers.sim import SimSession, Twin
from ..engine import RunContext, RunFailure, RunResult, run_plans
from ..errors import ConfigError, DriverError, InputError, TwomassError
from ..experiments import setpoint_plan, transition
from ..experiments.plan import ExperimentPlan
from ..files import atomic_write_bytes
from ..status import RunStatus

__all__ = [
    "IdentificationError",
    "Record",
    "controller_for",
    "identification_loop_plan",
    "jitter_mean",
    "model_twin",
    "nrmse_pct",
    "run_and_fetch",
    "simulate",
    "utc_stamp",
    "with_model",
    "write_identified",
]


class IdentificationError(TwomassError):
    """The recorded data do not allow the identification (no steady state, no oscillation, ...)."""


@dataclass(frozen=True)
class Record:
    """One archived run as the identification reads it back.

    Attributes
    ----------
    run_id : str
    plan : ExperimentPlan
        The plan that was run.
    t_s, r_m, y_m, u_V, x1_m : ndarray
        Time [s], reference [m], measured load position [m], command [V],
        active-mass position [m] (NaN when the driver cannot know it).
    """

    run_id: str
    plan: ExperimentPlan
    t_s: np.ndarray
    r_m: np.ndarray
    y_m: np.ndarray
    u_V: np.ndarray
    x1_m: np.ndarray


def utc_stamp() -> str:
    """Current UTC time, ISO 8601 to the second."""
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# --------------------------------------------------------------------------- the model-side twin


def model_twin(cfg: Config, k_m: float | None = None, u_ss_coeffs: Sequence[float] | None = None) -> Twin:
    """The simulation model the controllers are designed for, as a twin.

    Parameters
    ----------
    cfg : Config
        ``[plant]`` gives the mechanics, ``[actuator]`` the steady-state voltage
        polynomial and ``k_m``; ``[rig]`` the stroke.
    k_m : float, optional
        Candidate input-gain factor [-] (default ``[actuator] k_m``).
    u_ss_coeffs : sequence of 3 floats, optional
        Candidate ``u_ss`` polynomial [V, V/m, V/m^2] (default ``[actuator] u_ss_coeffs``).

    Returns
    -------
    Twin
        No sensor noise, no friction, the model's Table 1 (``[sim.plant]`` is ignored).
    """
    sim = dataclasses.replace(
        cfg.sim,
        u_ss_coeffs=tuple(float(c) for c in (cfg.actuator.u_ss_coeffs if u_ss_coeffs is None else u_ss_coeffs)),
        k_m=float(cfg.actuator.k_m if k_m is None else k_m),
        sensor_noise_std_m=0.0,
        static_friction_N=0.0,
        coulomb_friction_N=0.0,
        plant={},
    )
    return Twin(plant=cfg.plant, sim=sim, x1_min_m=cfg.rig.x1_min_m, x1_max_m=cfg.rig.x1_max_m)


def simulate(plan: ExperimentPlan, twin: Twin, n_samples: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Run ``plan`` on ``twin`` in-process (no archive).

    Returns
    -------
    y_m, u_V : ndarray
        Load position [m] and command [V]; after a watchdog abort the rest is NaN.
    status : str
        ``"complete"`` or ``"aborted"``.
    """
    s = SimSession(plan, twin)
    s.step(plan.n_samples if n_samples is None else int(n_samples))
    n = plan.n_samples if n_samples is None else int(n_samples)
    y, u = s.y[:n].copy(), s.u[:n].copy()
    if s.k < n:
        y[s.k:] = np.nan
        u[s.k:] = np.nan
    return y, u, (RunStatus.COMPLETE if s.k >= n else s.status)


def jitter_mean(u_V: np.ndarray, plan: ExperimentPlan) -> np.ndarray:
    """Centred moving mean of ``u`` over one jitter period (for figures: the jitter hides the command otherwise)."""
    u = np.asarray(u_V, dtype=float)
    n = int(round(2 * np.pi / plan.jitter_freq_rad_s / plan.Ts_s)) if plan.jitter_amplitude_V > 0 else 1
    if n <= 1 or u.size < n:
        return u.copy()
    ok = np.isfinite(u)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, u, 0.0))])
    m = (c[n:] - c[:-n]) / n  # mean of u[i : i + n]
    h = n // 2
    out = np.empty_like(u)
    out[h:u.size - (n - 1 - h)] = m
    out[:h] = m[0]  # the edges take the nearest full-period mean
    out[u.size - (n - 1 - h):] = m[-1]
    out[~ok] = np.nan
    return out


def nrmse_pct(measured: np.ndarray, simulated: np.ndarray) -> float:
    """Normalised RMS error ``100 ||m - s|| / ||m - mean(m)||`` [%] (0: perfect; the fit is ``100 - nrmse``)."""
    m = np.asarray(measured, dtype=float)
    s = np.asarray(simulated, dtype=float)
    ok = np.isfinite(m) & np.isfinite(s)
    if not ok.any():
        return float("nan")
    den = np.linalg.norm(m[ok] - np.mean(m[ok]))
    return float(100.0 * np.linalg.norm(m[ok] - s[ok]) / den) if den > 0 else float("nan")


def with_model(cfg: Config, plant: Mapping[str, float] | None = None, u_ss_coeffs: Sequence[float] | None = None,
               k_m: float | None = None) -> Config:
    """``cfg`` with the model's ``[plant]`` keys and ``[actuator]`` replaced, the twin's truth kept as it was.

    ``[sim.plant]`` overrides ``[plant]``, so a calibrated ``[plant]`` would
    move the ``sim`` driver's truth too; the truth is frozen (every key written
    into ``[sim.plant]``) before the model changes.
    """
    sim = dataclasses.replace(cfg.sim, plant=dict(vars(cfg.sim_plant)))
    act = cfg.actuator
    act = dataclasses.replace(act, u_ss_coeffs=act.u_ss_coeffs if u_ss_coeffs is None else tuple(float(c) for c in u_ss_coeffs),
                              k_m=act.k_m if k_m is None else float(k_m))
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, **dict(plant or {})), actuator=act, sim=sim)


# --------------------------------------------------------------------------- drivers and runs


def controller_for(cfg: Config, name: str) -> Controller:
    """Design the controller ``name`` (``fo`` or ``hinf``) the experiment runs with."""
    return build_controller(cfg, name)


def identification_loop_plan(cfg: Config, ctrl: Controller, target_m: float, x0: Sequence[float], duration_s: float,
                             protocol: str, repetition: int, seed: int, transition_s: float, start_s: float,
                             disc: DiscreteController | None = None, info: dict[str, Any] | None = None) -> ExperimentPlan:
    """A closed-loop identification run: move ``x0[2] -> target_m`` and hold, feedback only.

    The added delay is ``[identify] loop_delay_factor * tau_n`` (default 0: the
    holding loop runs without the protocol's communication delay, so it does not
    depend on the rig being nominal; see :mod:`twomass.identify.ku`).
    """
    f = float(cfg.identify.loop_delay_factor)
    tau_s = f * model.nominal_delay(cfg.plant)
    lead_s = tau_s if ctrl.flatness_feedforward else 0.0
    plan = setpoint_plan(cfg, ctrl, target_m, x0, duration_s, protocol, repetition=repetition, seed=seed,
                         transition_s=transition_s, start_s=start_s + lead_s, disc=disc,
                         info={**(info or {}), "feedforward_lead_s": lead_s})
    plan = dataclasses.replace(plan, delay_factor=f, tau_s=tau_s, loop=loop_prediction(cfg, ctrl, tau_s))  # the loop at its own delay
    if ctrl.flatness_feedforward:  # the model's u*, issued tau ahead (C_FO's 2nd degree of freedom)
        t = plan.t_s
        ahead = transition(t + lead_s, float(x0[2]), float(target_m), lead_s + start_s, transition_s, n_derivs=3)
        plan = dataclasses.replace(plan, u_ff_V=flatness_feedforward(cfg.plant, t + lead_s, ahead))
    return plan


def _record(arch: Archive, run_id: str, plan: ExperimentPlan) -> Record:
    s = arch.samples(run_id, columns=["k", "t_s", "r_m", "y_m", "u_V", "x1_m"]).sort_values("k")
    return Record(run_id=run_id, plan=plan, t_s=s["t_s"].to_numpy(float), r_m=s["r_m"].to_numpy(float),
                  y_m=s["y_m"].to_numpy(float), u_V=s["u_V"].to_numpy(float), x1_m=s["x1_m"].to_numpy(float))


def run_and_fetch(cfg: Config, plans: Sequence[ExperimentPlan], ctx: RunContext, *,
                  ctrls: Mapping[str, Controller] | None = None,
                  on_run: Callable[[Record], None] | None = None) -> list[Record]:
    """Run the plans as ``ctx`` says, archive every run, and read the recorded samples back.

    Parameters
    ----------
    cfg : Config
        The configuration (the ``sim`` driver's truth comes from ``[sim]``, ``[sim.plant]``).
    plans : sequence of ExperimentPlan
        Each with its own key (repetition, seed).
    ctx : RunContext
        The archive, the driver, the workers, who watches, whether unstable loops may reach hardware.
    ctrls : mapping, optional
        The controllers by name, attached to their runs as ``controller.json``.
    on_run : callable, optional
        Called with each :class:`Record` as it is read back (in the order the runs end).

    Returns
    -------
    list of Record
        In plan order.

    Raises
    ------
    InputError
        A plan the model predicts unstable, on the rig (before anything is written).
    DriverError
        If the driver cannot be reached or a run did not complete (the partial run stays archived; no further
        plan is started).
    """
    by_key = {plan.key: plan for plan in plans}
    if len(by_key) != len(plans):
        raise InputError("identification plans must have distinct keys (repetition, seed)")
    docs = controller_documents(cfg, dict(ctrls)) if ctrls else {}
    arch = ctx.archive
    fetched: dict[str, Record] = {}

    def arrived(res: RunResult) -> None:  # as each run finishes
        if isinstance(res, RunFailure):
            return
        plan = by_key[str(arch.row(res.run_id)["plan_key"])]
        fetched[plan.key] = rec = _record(arch, res.run_id, plan)
        if on_run:
            on_run(rec)

    for res in run_plans(list(plans), cfg, ctx, controller_docs=docs, on_result=arrived, keep_going=False):
        if isinstance(res, RunFailure):
            raise DriverError(f"{by_key[res.plan_key].protocol} run {res.plan_key} did not complete: {res.error}")
    return [fetched[plan.key] for plan in plans]


# --------------------------------------------------------------------------- the identified-parameters TOML

HEADER = "twomass identified parameters; use with: twomass --config FILE design|run|..."


def write_identified(path: str | Path, updates: Mapping[str, Mapping[str, Any]], stage: str, notes: Sequence[str]) -> Path:
    """Write (or update) an identified-parameters TOML file.

    Parameters
    ----------
    path : path-like
        The file.  If it exists and holds TOML, its other keys and the comment
        lines of the other stages are kept; the keys in ``updates`` and this
        stage's comment lines are replaced.
    updates : mapping
        ``{table: {key: value}}``, e.g. ``{"actuator": {"u_ss_coeffs": [...]}}``.
    stage : str
        ``"ku"``, ``"gain"``, ...: tags this stage's comment lines (``identify <stage>: ...``).
    notes : sequence of str
        Comment lines (date, driver, grid, residual, ...).

    Returns
    -------
    Path
        The file written; it is checked to load with :func:`twomass.config.load_config`.
    """
    path = Path(path)
    data: dict[str, Any] = {}
    kept_comments: list[str] = []
    tag = f"identify {stage}:"
    if path.exists():
        if path.is_dir():
            raise InputError(f"--out {path} is a directory")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"--out {path} exists and is not a TOML file ({exc})") from None
        data = parse_toml(text, path, "--out")  # malformed: a one-line error, the file untouched
        for line in text.splitlines():
            if not line.startswith("#"):
                break
            body = line[1:].strip()
            stale = body.startswith("identify ") if stage == "all" else body.startswith(tag)  # all: every stage anew
            if body and body != HEADER and not stale:
                kept_comments.append(body)
    for table, values in updates.items():
        data.setdefault(table, {})
        if not isinstance(data[table], dict):
            raise InputError(f"--out {path}: '{table}' is not a table")
        data[table].update({k: (list(v) if isinstance(v, (tuple, np.ndarray)) else v) for k, v in values.items()})
    comment = "\n".join([HEADER, *kept_comments, *(f"{tag} {n}" for n in notes)])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, dumps_toml(data, comment).encode())
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        load_config([path])
    except ConfigError as exc:  # e.g. a hand-edited file with a bad key next to ours
        raise InputError(f"the identified parameters in {path} do not load: {exc}") from None
    return path
