"""An experiment plan: plain data that any driver can execute.

A plan fixes everything a run needs, sample by sample at ``Ts``: the discrete
controller and its initial state, the reference, the feedforward, the
disturbance, the jitter, the pre-compensation, the delay, the initial state
and the safety limits.  Nothing in a plan depends on which driver runs it.

Signal chain at sample ``k`` (all drivers, see docs/protocol.md)::

    y[k]   = measured load position                              [m]
    u_c[k] = C xc[k] + D [r[k], y[k]];  xc[k+1] = A xc[k] + B [r[k], y[k]]
    u[k]   = clip(u_bias + u_gain (u_c[k] + u_ff[k]) + jitter(k Ts), u_min, u_max)   [V]
    plant input = clip(u[k - n_d] + d[k], u_min, u_max)          [V]

with ``u[k - n_d] = u_hold`` for ``k < n_d``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..design.controller import DiscreteController

__all__ = ["Limits", "ExperimentPlan"]


@dataclass(frozen=True)
class Limits:
    """Safety limits enforced by the driver / target."""

    u_min_V: float
    u_max_V: float
    y_min_m: float
    y_max_m: float

    def to_dict(self) -> dict[str, float]:
        return {"u_min_V": self.u_min_V, "u_max_V": self.u_max_V, "y_min_m": self.y_min_m, "y_max_m": self.y_max_m}


@dataclass(frozen=True, eq=False)
class ExperimentPlan:
    """One run, fully specified.

    Attributes
    ----------
    protocol : str
        ``"tracking"``, ``"disturbance"``, ``"identify-ku"``, ``"identify-eigen"``, ``"identify-gain"``.
    controller_name : str
        ``"fo"``, ``"hinf"`` or ``"none"`` (open loop).
    controller : DiscreteController or None
        What the target runs at ``Ts``; ``None`` for open-loop plans.
    controller_x0 : ndarray
        Initial controller state.
    delay_factor : float
        ``tau / tau_n`` [-].
    tau_s : float
        Input delay [s]; realised as ``delay_samples = round(tau / Ts)``.
    r_m, u_ff_V, d_V : ndarray
        Reference [m], feedforward in model volts [V], input disturbance [V], one value per sample.
    u_bias_V, u_gain : float
        Pre-compensation: command = ``u_bias + u_gain (u_c + u_ff)`` (+ jitter).
    u_hold_V : float
        Command assumed before the start (fills the delay line) [V].
    x0 : tuple
        Initial plant state ``[x1, x1', x3, x3']`` for a simulated rig [m, m/s, m, m/s].
    eval_start_s, eval_stop_s : float
        Evaluation window [s].
    """

    protocol: str
    controller_name: str
    controller: DiscreteController | None
    controller_x0: np.ndarray
    delay_factor: float
    tau_s: float
    Ts_s: float
    r_m: np.ndarray
    u_ff_V: np.ndarray
    d_V: np.ndarray
    u_bias_V: float
    u_gain: float
    u_hold_V: float
    jitter_amplitude_V: float
    jitter_freq_rad_s: float
    jitter_phase_rad: float
    x0: tuple[float, float, float, float]
    limits: Limits
    eval_start_s: float
    eval_stop_s: float
    seed: int
    repetition: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.r_m.size)

    @property
    def delay_samples(self) -> int:
        """The delay realised to the sample, ``round(tau / Ts)``."""
        return int(round(self.tau_s / self.Ts_s))

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.Ts_s

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.n_samples) * self.Ts_s

    @property
    def key(self) -> str:
        """What identifies the experiment (for resuming campaigns)."""
        return f"{self.protocol}/{self.controller_name}/{self.delay_factor:g}/{self.repetition}/{self.seed}"

    def describe(self) -> dict[str, Any]:
        """The plan's scalar description (no arrays), JSON-ready."""
        return {
            "protocol": self.protocol,
            "controller": self.controller_name,
            "delay_factor": self.delay_factor,
            "tau_s": self.tau_s,
            "delay_samples": self.delay_samples,
            "Ts_s": self.Ts_s,
            "n_samples": self.n_samples,
            "u_bias_V": self.u_bias_V,
            "u_gain": self.u_gain,
            "u_hold_V": self.u_hold_V,
            "jitter_amplitude_V": self.jitter_amplitude_V,
            "jitter_freq_rad_s": self.jitter_freq_rad_s,
            "jitter_phase_rad": self.jitter_phase_rad,
            "x0": list(self.x0),
            "limits": self.limits.to_dict(),
            "eval_start_s": self.eval_start_s,
            "eval_stop_s": self.eval_stop_s,
            "seed": self.seed,
            "repetition": self.repetition,
            "controller_x0": self.controller_x0.tolist(),
            "info": self.info,
        }

    def to_json(self) -> bytes:
        """The whole plan (arrays included) as JSON; :meth:`from_json` restores it exactly."""
        d = self.describe()
        d["controller_matrices"] = None if self.controller is None else self.controller.to_dict()
        d["r_m"] = self.r_m.tolist()
        d["u_ff_V"] = self.u_ff_V.tolist()
        d["d_V"] = self.d_V.tolist()
        return json.dumps(d).encode()

    @classmethod
    def from_json(cls, blob: bytes | str) -> "ExperimentPlan":
        d = json.loads(blob)
        ctrl = None if d["controller_matrices"] is None else DiscreteController.from_dict(d["controller_matrices"])
        return cls.from_description(d, np.asarray(d["r_m"], dtype=float), np.asarray(d["u_ff_V"], dtype=float),
                                    np.asarray(d["d_V"], dtype=float), ctrl)

    @classmethod
    def from_description(cls, d: dict, r_m: np.ndarray, u_ff_V: np.ndarray, d_V: np.ndarray,
                         controller: DiscreteController | None) -> "ExperimentPlan":
        """Rebuild a plan from :meth:`describe`'s dict, the per-sample signals and the controller.

        Raises ``KeyError``, ``TypeError`` or ``ValueError`` on an incomplete description.
        """
        return cls(
            protocol=str(d["protocol"]),
            controller_name=str(d["controller"]),
            controller=controller,
            controller_x0=np.asarray(d.get("controller_x0", []), dtype=float) if controller is not None else np.zeros(0),
            delay_factor=float(d["delay_factor"]),
            tau_s=float(d["tau_s"]),
            Ts_s=float(d["Ts_s"]),
            r_m=np.ascontiguousarray(r_m, dtype=float),
            u_ff_V=np.ascontiguousarray(u_ff_V, dtype=float),
            d_V=np.ascontiguousarray(d_V, dtype=float),
            u_bias_V=float(d["u_bias_V"]),
            u_gain=float(d["u_gain"]),
            u_hold_V=float(d["u_hold_V"]),
            jitter_amplitude_V=float(d["jitter_amplitude_V"]),
            jitter_freq_rad_s=float(d["jitter_freq_rad_s"]),
            jitter_phase_rad=float(d["jitter_phase_rad"]),
            x0=tuple(float(v) for v in d["x0"]),  # type: ignore[arg-type]
            limits=Limits(**d["limits"]),
            eval_start_s=float(d["eval_start_s"]),
            eval_stop_s=float(d["eval_stop_s"]),
            seed=int(d["seed"]),
            repetition=int(d["repetition"]),
            info=dict(d.get("info", {})),
        )
